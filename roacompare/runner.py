"""Experiment runner: specs -> cells -> executors -> long-form ``runs.csv``, with resume.

A spec (TOML in the ``experiments`` package, or a path) names a *kind* and its settings,
with per-profile overrides under ``[profiles.<name>]`` and per-estimator overrides under
``[profiles.<name>.estimator_overrides.<estimator>]``. The kind (:mod:`roacompare.kinds`)
declares the schema, expands the spec into cells, runs a cell and pivots the rows; this
module is generic. Each cell is a pure function of its settings and a seed derived from
the run seed and the cell id, so any executor (in-process, a local process pool, a Dask
cluster) gives the same rows. :meth:`Runner.run_experiments` runs stages: it asks every
kind for cells given the rows on disk and runs the new ones until no kind has new cells
(a comparison's evaluation cells exist once its syntheses are on disk).

Rows are appended to ``runs.csv`` one complete line per write, fsynced, as cells finish;
a manifest (``manifest.json``) records the code version, seed, profile and spec hashes,
and a rerun with the same settings skips the cells already on disk. A changed spec, seed,
profile or code version is refused with a message, never mixed in.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import inspect
import io
import json
import os
import re
import sys
import time
import tomllib
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from .grid import StateGrid
from .kinds import KINDS, ExperimentKind, SpecError
from .lqr import lqr_gain
from .reference import reference_roa
from .registry import available_estimators, estimator_class, get_estimator, missing_modules, rejected_plugins
from .systems import benchmark, benchmarks

__all__ = [
    "calibrate",
    "project",
    "SpecError",
    "RunnerError",
    "load_spec",
    "available_experiments",
    "check_systems",
    "with_dependencies",
    "resolve_estimators",
    "plan",
    "expand",
    "run_cell",
    "Runner",
    "ROW_FIELDS",
    "PROFILES",
    "code_version",
    "input_fingerprints",
]

PROFILES = ("smoke", "quick", "paper")

#: Columns of runs.csv, fixed. Timing columns end in ``_s``; everything else is
#: deterministic for a given spec, seed and code version.
ROW_FIELDS = [
    "cell_id",
    "experiment",
    "kind",
    "profile",
    "spec_hash",
    "code_version",
    "benchmark",
    "sweep_parameter",
    "sweep_value",
    "estimator",
    "estimator_params",
    "objective",
    "w1",
    "w2",
    "particles",
    "run",
    "seed",
    "points_per_dim",
    "n_points",
    "status",
    "K",
    "fitness",
    "J",
    "count",
    "fraction",
    "J_lqr",
    "count_lqr",
    "pct_cost",
    "pct_roa",
    "iterations",
    "evaluations",
    "estimates",
    "stop_reason",
    "pso_parameters",
    "failures",
    "level",
    "certified",
    "message",
    "gain_id",
    "gain_source",
    "count_sampling",
    "tightness",
    "coverage",
    "outside",
    "audit_n",
    "audit_failed",
    "audit_left_domain",
    "audit_left_set",
    "audit_undecided",
    "audit_worst",
    "undecided",
    "front",
    "search_points_per_dim",
    "count_search",
    "count_lqr_search",
    "pct_roa_search",
    "count_true",
    "count_lqr_true",
    "pct_true_roa",
    "undecided_true",
    "wall_time_s",
    "estimate_time_s",
    "cost_time_s",
]


class RunnerError(RuntimeError):
    """The runner refuses to proceed (mixed results, unreachable scheduler, ...)."""


# ----------------------------------------------------------------------------- specs
def available_experiments() -> list[str]:
    """Names of the specs shipped in the ``experiments`` package."""
    return sorted(p.name[:-5] for p in resources.files("roacompare.experiments").iterdir() if p.name.endswith(".toml"))


def _read_spec(name_or_path: str) -> tuple[dict, str]:
    path = Path(name_or_path)
    if path.suffix == ".toml" and path.exists():
        text, where = path.read_text(), str(path)
    else:
        names = available_experiments()
        if name_or_path not in names:
            raise SpecError(f"unknown experiment {name_or_path!r}; available: {', '.join(names)}")
        res = resources.files("roacompare.experiments") / f"{name_or_path}.toml"
        text, where = res.read_text(), f"experiments/{name_or_path}.toml"
    try:
        return tomllib.loads(text), where
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{where}: not valid TOML: {exc}") from None


def _validate(table: dict, kind: ExperimentKind, where: str, context: str) -> None:
    for key, value in table.items():
        if key not in kind.schema:
            raise SpecError(
                f"{where}: unknown key {context + key!r} for kind {kind.name!r}; "
                f"known keys: {', '.join(sorted(kind.schema))}"
            )
        problem = kind.schema[key](value)
        if problem:
            raise SpecError(f"{where}: key {context + key!r}: expected {problem}, got {value!r}")


def check_systems(names: Iterable[str], where: str = "--system") -> list[str]:
    """The names, if every one is a registered system; else :class:`SpecError`. A name
    given twice counts once (the first keeps its place)."""
    names = list(dict.fromkeys(names))
    unknown = [b for b in names if b not in benchmarks()]
    if unknown:
        raise SpecError(f"{where}: unknown benchmark(s) {unknown}; available: {', '.join(benchmarks())}")
    return names


#: Keys whose list values must be distinct: each value is a cell (or a row) of its own, so a
#: repeated one would compute the same cell twice. Per-benchmark (per-estimator) tables of
#: lists are checked list by list; ``sweep`` by its ``values``.
_DISTINCT = (
    "benchmarks",
    "estimators",
    "objectives",
    "particles",
    "points",
    "pareto_weights",
    "pareto_estimators",
    "evaluators",
    "certifier_modes",
    "labels",
)

#: Keys that may be a table of benchmark name (or 'default') -> value (``per_key`` by benchmark).
_PER_BENCHMARK = ("points_per_dim", "search_grid", "report_grid", "points")

#: Keys that name estimators: lists of names, or tables keyed by name (``certifier_modes``
#: by estimator name or 'default').
_ESTIMATOR_LISTS = ("estimators", "pareto_estimators", "evaluators")
_ESTIMATOR_TABLES = ("estimator_params", "certifier_modes")


def _check_distinct(table: dict, where: str, context: str) -> None:
    for key in _DISTINCT + ("sweep",):
        if key not in table:
            continue
        value = table[key]
        if key == "sweep":
            lists = [(f"{context}sweep.values", value["values"])]
        elif isinstance(value, dict):
            lists = [(f"{context}{key}.{k}", v) for k, v in value.items()]
        else:
            lists = [(context + key, value)]
        for name, items in lists:
            if not isinstance(items, list):
                continue
            repeated = [x for i, x in enumerate(items) if x in items[:i]]
            if repeated:
                raise SpecError(
                    f"{where}: key {name!r}: values must be distinct, {repeated[0]!r} is given twice (in {items!r})"
                )


def _check_file_name(value, where: str, key: str) -> None:
    """``name`` and ``output`` become file names in --out: no directories, no '.'/'..'."""
    seps = {"/", "\\", os.sep} | ({os.altsep} if os.altsep else set())
    if not value.strip() or value in (".", "..") or any(c in value for c in seps) or "\0" in value:
        raise SpecError(
            f"{where}: key {key!r}: expected a file name (no path separator, not '.' or '..'), got {value!r}"
        )


def _unknown_estimator(name: str) -> bool:
    """Whether ``name`` is no registered estimator (registered includes those whose
    modules are missing, and plug-ins refused at registration, which are left out later)."""
    if name in available_estimators():
        return False
    # loads the pending plug-ins: only when a name is not known yet
    return name not in rejected_plugins() and name not in available_estimators()


def _check_estimator_names(table: dict, where: str, context: str) -> None:
    found = [(context + key, n) for key in _ESTIMATOR_LISTS if isinstance(table.get(key), list) for n in table[key]]
    found += [
        (context + key, n)
        for key in _ESTIMATOR_TABLES
        if isinstance(table.get(key), dict)
        for n in table[key]
        if not (key == "certifier_modes" and n == "default")
    ]
    for key, name in found:
        if _unknown_estimator(name):
            raise SpecError(
                f"{where}: key {key!r}: unknown estimator {name!r}; "
                f"available: {', '.join(available_estimators()) or 'none'}"
            )


def _check_per_benchmark(spec: dict, overrides: dict, prof: dict, profile: str, where: str) -> None:
    """Every per-benchmark table gives a value for every benchmark the spec runs on (its
    own or a 'default'), and names only registered benchmarks: found at load time, not
    when the cells are expanded (after --fresh has removed the old results)."""
    tables = [(spec, lambda key: f"profiles.{profile}.{key}" if key in prof else key)]
    tables += [
        (
            {**spec, **ov},
            lambda key, est=est, ov=ov: (
                f"profiles.{profile}.estimator_overrides.{est}.{key}"
                if key in ov
                else (f"profiles.{profile}.{key}" if key in prof else key)
            ),
        )
        for est, ov in overrides.items()
    ]
    known = set(benchmarks())
    for s, context in tables:
        for key in _PER_BENCHMARK:
            value = s.get(key)
            if not isinstance(value, dict):
                continue
            unknown = [b for b in value if b != "default" and b not in known]
            if unknown:
                raise SpecError(
                    f"{where}: key {context(key)!r}: unknown benchmark(s) {unknown} (the keys are "
                    f"benchmark names or 'default'); available: {', '.join(benchmarks())}"
                )
            if "default" not in value:
                missing = [b for b in s["benchmarks"] if b not in value]
                if missing:
                    raise SpecError(
                        f"{where}: key {context(key)!r}: no value for benchmark(s) {missing} and no "
                        f"'default' in {value!r}"
                    )


def load_spec(name_or_path: str, profile: str = "quick", *, systems: list[str] | None = None) -> dict:
    """Read, validate and resolve a spec for a profile.

    Returns a dict of the spec's keys with the profile's overrides applied, plus
    ``estimator_overrides`` (estimator -> keys), ``source`` and ``spec_hash``. With
    ``systems`` the spec runs on these systems instead of its ``benchmarks`` (part of the
    hash).

    Raises
    ------
    SpecError
        Unknown experiment or profile, invalid TOML, an unknown key, a wrong type or an
        empty range, named with the file and key.
    """
    if profile not in PROFILES:
        raise SpecError(f"unknown profile {profile!r}; use one of {', '.join(PROFILES)}")
    raw, where = _read_spec(name_or_path)
    kind = KINDS.get(raw.get("kind"))
    if kind is None:
        raise SpecError(f"{where}: key 'kind': expected one of {', '.join(KINDS)}, got {raw.get('kind')!r}")
    profiles = raw.pop("profiles", {})
    if not isinstance(profiles, dict) or not all(isinstance(v, dict) for v in profiles.values()):
        raise SpecError(f"{where}: key 'profiles': expected tables [profiles.<name>]")
    for p in profiles:
        if p not in PROFILES:
            raise SpecError(f"{where}: unknown profile [profiles.{p}]; profiles are {', '.join(PROFILES)}")
    _validate(raw, kind, where, "")
    prof = dict(profiles.get(profile, {}))
    overrides = prof.pop("estimator_overrides", {})
    _validate(prof, kind, where, f"profiles.{profile}.")
    if not isinstance(overrides, dict):
        raise SpecError(f"{where}: key 'profiles.{profile}.estimator_overrides': expected tables per estimator")
    for est, table in overrides.items():
        context = f"profiles.{profile}.estimator_overrides.{est}"
        if not isinstance(table, dict):
            raise SpecError(f"{where}: key {context!r}: expected a table")
        bad = set(table) - kind.per_estimator
        if bad:
            raise SpecError(
                f"{where}: key {context!r}: cannot override {sorted(bad)}; overridable: {sorted(kind.per_estimator)}"
            )
        _validate(table, kind, where, context + ".")
    for table, context in [(raw, ""), (prof, f"profiles.{profile}.")] + [
        (t, f"profiles.{profile}.estimator_overrides.{e}.") for e, t in overrides.items()
    ]:
        _check_distinct(table, where, context)
        _check_estimator_names(table, where, context)
    for est in overrides:
        if _unknown_estimator(est):
            raise SpecError(
                f"{where}: key 'profiles.{profile}.estimator_overrides.{est}': unknown estimator "
                f"{est!r}; available: {', '.join(available_estimators()) or 'none'}"
            )
    spec = {**raw, **prof}
    for key in ("name", "output"):
        if isinstance(spec.get(key), str):
            _check_file_name(spec[key], where, f"profiles.{profile}.{key}" if key in prof else key)
    if systems is not None:
        spec["benchmarks"] = check_systems(systems)
    missing = [k for k in kind.required if k not in spec]
    if missing:
        raise SpecError(f"{where}: missing key(s) {missing} for kind {kind.name!r} (profile {profile!r})")
    kind.check(spec, where)
    check_systems(spec["benchmarks"], f"{where}: key 'benchmarks'")
    _check_per_benchmark(spec, overrides, prof, profile, where)
    spec["estimator_overrides"] = overrides
    spec["profile"] = profile
    spec["source"] = where
    canonical = json.dumps({k: v for k, v in spec.items() if k != "source"}, sort_keys=True)
    spec["spec_hash"] = hashlib.sha256(canonical.encode()).hexdigest()[:16]
    return spec


def with_dependencies(names: Iterable[str], profile: str = "quick", *, systems: list[str] | None = None) -> list[str]:
    """The experiments, each preceded by those whose rows it reads (fig1 reads table1's)."""
    names = list(dict.fromkeys(names))
    for n in list(names):
        spec = load_spec(n, profile, systems=systems)
        for dep in KINDS[spec["kind"]].dependencies(spec):
            if dep not in names:
                names.insert(names.index(n), dep)
    return names


def resolve_estimators(specs: Iterable[dict], requested: list[str] | None = None) -> dict[str, list[str]]:
    """Experiment name -> estimators: the requested ones (which must be installed), or the
    installed ones among each spec's ``estimators`` (all installed ones without the key)."""
    specs = list(specs)
    installed = available_estimators(installed_only=True)
    if requested:
        requested = list(dict.fromkeys(requested))  # a name given twice counts once
        for name in requested:
            cls = estimator_class(name)  # unknown names raise with the list
            if name not in installed:
                raise RunnerError(f"estimator {name!r} is registered but needs modules {missing_modules(cls)}")
        return {s["name"]: list(requested) for s in specs}
    return {s["name"]: [e for e in s.get("estimators", installed) if e in installed] for s in specs}


def plan(
    names: Iterable[str],
    profile: str = "quick",
    *,
    estimators: list[str] | None = None,
    systems: list[str] | None = None,
) -> tuple[dict[str, dict], dict[str, list[str]]]:
    """Resolve experiment names (with their dependencies) into specs and estimators.

    Returns ``(specs, estimators)``: name -> resolved spec, name -> estimator names.
    """
    if systems is not None:
        check_systems(systems)
    specs: dict[str, dict] = {}
    for n in with_dependencies(names, profile, systems=systems):
        spec = load_spec(n, profile, systems=systems)
        other = specs.setdefault(spec["name"], spec)
        if other["source"] != spec["source"]:
            raise SpecError(f"two experiments named {spec['name']!r}: {other['source']} and {spec['source']}")
    ests = resolve_estimators(specs.values(), estimators)
    for name, spec in specs.items():
        KINDS[spec["kind"]].check_estimators(spec, ests[name])
    return specs, ests


# ----------------------------------------------------------------------------- cells
def expand(spec: dict, estimators: list[str], seed: int, rows: Iterable[dict] = ()) -> list[dict]:
    """The cells of a resolved spec for the given estimators, given the rows on disk
    (an estimator named twice counts once)."""
    return KINDS[spec["kind"]].expand(spec, list(dict.fromkeys(estimators)), seed, rows)


def unique_cells(cells: Iterable[dict]) -> list[dict]:
    """The cells, each ``cell_id`` once (the first keeps its place). Two different cells
    with the same id (spec values that print alike in the id) are a :class:`SpecError`:
    runs.csv would hold one id for two computations."""
    out: dict[str, dict] = {}
    for c in cells:
        other = out.setdefault(c["cell_id"], c)
        if other is not c and other != c:
            diff = sorted(k for k in set(other) | set(c) if other.get(k) != c.get(k))
            raise SpecError(
                f"two different cells have the id {c['cell_id']!r} "
                f"(they differ in {diff}); make the values that name them distinct"
            )
    return list(out.values())


def run_cell(cell: dict) -> list[dict]:
    """Compute one cell; returns its runs.csv rows (timing columns end in ``_s``).

    An estimator failure is a row with status ``failed`` and the message; only a bug
    in the framework escapes as an exception. A worker whose code differs from the
    runner's (``cell["code_version"]``, set by :meth:`Runner.run`) refuses the cell: its
    rows would be mixed with rows of other code.
    """
    mine = code_version()
    if cell.get("code_version", mine) != mine:
        raise RunnerError(
            f"cell {cell['cell_id']}: this worker runs roacompare {mine}, the runner "
            f"{cell['code_version']}; install the same code on every worker"
        )
    common = {k: "" for k in ROW_FIELDS}
    common.update(
        cell_id=cell["cell_id"],
        experiment=cell["experiment"],
        kind=cell["kind"],
        profile=cell["profile"],
        spec_hash=cell["spec_hash"],
        code_version=code_version(),
        benchmark=cell["benchmark"],
        estimator=cell.get("estimator", ""),
        estimator_params=cell.get("estimator_params", {}),
        seed=cell["seed"],
        points_per_dim=cell["points_per_dim"],
    )
    rows = []
    for r in KINDS[cell["unit"]].run(cell):
        row = {**common, **{k: v for k, v in r.items() if k in common}}
        if isinstance(row["estimator_params"], dict):
            row["estimator_params"] = json.dumps(row["estimator_params"], sort_keys=True)
        rows.append(row)
    return rows


_CODE_VERSION: str | None = None


def code_version() -> str:
    """Package version plus a hash of the framework's and built-in estimators' sources."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        from . import __version__

        h = hashlib.sha256()
        seen = set()
        for pkg in ("roacompare", "roacompare.estimators"):
            try:
                root = Path(str(resources.files(pkg)))
            except ModuleNotFoundError:
                continue
            for p in sorted(root.rglob("*.py")):
                if p.resolve() in seen:
                    continue
                seen.add(p.resolve())
                h.update(p.relative_to(root).as_posix().encode())
                h.update(p.read_bytes())
        _CODE_VERSION = f"{__version__}+{h.hexdigest()[:12]}"
    return _CODE_VERSION


def _system_fingerprint(system) -> str:
    """A hash of what a system's results depend on: its :meth:`~ControlSystem.key` but the
    dynamics function's identity (name, parameters, limits, weights, step), its gain
    range, hints and grid resolution, and its dynamics evaluated at fixed probe states
    and inputs in its domain (a changed constant inside ``f`` changes them)."""
    h = hashlib.sha256()
    key = system.key()
    h.update(repr(key[:1] + key[2:]).encode())
    for a in system.gain_range:
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    # a plug-in's own hint may be any object: its repr without the memory address of the
    # default object repr (which differs between processes and would refuse every resume)
    hints = sorted((k, re.sub(r" at 0x[0-9a-fA-F]+", "", repr(v))) for k, v in system.hints.items())
    h.update(json.dumps([hints, system.points_per_dim, bool(system.polynomial)]).encode())
    lo, hi = (np.asarray(a, float) for a in system.domain)
    rng = np.random.default_rng(20261220)
    X = lo + (hi - lo) * rng.random((64, len(lo)))
    U = np.ravel(system.u_max) * (2.0 * rng.random((64, system.n_inputs)) - 1.0)
    try:
        with np.errstate(all="ignore"):
            # in float32: another machine's libm may differ in the last bits of f's float64
            # values, and moving a results directory there must not look like a change
            h.update(np.ascontiguousarray(system.f(X, U), dtype=np.float32).tobytes())
    except Exception as exc:  # the run will name it; the fingerprint only needs to be stable
        h.update(type(exc).__name__.encode())
    return h.hexdigest()[:16]


def _estimator_fingerprint(name: str) -> str | None:
    """A hash of a plug-in estimator's module source (None for roacompare's own
    estimators, which :func:`code_version` covers, and for classes without a source file)."""
    cls = estimator_class(name)
    module = sys.modules.get(cls.__module__)
    if cls.__module__.split(".")[0] == "roacompare" or module is None:
        return None
    try:
        src = Path(inspect.getsourcefile(module) or "").read_bytes()
    except (TypeError, OSError):
        try:
            src = inspect.getsource(cls).encode()
        except (TypeError, OSError):
            return None
    return hashlib.sha256(src).hexdigest()[:16]


def input_fingerprints(specs: dict[str, dict], estimators: dict[str, list[str]]) -> dict[str, str]:
    """What the results of a run depend on besides the specs, the seed and roacompare's own
    code (:func:`code_version`): ``"system:<name>"`` for every system the specs run on
    (:func:`_system_fingerprint`) and ``"estimator:<name>"`` for every plug-in estimator
    they use (its module's source). :meth:`Runner.check_inputs` refuses to mix results of
    a system or plug-in that changed since they were written."""
    out = {}
    for name in dict.fromkeys(b for spec in specs.values() for b in spec["benchmarks"]):
        out[f"system:{name}"] = _system_fingerprint(benchmark(name))
    for name in dict.fromkeys(e for ests in estimators.values() for e in ests):
        fp = _estimator_fingerprint(name)
        if fp is not None:
            out[f"estimator:{name}"] = fp
    return out


# ----------------------------------------------------------------------------- storage
class RunsFile:
    """Append-only CSV of rows: one complete line per ``os.write``, fsynced."""

    def __init__(self, path: Path):
        self.path = path
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):  # a torn last line: drop it
                cut = data.rfind(b"\n") + 1
                with path.open("r+b") as fh:
                    fh.truncate(cut)
            with path.open(newline="") as fh:
                reader = csv.reader(fh)
                header = next(reader, None)
            if header is not None and header != ROW_FIELDS:
                raise RunnerError(
                    f"{path} has different columns than this version writes; use --fresh or another --out"
                )
            if header is None:
                path.unlink()
        if not path.exists():
            self.append([dict(zip(ROW_FIELDS, ROW_FIELDS))])

    def append(self, rows: list[dict]) -> None:
        """Append a cell's rows in one write, so a crash keeps all of them or none."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for row in rows:
            w.writerow([_fmt(row.get(k, "")) for k in ROW_FIELDS])
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, buf.getvalue().encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def rows(self) -> list[dict]:
        with self.path.open(newline="") as fh:
            return list(csv.DictReader(fh))


def _fmt(v):
    if isinstance(v, float):
        return repr(v)
    if v is None:
        return ""
    return v


# ----------------------------------------------------------------------------- executors
def _inprocess(cells, jobs, scheduler):
    for c in cells:
        yield run_cell(c)


#: The thread-count variables a library reads when it is first loaded (OpenMP's, which
#: torch's intra-op pool follows, and the BLAS libraries'): a worker sets them to its share.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _worker_threads(threads: int) -> None:
    """A worker process's initializer: its thread pools get ``threads`` threads, so
    ``jobs`` workers share the CPUs instead of each running one thread per CPU.

    The pools already loaded (numpy's BLAS) are limited by threadpoolctl; the libraries a
    cell loads later read :data:`THREAD_ENV`, set here where the user has not set them
    (torch sizes its intra-op pool by ``OMP_NUM_THREADS`` when it starts, and is limited
    directly when the worker inherited it started). Measured on a 2-core machine: two
    workers with OpenBLAS's default 2 threads each took 2.0x as long for the neural
    verified proofs as with 1 each, and with torch's default 2 threads each a soundness
    audit of a ``neural`` estimate (50 states, 600 steps) took 7.0 s instead of 0.75-1.0 s
    (its V's tanh by torch, 2 ms a call instead of 0.05)."""
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    if torch is not None and "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(threads)
    for var in THREAD_ENV:
        os.environ.setdefault(var, str(threads))
    threadpool_limits(limits=threads)


def _worker_init(threads: int, runner: int) -> None:
    """A pool worker's initializer: its threads (``_worker_threads``), and it exits when
    the runner ``runner`` (a pid) that started it dies (``_exit_with_parent``)."""
    _worker_threads(threads)
    _exit_with_parent(runner)


def _exit_with_parent(parent: int, interval: float = 1.0) -> None:
    """Exit this process once its parent, the process ``parent``, is gone (a daemon
    thread checks every ``interval`` seconds, and this call checks at once). A runner
    killed with SIGKILL left its pool's workers alive and idle for good, each blocked on
    a queue whose writers it holds itself; a cell they are running has nobody to write its
    rows. The parent's pid comes from the parent: a worker that read ``os.getppid()``
    itself and started slowly (a loaded machine) read it after a runner killed in the
    meantime, got its adopter's pid, and watched that for good."""
    import threading

    if os.getppid() != parent:
        os._exit(1)

    def watch():
        while True:
            time.sleep(interval)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="roacompare-parent-watch", daemon=True).start()


