"""Experiment runner: specs -> cells -> executors -> long-form ``runs.csv``, with resume.

A spec (TOML in the ``experiments`` package, or a path) names a *kind* and its settings,
with per-profile overrides under ``[profiles.<name>]`` and per-estimator overrides under
``[profiles.<name>.estimator_overrides.<estimator>]``. It expands into cells
(experiment x benchmark x sweep value x estimator x swarm size x objective x run), each
a pure function of its settings and a seed derived from the run seed and the cell id,
so any executor (in-process, a local process pool, a Dask cluster) gives the same rows.

Rows are appended to ``runs.csv`` one complete line per write, fsynced, as cells finish;
a manifest (``manifest.json``) records the code version, seed, profile and spec hashes,
and a rerun with the same settings skips the cells already on disk. A changed spec, seed,
profile or code version is refused with a message, never mixed in.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

__all__ = ["SpecError", "RunnerError", "load_spec", "available_experiments", "expand", "expand_evaluations",
           "run_cell",
           "Runner", "ROW_FIELDS", "PROFILES", "code_version"]

PROFILES = ("smoke", "quick", "paper")

#: Columns of runs.csv, fixed. Timing columns end in ``_s``; everything else is
#: deterministic for a given spec, seed and code version.
ROW_FIELDS = [
    "cell_id", "experiment", "kind", "profile", "spec_hash", "code_version", "benchmark",
    "sweep_parameter", "sweep_value", "estimator", "estimator_params", "objective", "w1", "w2",
    "particles", "run", "seed", "points_per_dim", "n_points", "status", "K", "fitness", "J",
    "count", "fraction", "J_lqr", "count_lqr", "pct_cost", "pct_roa", "iterations", "evaluations",
    "estimates", "stop_reason", "pso_parameters", "failures", "level", "certified", "message",
    "gain_id", "gain_source", "count_sampling", "tightness", "coverage", "outside", "audit_n",
    "audit_failed", "audit_left_domain", "audit_left_set", "audit_undecided", "audit_worst", "undecided", "front",
    "wall_time_s", "estimate_time_s",
]


class SpecError(ValueError):
    """A malformed experiment spec: the message names the file, the key and what was expected."""


class RunnerError(RuntimeError):
    """The runner refuses to proceed (mixed results, unreachable scheduler, ...)."""


# ----------------------------------------------------------------------------- specs
def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _list_of(pred, what, nonempty=True):
    def check(v):
        if not isinstance(v, list) or (nonempty and not v) or not all(pred(x) for x in v):
            return f"a {'non-empty ' if nonempty else ''}list of {what}"
        return None

    return check


def _scalar(pred, what):
    return lambda v: None if pred(v) else what


def _per_benchmark(check_value, what):
    def check(v):
        if isinstance(v, dict):
            if not v or not all(isinstance(k, str) for k in v):
                return f"{what}, or a table of benchmark name (or 'default') -> {what}"
            for val in v.values():
                if check_value(val) is not None:
                    return f"{what}, or a table of benchmark name (or 'default') -> {what}"
            return None
        return check_value(v)

    return check


def _sweep(v):
    if not isinstance(v, dict) or set(v) != {"parameter", "values"} or not isinstance(v["parameter"], str) \
            or not isinstance(v["values"], list) or not v["values"] or not all(_is_num(x) for x in v["values"]):
        return "a table {parameter = NAME, values = [numbers, ...]} with a non-empty list"
    return None


def _estimator_params(v):
    if not isinstance(v, dict) or not all(isinstance(k, str) and isinstance(p, dict) for k, p in v.items()):
        return "a table of estimator name -> table of hyperparameters"
    return None


_STR = _scalar(lambda v: isinstance(v, str) and v != "", "a non-empty string")
_POS_INT = _scalar(lambda v: _is_int(v) and v >= 1, "an integer >= 1")
_NONNEG_INT = _scalar(lambda v: _is_int(v) and v >= 0, "an integer >= 0")
_STRS = _list_of(lambda x: isinstance(x, str) and x, "strings")
_INTS_GE2 = _list_of(lambda x: _is_int(x) and x >= 2, "integers >= 2")
_PPD = _per_benchmark(_scalar(lambda v: _is_int(v) and v >= 2, "an integer >= 2"), "an integer >= 2")

_COMMON = {"name": _STR, "kind": _STR, "description": _STR, "benchmarks": _STRS, "estimators": _STRS,
           "estimator_params": _estimator_params}

KINDS: dict[str, dict[str, Callable]] = {
    "synthesis": {
        **_COMMON,
        "objectives": _list_of(lambda x: x in ("K_O", "K_max"), "objective names ('K_O', 'K_max')"),
        "particles": _list_of(lambda x: _is_int(x) and x >= 1, "integers >= 1"),
        "weights": _scalar(lambda v: isinstance(v, list) and len(v) == 2 and all(_is_num(x) and x >= 0 for x in v)
                           and any(x > 0 for x in v), "two non-negative numbers [w1, w2], not both 0"),
        "variant": _scalar(lambda v: v in ("trelea", "classic"), "'trelea' or 'classic'"),
        "runs": _POS_INT, "max_iter": _NONNEG_INT, "patience": _POS_INT, "points_per_dim": _PPD,
        "sweep": _sweep,
    },
    "grid_sweep": {**_COMMON, "points": _per_benchmark(_INTS_GE2, "a non-empty list of integers >= 2")},
    "trajectories": {
        **_COMMON, "gains_from": _STR,
        "initial_states": _list_of(lambda x: isinstance(x, list) and x and all(_is_num(y) for y in x),
                                   "lists of numbers"),
        "labels": _STRS, "steps": _POS_INT, "every": _POS_INT,
    },
}
_COMPARISON = {
    k: v for k, v in KINDS["synthesis"].items() if k != "sweep"
}
_COMPARISON.update({
    "sample_gains": _NONNEG_INT,
    "pareto_weights": _list_of(lambda x: isinstance(x, list) and len(x) == 2 and all(_is_num(y) and y >= 0 for y in x)
                               and any(y > 0 for y in x), "pairs [w1, w2] of non-negative numbers, not both 0",
                               nonempty=False),
    "pareto_estimators": _list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "evaluators": _list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "certifier_modes": _per_benchmark(_list_of(lambda x: x in ("grid", "lipschitz", "clipped"), "certifier modes"),
                                      "a list of certifier modes"),
    "audit_samples": _NONNEG_INT, "audit_steps": _POS_INT, "audit_substeps": _POS_INT,
    "reference_horizon": _POS_INT,
})
KINDS["comparison"] = _COMPARISON

REQUIRED = {
    "synthesis": ["name", "kind", "benchmarks", "objectives", "particles", "runs", "max_iter", "patience",
                  "points_per_dim", "weights"],
    "grid_sweep": ["name", "kind", "benchmarks", "points"],
    "trajectories": ["name", "kind", "gains_from", "benchmarks", "initial_states", "labels", "steps"],
    "comparison": ["name", "kind", "benchmarks", "objectives", "particles", "max_iter", "patience", "points_per_dim",
                   "weights", "sample_gains"],
}
_PER_ESTIMATOR = {"points_per_dim", "max_iter", "patience", "runs", "particles", "points"}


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


def _validate(table: dict, kind: str, where: str, context: str) -> None:
    schema = KINDS[kind]
    for key, value in table.items():
        if key not in schema:
            raise SpecError(f"{where}: unknown key {context + key!r} for kind {kind!r}; "
                            f"known keys: {', '.join(sorted(schema))}")
        problem = schema[key](value)
        if problem:
            raise SpecError(f"{where}: key {context + key!r}: expected {problem}, got {value!r}")


def load_spec(name_or_path: str, profile: str = "quick") -> dict:
    """Read, validate and resolve a spec for a profile.

    Returns a dict of the spec's keys with the profile's overrides applied, plus
    ``estimator_overrides`` (estimator -> keys), ``source`` and ``spec_hash``.

    Raises
    ------
    SpecError
        Unknown experiment or profile, invalid TOML, an unknown key, a wrong type or an
        empty range, named with the file and key.
    """
    if profile not in PROFILES:
        raise SpecError(f"unknown profile {profile!r}; use one of {', '.join(PROFILES)}")
    raw, where = _read_spec(name_or_path)
    kind = raw.get("kind")
    if kind not in KINDS:
        raise SpecError(f"{where}: key 'kind': expected one of {', '.join(KINDS)}, got {kind!r}")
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
        if not isinstance(table, dict):
            raise SpecError(f"{where}: key 'profiles.{profile}.estimator_overrides.{est}': expected a table")
        bad = set(table) - _PER_ESTIMATOR
        if bad:
            raise SpecError(f"{where}: key 'profiles.{profile}.estimator_overrides.{est}': cannot override "
                            f"{sorted(bad)}; overridable: {sorted(_PER_ESTIMATOR)}")
        _validate(table, kind, where, f"profiles.{profile}.estimator_overrides.{est}.")
    spec = {**raw, **prof}
    missing = [k for k in REQUIRED[kind] if k not in spec]
    if missing:
        raise SpecError(f"{where}: missing key(s) {missing} for kind {kind!r} (profile {profile!r})")
    if kind == "trajectories" and len(spec["labels"]) != len(spec["initial_states"]):
        raise SpecError(f"{where}: 'labels' must have one entry per initial state")
    from .systems import benchmarks

    unknown = [b for b in spec["benchmarks"] if b not in benchmarks()]
    if unknown:
        raise SpecError(f"{where}: key 'benchmarks': unknown benchmark(s) {unknown}; "
                        f"available: {', '.join(benchmarks())}")
    spec["estimator_overrides"] = overrides
    spec["profile"] = profile
    spec["source"] = where
    canonical = json.dumps({k: v for k, v in spec.items() if k != "source"}, sort_keys=True)
    spec["spec_hash"] = hashlib.sha256(canonical.encode()).hexdigest()[:16]
    return spec


def _per_key(value, key):
    """A spec value given once, or per benchmark / estimator name with a 'default'."""
    if isinstance(value, dict):
        if key in value:
            return value[key]
        if "default" in value:
            return value["default"]
        raise SpecError(f"no value for {key!r} and no 'default' in {value!r}")
    return value


# ----------------------------------------------------------------------------- cells
def _seed(global_seed: int, cell_id: str) -> int:
    return int(hashlib.sha256(f"{global_seed}:{cell_id}".encode()).hexdigest()[:8], 16)


def expand(spec: dict, estimators: list[str], seed: int) -> list[dict]:
    """The cells of a resolved spec for the given estimators: plain dicts (picklable)."""
    kind = spec["kind"]
    cells = []
    if kind == "trajectories":
        return cells
    for est in estimators:
        ov = spec["estimator_overrides"].get(est, {})
        s = {**spec, **ov}
        params = spec.get("estimator_params", {}).get(est, {})
        for b in s["benchmarks"]:
            if kind == "comparison":
                cells += _comparison_syntheses(spec, s, b, est, params, seed)
                continue
            if kind == "grid_sweep":
                for n in _per_key(s["points"], b):
                    cid = f"{spec['name']}/{b}/{est}/N{n}"
                    cells.append(dict(cell_id=cid, experiment=spec["name"], kind=kind, benchmark=b, estimator=est,
                                      estimator_params=params, points_per_dim=n, seed=_seed(seed, cid),
                                      profile=spec["profile"], spec_hash=spec["spec_hash"]))
                continue
            sweep = s.get("sweep")
            values = [None] if sweep is None else sweep["values"]
            for value in values:
                for p in s["particles"]:
                    for obj in s["objectives"]:
                        for r in range(s["runs"]):
                            sw = "" if value is None else f"/{sweep['parameter']}={value:g}"
                            cid = f"{spec['name']}/{b}{sw}/{est}/{obj}/p{p}/r{r}"
                            cells.append(dict(
                                cell_id=cid, experiment=spec["name"], kind=kind, benchmark=b, estimator=est,
                                estimator_params=params, objective=obj,
                                weights=spec["weights"] if obj == "K_O" else [0.0, 1.0], particles=p, run=r,
                                points_per_dim=_per_key(s["points_per_dim"], b),
                                max_iter=s["max_iter"], patience=s["patience"], variant=s.get("variant", "trelea"),
                                sweep_parameter=None if sweep is None else sweep["parameter"], sweep_value=value,
                                seed=_seed(seed, cid), profile=spec["profile"], spec_hash=spec["spec_hash"]))
    return cells


def _comparison_syntheses(spec, s, b, est, params, seed):
    """Stage 1 of a comparison: each estimator's K_O and K_max (cross-evaluation) and, for
    the Pareto front, a sweep of weights; the visited front is recorded."""
    jobs = [(obj, spec["weights"] if obj == "K_O" else [0.0, 1.0]) for obj in s["objectives"]]
    if est in spec.get("pareto_estimators", [est]):
        jobs += [(f"w={w[0]:g},{w[1]:g}", list(w)) for w in spec.get("pareto_weights", [])]
    out = []
    for obj, w in jobs:
        cid = f"{spec['name']}/{b}/{est}/{obj}/p{s['particles'][0]}"
        out.append(dict(cell_id=cid, experiment=spec["name"], kind="synthesis", benchmark=b, estimator=est,
                        estimator_params=params, objective=obj if obj in ("K_O", "K_max") else None, weights=w,
                        particles=s["particles"][0], run=0, points_per_dim=_per_key(s["points_per_dim"], b),
                        max_iter=s["max_iter"], patience=s["patience"], variant=s.get("variant", "trelea"),
                        sweep_parameter=None, sweep_value=None, record_front=True, seed=_seed(seed, cid),
                        profile=spec["profile"], spec_hash=spec["spec_hash"]))
    return out


def expand_evaluations(spec: dict, estimators: list[str], seed: int, rows: Iterable[dict]) -> list[dict]:
    """Stage 2 of a comparison: one cell per (benchmark, gain) that scores the gain with
    every estimator (and certifier mode) against ``sampling``: the synthesizing
    ``estimators`` plus the spec's installed ``evaluators``. Gains: K_LQR, a seeded
    sample of stabilizing gains from the gain range, and the stage-1 K_O and K_max."""
    from .closedloop import ClosedLoop
    from .lqr import lqr_gain
    from .systems import benchmark

    evaluators = []
    modes = spec.get("certifier_modes", ["grid"])
    from .registry import available_estimators, estimator_class

    installed = available_estimators(installed_only=True)
    scorers = list(dict.fromkeys(estimators + [e for e in spec.get("evaluators", []) if e in installed]))
    for est in scorers:
        params = spec.get("estimator_params", {}).get(est, {})
        cls = estimator_class(est)
        if cls.certified and "certifier" in cls.param_names() and "certifier" not in params:
            evaluators += [(est, {**params, "certifier": m}) for m in _per_key(modes, est)]
        else:
            evaluators.append((est, params))
    if "sampling" not in scorers:
        evaluators.append(("sampling", {}))
    synth = {}
    for r in rows:
        if r.get("experiment") == spec["name"] and r.get("kind") == "synthesis" and r.get("objective") in ("K_O", "K_max") \
                and r.get("status") in ("ok", "inaccurate") and r.get("spec_hash") == spec["spec_hash"]:
            synth[(r["benchmark"], r["estimator"], r["objective"])] = json.loads(r["K"])
    cells = []
    for b in spec["benchmarks"]:
        system = benchmark(b)
        gains = [("K_LQR", "K_LQR", lqr_gain(system).tolist())]
        rng = np.random.default_rng(_seed(seed, f"{spec['name']}/{b}/sample"))
        lo, hi = system.gain_range
        tries = 0
        k = 0
        while k < spec["sample_gains"] and tries < 200 * max(1, spec["sample_gains"]):
            tries += 1
            K = lo + (hi - lo) * rng.random(lo.shape)
            if ClosedLoop(system, K).is_stable:
                gains.append((f"sample{k}", "sample", K.tolist()))
                k += 1
        for (bb, est, obj), K in sorted(synth.items()):
            if bb == b:
                gains.append((f"{obj}[{est}]", f"{obj}[{est}]", K))
        n = _per_key(spec["points_per_dim"], b)
        for gid, source, K in gains:
            cid = f"{spec['name']}/{b}/eval/{gid}"
            cells.append(dict(cell_id=cid, experiment=spec["name"], kind="evaluation", benchmark=b, gain_id=gid,
                              gain_source=source, K=K, evaluators=evaluators, points_per_dim=n,
                              audit_samples=spec.get("audit_samples", 100), audit_steps=spec.get("audit_steps", 1000),
                              audit_substeps=spec.get("audit_substeps", 10),
                              reference_horizon=spec.get("reference_horizon", 4), seed=_seed(seed, cid),
                              profile=spec["profile"], spec_hash=spec["spec_hash"], estimator="", estimator_params={}))
    return cells


def _evaluate(cell: dict) -> list[dict]:
    from . import StateGrid, benchmark, get_estimator, lqr_cost
    from .compare import audit, tightness

    system = benchmark(cell["benchmark"])
    grid = StateGrid(system, cell["points_per_dim"])
    K = np.array(cell["K"], float)
    # The reference simulates longer than the sampling estimator's default, so slowly
    # converging gains from the range are decided rather than counted outside.
    reference = get_estimator("sampling", horizon=cell.get("reference_horizon", 4) * system.horizon)
    ref = reference.estimate(system, K, grid)
    undecided = ref.diagnostics.get("undecided_fraction", 0.0) * grid.n_points
    rows = []
    for name, params in cell["evaluators"]:
        t0 = time.perf_counter()
        row = {k: "" for k in ROW_FIELDS}
        row.update(cell_id=cell["cell_id"], experiment=cell["experiment"], kind="evaluation",
                   profile=cell["profile"], spec_hash=cell["spec_hash"], code_version=code_version(),
                   benchmark=cell["benchmark"], estimator=name, estimator_params=json.dumps(params, sort_keys=True),
                   seed=cell["seed"], points_per_dim=cell["points_per_dim"], n_points=grid.n_points,
                   gain_id=cell["gain_id"], gain_source=cell["gain_source"],
                   K=json.dumps(np.round(K, 12).tolist()), J=lqr_cost(system, K), count_sampling=ref.count,
                   undecided=int(round(undecided)))
        try:
            e = get_estimator(name, **params).estimate(system, K, grid)
            t = tightness(e, ref)
            row.update(status=e.status, count=e.count, fraction=e.fraction, certified=e.certified,
                       level="" if e.level is None else e.level, message=e.message, tightness=t["ratio"],
                       coverage=t["coverage"], outside=t["outside"], estimate_time_s=e.wall_time)
            if e.certified and cell["audit_samples"] > 0:
                a = audit(e, system, n=cell["audit_samples"], steps=cell["audit_steps"],
                          substeps=cell["audit_substeps"], seed=cell["seed"])
                row.update(audit_n=a["n_sampled"], audit_failed=a["n_failed"], audit_left_domain=a["n_left_domain"],
                           audit_left_set=a["n_left_set"], audit_undecided=a["n_undecided"],
                           audit_worst="" if a["worst_state"] is None else json.dumps(a["worst_state"]))
        except Exception as exc:
            row.update(status="failed", message=f"{type(exc).__name__}: {exc}")
        row["wall_time_s"] = time.perf_counter() - t0
        rows.append(row)
    return rows


def run_cell(cell: dict):
    """Compute one cell; returns its runs.csv row (timing columns end in ``_s``).

    An estimator failure is a row with status ``failed`` and the message; only a bug
    in the framework escapes as an exception. An evaluation cell returns a list of rows
    (one per estimator).
    """
    if cell["kind"] == "evaluation":
        return _evaluate(cell)
    from . import StateGrid, benchmark, get_estimator, lqr_gain
    from .synthesis import synthesize

    t0 = time.perf_counter()
    row = {k: "" for k in ROW_FIELDS}
    row.update(cell_id=cell["cell_id"], experiment=cell["experiment"], kind=cell["kind"], profile=cell["profile"],
               spec_hash=cell["spec_hash"], code_version=code_version(), benchmark=cell["benchmark"],
               estimator=cell["estimator"], estimator_params=json.dumps(cell["estimator_params"], sort_keys=True),
               seed=cell["seed"], points_per_dim=cell["points_per_dim"])
    overrides = {}
    if cell.get("sweep_parameter"):
        overrides[cell["sweep_parameter"]] = cell["sweep_value"]
        row.update(sweep_parameter=cell["sweep_parameter"], sweep_value=cell["sweep_value"])
    try:
        system = benchmark(cell["benchmark"], **overrides)
        est = get_estimator(cell["estimator"], **cell["estimator_params"])
        grid = StateGrid(system, cell["points_per_dim"])
        row["n_points"] = grid.n_points
        if cell["kind"] == "grid_sweep":
            K = lqr_gain(system)
            t1 = time.perf_counter()
            e = est.estimate(system, K, grid)
            dt = time.perf_counter() - t1
            row.update(status=e.status, K=json.dumps(np.round(K, 12).tolist()), count=e.count,
                       fraction=e.fraction, level="" if e.level is None else e.level, certified=e.certified,
                       message=e.message, estimate_time_s=dt)
        else:
            res = synthesize(system, est, cell["weights"], objective=cell["objective"], particles=cell["particles"],
                             seed=cell["seed"], grid=grid, max_iter=cell["max_iter"], patience=cell["patience"],
                             variant=cell["variant"], record=cell.get("record_front", False))
            rec = res.to_record()
            if res.visited is not None:
                from .compare import pareto_front

                v = res.visited
                idx = pareto_front(v["J"], v["count"])[:64]
                rec["front"] = json.dumps([[float(v["J"][i]), int(v["count"][i])] + np.round(v["K"][i], 8).ravel().tolist()
                                           for i in idx])
            rec["level"] = "" if res.estimate.level is None else res.estimate.level
            rec["certified"] = res.estimate.certified
            row.update({k: v for k, v in rec.items() if k in row and k not in ("seed",)})
            row.update(particles=cell["particles"], run=cell["run"], objective=rec["objective"])
    except Exception as exc:  # recorded, the run goes on
        row.update(status="failed", message=f"{type(exc).__name__}: {exc}")
        if cell["kind"] != "grid_sweep":
            row.update(objective=cell["objective"], particles=cell["particles"], run=cell["run"])
    row["wall_time_s"] = time.perf_counter() - t0
    return row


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
                raise RunnerError(f"{path} has different columns than this version writes; use --fresh "
                                  f"or another --out")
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


def _processes(cells, jobs, scheduler):
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_cell, c) for c in cells]
        try:
            for f in as_completed(futures):
                yield f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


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
            cluster = LocalCluster(host="127.0.0.1", n_workers=jobs, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        with client:
            futures = [client.submit(run_cell, c, pure=False) for c in cells]
            for f in as_completed(futures):
                yield f.result()
    finally:
        if cluster is not None:
            cluster.close()


EXECUTORS = {"inprocess": _inprocess, "processes": _processes, "dask": _dask}


class Runner:
    """Runs cells into ``<out>/runs.csv`` with resume.

    Parameters
    ----------
    out : path
        Output directory.
    profile : str
    seed : int
    fresh : bool
        Delete previous results in ``out`` first.
    """

    def __init__(self, out, *, profile: str, seed: int, fresh: bool = False):
        self.out = Path(out)
        self.profile, self.seed = profile, seed
        self.out.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.out / "manifest.json"
        self.runs_path = self.out / "runs.csv"
        if fresh:
            for p in self.out.iterdir():
                if p.is_file() and p.suffix in (".csv", ".json", ".png"):
                    p.unlink()
        self.manifest = self._check_manifest()
        self.runs = RunsFile(self.runs_path)

    def _check_manifest(self) -> dict:
        mine = {"code_version": code_version(), "seed": self.seed, "profile": self.profile, "experiments": {}}
        if not self.manifest_path.exists():
            if self.runs_path.exists():
                raise RunnerError(f"{self.runs_path} exists without a manifest; use --fresh or another --out")
            return mine
        old = json.loads(self.manifest_path.read_text())
        for key in ("code_version", "seed", "profile"):
            if old.get(key) != mine[key]:
                raise RunnerError(f"{self.out} holds results of another {key.replace('_', ' ')} "
                                  f"({old.get(key)!r}, now {mine[key]!r}); use --fresh or another --out")
        mine["experiments"] = dict(old.get("experiments", {}))
        return mine

    def register(self, spec: dict) -> None:
        """Record a spec's hash, refusing a different spec of the same name."""
        old = self.manifest["experiments"].get(spec["name"])
        if old is not None and old != spec["spec_hash"]:
            raise RunnerError(f"{self.out} holds results of experiment {spec['name']!r} from a different spec "
                              f"(hash {old}, now {spec['spec_hash']}); use --fresh or another --out")
        self.manifest["experiments"][spec["name"]] = spec["spec_hash"]
        tmp = self.manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.manifest, indent=2, sort_keys=True))
        os.replace(tmp, self.manifest_path)

    def done(self) -> dict[str, dict]:
        return {r["cell_id"]: r for r in self.runs.rows()}

    def done_rows(self) -> list[dict]:
        return self.runs.rows()

    def run(self, cells: list[dict], *, executor: str = "inprocess", jobs: int = 1, scheduler: str | None = None,
            progress: bool = True) -> tuple[int, int]:
        """Run the cells not on disk yet. Returns (computed, skipped)."""
        if executor not in EXECUTORS:
            raise RunnerError(f"unknown executor {executor!r}; use one of {', '.join(EXECUTORS)}")
        done = self.done()
        todo = [c for c in cells if c["cell_id"] not in done]
        skipped = len(cells) - len(todo)
        if not todo:
            return 0, skipped
        bar = _Progress(len(todo), enabled=progress)
        n = 0
        for result in EXECUTORS[executor](todo, jobs, scheduler):
            rows = result if isinstance(result, list) else [result]
            self.runs.append(rows)
            n += 1
            bar.update(rows[0])
        bar.close()
        return n, skipped


class _Progress:
    def __init__(self, total, enabled):
        self.total, self.n, self.t0 = total, 0, time.perf_counter()
        self.enabled = enabled and sys.stderr.isatty()

    def update(self, row):
        self.n += 1
        if self.enabled:
            el = time.perf_counter() - self.t0
            eta = el / self.n * (self.total - self.n)
            sys.stderr.write(f"\r[{self.n}/{self.total}] {row['cell_id'][:60]:60s} {el:6.0f}s elapsed, "
                             f"~{eta:5.0f}s left")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")
