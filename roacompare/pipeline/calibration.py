"""``--plan``: projected wall times from measured per-estimate costs (a short calibration
probe per estimator, system and grid, cached by code version and machine).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from ..grid import StateGrid
from ..lqr import lqr_gain
from ..reference import reference_roa
from ..registry import get_estimator, get_system
from .errors import SpecError
from .executors import worker_share
from .kinds import KINDS
from .provenance import code_version, machine_description
from .specs import check_systems, load_spec, resolve_estimators, with_dependencies

__all__ = ["plan", "calibrate", "project"]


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
    key = json.dumps(
        [code_version(), machine_description(), estimator, params, system_name, overrides, points_per_dim, threads],
        sort_keys=True,
        default=str,
    )
    if cache is not None and key in cache:
        return cache[key]
    if progress:
        progress(estimator, system_name, points_per_dim)
    with threadpool_limits(limits=threads) if threads is not None else contextlib.nullcontext():
        out = _probe(estimator, params, system_name, overrides, points_per_dim)
    if cache is not None:
        cache[key] = out
        _save_cache(cache)  # after every probe: an interrupted plan keeps what it measured
    return out


def _probe(estimator, params, system_name, overrides, points_per_dim) -> dict:
    system = get_system(system_name, **overrides)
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
    return json.dumps(lqr_gain(get_system(name)).tolist())