def process_pool(jobs: int):
    """A pool of ``jobs`` worker processes that share the CPUs: each worker's thread pools
    get ``cpu_count // jobs`` threads (see ``_worker_threads``), and each exits when the
    runner dies."""
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, initializer=_worker_init, initargs=(worker_share(jobs), os.getpid()))


def worker_share(jobs: int) -> int:
    """A worker's BLAS / OpenMP / torch threads when ``jobs`` workers share this machine's CPUs."""
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


def _processes(cells, jobs, scheduler):
    from concurrent.futures import as_completed

    pool = process_pool(jobs)
    try:
        futures = [pool.submit(run_cell, c) for c in cells]
        for f in as_completed(futures):
            yield f.result()
    except BaseException:
        # An interrupt, a cell's error or the caller closing the run: stop now. Waiting
        # for the running cells (minutes for a neural synthesis), or letting the cells
        # already queued to a worker start, would only compute rows nobody writes.
        _stop_workers(pool)
        raise
    pool.shutdown()


def _stop_workers(pool) -> None:
    """Cancel a process pool's pending cells and terminate its workers, running cells
    included (their rows are lost: the runner writes a cell's rows only once it returns)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:  # (it cancels the pending cells too)
        terminate()
        return
    # the workers, read before the shutdown (which lets the pool forget them)
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in workers:
        if p.is_alive():
            p.terminate()
    for p in workers:
        p.join()


def _dask(cells, jobs, scheduler):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise RunnerError("the dask executor needs the 'dask' extra: pip install 'roacompare[dask]'") from None
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise RunnerError(f"Dask scheduler at {scheduler!r} does not answer: {exc}") from None
        else:
            cluster = LocalCluster(
                host="127.0.0.1", n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        with client:
            futures = [client.submit(run_cell, c, pure=False) for c in cells]
            for f in as_completed(futures):
                yield f.result()
    finally:
        if cluster is not None:
            cluster.close()


EXECUTORS = {"inprocess": _inprocess, "processes": _processes, "dask": _dask}


#: Files a results directory of roacompare always has (also removed by ``--fresh`` for a
#: manifest written before the manifest listed its files).
_OWN_FILES = ("runs.csv", "manifest.json", "report.csv", "report.md")


class Runner:
    """Runs cells into ``<out>/runs.csv`` with resume.

    Parameters
    ----------
    out : path
        Output directory: new, empty, or a results directory of roacompare (one with
        its ``manifest.json``). A directory that holds files but no manifest is refused,
        so a run never mixes its files with, or deletes, files it did not write.
    profile : str
    seed : int
    fresh : bool
        Delete the previous results in ``out`` first: exactly the files the manifest
        lists as written by roacompare; anything else stays.
    """

    def __init__(self, out, *, profile: str, seed: int, fresh: bool = False):
        self.out = Path(out)
        self.profile, self.seed = profile, seed
        #: Every cell id of the experiments run, in the order their kinds expand them
        #: (stage by stage): the order of the tables' rows, whatever order the executor
        #: finished the cells in (runs.csv keeps that one).
        self.cell_order: list[str] = []
        self.manifest_path = self.out / "manifest.json"
        self.runs_path = self.out / "runs.csv"
        if self.out.exists() and not self.out.is_dir():
            raise RunnerError(f"--out {self.out} is a file, not a directory")
        if self.out.is_dir() and not self.manifest_path.exists():
            foreign = sorted(p.name for p in self.out.iterdir())
            if foreign:
                raise RunnerError(
                    f"--out {self.out} holds files but no roacompare manifest (manifest.json), e.g. "
                    f"{', '.join(foreign[:3])}: it is not a results directory of roacompare, and its files are "
                    f"not ours to mix with or delete; choose a new or empty directory for --out"
                )
        self.out.mkdir(parents=True, exist_ok=True)
        if fresh and self.manifest_path.exists():
            self._remove_own_files()
        self.manifest = self._check_manifest()
        self.runs = RunsFile(self.runs_path)
        self.record_outputs([self.runs_path])

    def _remove_own_files(self) -> None:
        try:
            listed = json.loads(self.manifest_path.read_text()).get("files", [])
        except (OSError, ValueError):
            listed = []
        for name in dict.fromkeys(list(listed) + list(_OWN_FILES)):
            path = self.out / name
            if path.parent == self.out and path.is_file():
                path.unlink()

    def _check_manifest(self) -> dict:
        mine = {
            "code_version": code_version(),
            "seed": self.seed,
            "profile": self.profile,
            "experiments": {},
            "files": ["manifest.json"],
        }
        if not self.manifest_path.exists():
            if self.runs_path.exists():
                raise RunnerError(f"{self.runs_path} exists without a manifest; use another --out")
            return mine
        old = json.loads(self.manifest_path.read_text())
        for key in ("code_version", "seed", "profile"):
            if old.get(key) != mine[key]:
                raise RunnerError(
                    f"{self.out} holds results of another {key.replace('_', ' ')} "
                    f"({old.get(key)!r}, now {mine[key]!r}); use --fresh or another --out"
                )
        mine["experiments"] = dict(old.get("experiments", {}))
        mine["inputs"] = dict(old.get("inputs", {}))
        mine["specs"] = dict(old.get("specs", {}))
        mine["files"] = list(dict.fromkeys(old.get("files", []) + mine["files"]))
        return mine

    def _write_manifest(self) -> None:
        tmp = self.manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.manifest, indent=2, sort_keys=True))
        os.replace(tmp, self.manifest_path)

    def record_outputs(self, paths: Iterable) -> None:
        """List files written into ``out`` in the manifest (``--fresh`` removes only these)."""
        names = [Path(p).name for p in paths if Path(p).parent.resolve() == self.out.resolve()]
        new = [n for n in names if n not in self.manifest["files"]]
        if new or not self.manifest_path.exists():
            self.manifest["files"] += new
            self._write_manifest()

    def check_inputs(self, fingerprints: dict[str, str]) -> None:
        """Refuse results of a system or plug-in estimator that changed since they were
        written (:func:`input_fingerprints`: a user's own system with another constant in
        its dynamics read the old rows back as done); record the new ones."""
        old = self.manifest.setdefault("inputs", {})
        changed = [k for k, v in fingerprints.items() if k in old and old[k] != v]
        if changed:
            what = ", ".join(f"{k.split(':', 1)[0]} {k.split(':', 1)[1]!r}" for k in changed)
            raise RunnerError(
                f"{self.out} holds results computed with another definition of {what} (its "
                f"dynamics, limits, parameters, hints or source changed since); use --fresh or "
                f"another --out"
            )
        if any(old.get(k) != v for k, v in fingerprints.items()):
            old.update(fingerprints)
            self._write_manifest()

    def register(self, spec: dict) -> None:
        """Record a spec's hash, refusing a different spec of the same name."""
        old = self.manifest["experiments"].get(spec["name"])
        if old is not None and old != spec["spec_hash"]:
            raise RunnerError(
                f"{self.out} holds results of experiment {spec['name']!r} from a different spec "
                f"(hash {old}, now {spec['spec_hash']}); use --fresh or another --out"
            )
        self.manifest["experiments"][spec["name"]] = spec["spec_hash"]
        # the resolved spec too: a later command's report describes this experiment from it
        self.manifest.setdefault("specs", {})[spec["name"]] = json.loads(json.dumps(spec))
        self._write_manifest()

    def earlier_specs(self, specs: dict[str, dict]) -> dict[str, dict]:
        """The experiments an earlier command ran into ``out`` that ``specs`` (this
        command's) does not hold: name -> resolved spec, as the manifest recorded it (a
        manifest of other code is refused before this, so every experiment has one)."""
        recorded = self.manifest.get("specs", {})
        return {
            name: recorded[name]
            for name, h in self.manifest["experiments"].items()
            if name not in specs and recorded.get(name, {}).get("spec_hash") == h
        }

    def done(self) -> dict[str, dict]:
        return {r["cell_id"]: r for r in self.runs.rows()}

    def done_rows(self) -> list[dict]:
        return self.runs.rows()

    def run_experiments(
        self,
        specs: dict[str, dict],
        estimators: dict[str, list[str]],
        *,
        executor: str = "inprocess",
        jobs: int = 1,
        scheduler: str | None = None,
        progress: bool = True,
    ) -> tuple[int, int]:
        """Register the specs and run their cells in stages until no kind has new cells.

        Returns (computed, skipped) over all stages.
        """
        self.check_inputs(input_fingerprints(specs, estimators))
        for spec in specs.values():
            self.register(spec)
        seen: set[str] = set()
        computed = skipped = 0
        stage = 0
        while True:
            rows = self.done_rows()
            cells = [
                c
                for spec in specs.values()
                for c in expand(spec, estimators[spec["name"]], self.seed, rows)
                if c["cell_id"] not in seen
            ]
            if not cells:
                return computed, skipped
            stage += 1
            seen.update(c["cell_id"] for c in cells)
            self.cell_order += list(dict.fromkeys(c["cell_id"] for c in cells))  # none seen before
            c, s = self.run(
                cells, executor=executor, jobs=jobs, scheduler=scheduler, progress=progress, stage=f"stage {stage}"
            )
            computed, skipped = computed + c, skipped + s

    def run(
        self,
        cells: list[dict],
        *,
        executor: str = "inprocess",
        jobs: int = 1,
        scheduler: str | None = None,
        progress: bool = True,
        stage: str = "cells",
    ) -> tuple[int, int]:
        """Run the cells not on disk yet. Returns (computed, skipped)."""
        if executor not in EXECUTORS:
            raise RunnerError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
        done = self.done()
        cells = unique_cells(cells)  # a cell id is written once
        todo = [c for c in cells if c["cell_id"] not in done]
        skipped = len(cells) - len(todo)
        if not todo:
            return 0, skipped
        todo = [{**c, "code_version": code_version()} for c in todo]
        costs = {c["cell_id"]: KINDS[c["unit"]].cost(c) for c in todo}
        bar = Progress(todo, costs, stage=stage, enabled=progress)
        n = 0
        try:
            for rows in EXECUTORS[executor](todo, jobs, scheduler):
                self.runs.append(rows)
                n += 1
                bar.update(rows[0]["cell_id"])
        finally:
            bar.close()
        return n, skipped


