"""Experiment specs: reading TOML specs, resolving a profile, validating against the kind.

A spec (TOML in the ``experiments`` package, or a path) names a *kind* and its settings,
with per-profile overrides under ``[profiles.<name>]`` and per-estimator overrides under
``[profiles.<name>.estimator_overrides.<estimator>]``. :func:`load_spec` returns the
resolved spec (one profile, checked, with its hash).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from collections.abc import Iterable
from importlib import resources
from pathlib import Path

from ..registry import available_estimators, available_systems, estimator_class, missing_modules, rejected_plugins
from .errors import RunnerError, SpecError
from .kinds import KINDS, ExperimentKind

__all__ = ["PROFILES", "available_experiments", "check_systems", "load_spec", "with_dependencies", "resolve_estimators"]


PROFILES = ("smoke", "quick", "paper")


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
    unknown = [b for b in names if b not in available_systems()]
    if unknown:
        raise SpecError(f"{where}: unknown benchmark(s) {unknown}; available: {', '.join(available_systems())}")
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
    known = set(available_systems())
    for s, context in tables:
        for key in _PER_BENCHMARK:
            value = s.get(key)
            if not isinstance(value, dict):
                continue
            unknown = [b for b in value if b != "default" and b not in known]
            if unknown:
                raise SpecError(
                    f"{where}: key {context(key)!r}: unknown benchmark(s) {unknown} (the keys are "
                    f"benchmark names or 'default'); available: {', '.join(available_systems())}"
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