class Progress:
    """Progress of a stage: cells done/total and an ETA from the cells' planned costs
    (:meth:`roacompare.kinds.ExperimentKind.cost`) scaled by the time measured so far.

    On a terminal a tqdm bar on stderr; elsewhere (a pipe, CI, nohup) one plain line at
    most every ``every`` seconds (and at the end). Disabled: silent.
    """

    def __init__(
        self, cells, costs: dict[str, float], *, stage: str, enabled: bool = True, every: float = 30.0, stream=None
    ):
        self.stream = sys.stderr if stream is None else stream
        self.total = len(cells)
        self.costs = costs
        self.total_cost = float(sum(costs.values())) or 1.0
        self.done_cost = 0.0
        self.n = 0
        self.stage = stage
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.every = every
        self.enabled = enabled
        self.bar = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total,
                desc=stage,
                unit="cell",
                file=self.stream,
                dynamic_ncols=True,
                bar_format="{desc}: {n_fmt}/{total_fmt} cells |{bar}| {elapsed} elapsed{postfix}",
            )

    def eta(self) -> float:
        """Seconds left: the remaining planned cost at the measured time per unit of cost."""
        if self.done_cost <= 0:
            return float("nan")
        return (time.perf_counter() - self.t0) / self.done_cost * (self.total_cost - self.done_cost)

    def update(self, cell_id: str) -> None:
        self.n += 1
        self.done_cost += self.costs.get(cell_id, 1.0)
        if not self.enabled:
            return
        eta = self.eta()
        if self.bar is not None:
            self.bar.set_postfix_str(f"~{eta:.0f}s left, last {cell_id[:40]}", refresh=False)
            self.bar.update(1)
            return
        now = time.perf_counter()
        if now - self.last >= self.every or self.n == self.total:
            self.last = now
            self.stream.write(
                f"[{self.stage}] {self.n}/{self.total} cells, {now - self.t0:.0f}s elapsed, ~{eta:.0f}s left\n"
            )
            self.stream.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ----------------------------------------------------------------------------- plan
def _cache_path() -> Path:
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "roacompare" / "calibration.json"


def calibrate(
    estimator,
    params: dict,
    system_name: str,
    overrides: dict,
    points_per_dim: int,
    cache: dict | None = None,
    progress=None,
    threads: int | None = None,
) -> dict:
    """Measured seconds of one estimate: ``cold`` (a fresh estimator at K_LQR) and ``warm``
    (the same instance at a gain 2 % away, as inside a PSO). ``estimator`` None is the
    reference ROA. ``threads``: the BLAS / OpenMP threads the probe runs under (a
    worker's share of the CPUs, which estimators that size themselves to the process,
    such as ``neural``'s ``threads="auto"``, follow); None: the process's. Results are
    cached by code version, machine (:func:`roacompare.report.machine_description`: CPU
    model, family, count and vector extension, so a home directory shared by different
    machines keeps each one's probes) and arguments; ``progress(estimator, system_name,
    points_per_dim)`` is called before a probe runs (not for a cached one)."""
    from .report import machine_description

    key = json.dumps(
        [code_version(), machine_description(), estimator, params, system_name, overrides, points_per_dim, threads],
        sort_keys=True,
        default=str,
    )
    if cache is not None and key in cache:
        return cache[key]
    if progress:
        progress(estimator, system_name, points_per_dim)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=threads) if threads is not None else contextlib.nullcontext():
        out = _probe(estimator, params, system_name, overrides, points_per_dim)
    if cache is not None:
        cache[key] = out
        _save_cache(cache)  # after every probe: an interrupted plan keeps what it measured
    return out


def _probe(estimator, params, system_name, overrides, points_per_dim) -> dict:
    system = benchmark(system_name, **overrides)
    grid = StateGrid(system, points_per_dim)
    _ = grid.points, grid.boundary  # built outside the timing
    K = lqr_gain(system)
    t0 = time.perf_counter()
    if estimator is None:
        reference_roa(system, K, grid)
        cold = warm = time.perf_counter() - t0
    else:
        est = get_estimator(estimator, **params)
        est.estimate(system, K, grid)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        est.estimate(system, K * np.array(1.02), grid)
        warm = time.perf_counter() - t0
    return {"cold": cold, "warm": warm}


def _save_cache(cache: dict) -> None:
    path = _cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(cache))
        os.replace(tmp, path)
    except OSError:
        pass


def project(
    specs: dict[str, dict], estimators: dict[str, list[str]], *, seed: int = 0, workers: int = 1, progress=None
):
    """Plan a run without running it: cells per experiment and estimator, and the
    projected wall time from calibrated per-estimate costs (:func:`calibrate`), on
    ``workers`` parallel workers.

    Returns a pandas DataFrame, one row per (experiment, estimator): ``cells``,
    ``estimates``, ``cpu_s`` (summed over cells) and ``wall_s`` (``cpu_s / workers`` for
    the group; the total projection is in the last row).
    """
    path = _cache_path()
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):
        cache = {}
    threads = worker_share(workers)
    rows = []
    for spec in specs.values():
        kind = KINDS[spec["kind"]]
        cells = kind.expand(spec, estimators[spec["name"]], seed, [])
        # stage 2 from stand-in stage-1 rows (K_LQR for every synthesized gain)
        fake = [
            dict(
                cell_id=c["cell_id"],
                experiment=spec["name"],
                spec_hash=spec["spec_hash"],
                kind=c["kind"],
                benchmark=c["benchmark"],
                estimator=c.get("estimator", ""),
                objective=c.get("objective"),
                status="ok",
                K=_lqr_json(c["benchmark"]),
            )
            for c in cells
        ]
        more = [
            c
            for c in kind.expand(spec, estimators[spec["name"]], seed, fake)
            if c["cell_id"] not in {x["cell_id"] for x in cells}
        ]
        for c in cells + more:
            t = n = 0.0
            for est, par, b, ov, ppd, count, warm in kind.planned_estimates(c):
                m = calibrate(est, par, b, ov, ppd, cache, progress, threads=threads)
                t += count * m["warm" if warm else "cold"]
                n += count
            rows.append(
                dict(
                    experiment=spec["name"], estimator=c.get("estimator") or "(scoring)", cells=1, estimates=n, cpu_s=t
                )
            )
    df = pd.DataFrame(rows, columns=["experiment", "estimator", "cells", "estimates", "cpu_s"])
    df = df.groupby(["experiment", "estimator"], sort=False, as_index=False).sum()
    df["wall_s"] = df["cpu_s"] / workers
    total = dict(
        experiment="total",
        estimator=f"{workers} worker(s)",
        cells=df["cells"].sum(),
        estimates=df["estimates"].sum(),
        cpu_s=df["cpu_s"].sum(),
        wall_s=df["cpu_s"].sum() / workers,
    )
    return pd.concat([df, pd.DataFrame([total])], ignore_index=True)


def _lqr_json(name):
    return json.dumps(lqr_gain(benchmark(name)).tolist())
