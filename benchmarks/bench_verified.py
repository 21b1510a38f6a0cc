"""Benchmark of the verified certifier; writes ``results/bench_verified.csv``.

One row per estimator (``quadratic``, ``quadratic_sdp``, ``sos`` at degree 4, and
``neural`` whenever the registered neural estimator declares ``"verified"`` among its
``certifier_modes`` and its modules are installed) and benchmark, at K_LQR on the
default grid (251 points per axis, 41 for the 3-state aircraft): the verified (proved)
level and the grid-mode estimate's level, their ratio (``level_grid_same_v``: the grid
level of the verified estimate's own V, from its diagnostics), the median wall time of
``repeat`` estimates in each mode (``--neural-repeat`` for neural, default 1: one
training costs seconds), the cells whose decrease bound was evaluated and split, why the
proved level stops (``limited_by``) and the proved box around the origin.

Targets (pendulum_a): proved level >= 0.9 x the grid-mode level for quadratic and
quadratic_sdp, 0.8 x for sos and neural; time <= 3 s (neural: 20 s); a proved (nonzero)
set on every benchmark. quadratic_sdp and sos rank their candidates in grid mode and
prove only the best ones (the ``proofs`` diagnostic); for a V that is not declared
convex (sos of degree 4, neural) the proved set is the connected component of {V < c}
holding the origin (``count_verified`` counts it). aircraft_pitch: the LQR-cost weight
is only semidefinite, so ``quadratic`` uses the regularized V of
``roacompare.lqr.strict_cost_matrix`` and ``quadratic_sdp`` proves its strict-decrease
candidate (``candidate`` column).

Run: ``python benchmarks/bench_verified.py [--repeat N] [--neural-repeat N] [--out PATH]
[--only NAME ...] [--estimators NAME ...]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import roacompare as rc
from roacompare.bench import write_csv
from roacompare.registry import missing_modules

ESTIMATORS = ("quadratic", "quadratic_sdp", "sos")
FIELDS = [
    "estimator",
    "system",
    "points_per_dim",
    "level_verified",
    "level_grid",
    "ratio",
    "level_grid_same_v",
    "verified",
    "limited_by",
    "candidate",
    "time_verified",
    "time_grid",
    "cells_evaluated",
    "cells_split",
    "proof_time",
    "origin_box",
    "count_verified",
    "count_grid",
    "repeat",
]


def neural_verifiable() -> bool:
    """Whether the registered ``neural`` estimator offers the verified mode here."""
    try:
        cls = rc.estimator_class("neural")
    except ValueError:
        return False
    return "verified" in getattr(cls, "certifier_modes", ()) and not missing_modules(cls)


def default_estimators() -> list[str]:
    return list(ESTIMATORS) + (["neural"] if neural_verifiable() else [])


def bench(name: str, repeat: int, estimator: str = "quadratic") -> dict:
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s)
    times = {}
    ests = {}
    for mode in ("grid", "verified"):
        est_cls = rc.get_estimator(estimator, certifier=mode)
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            est = est_cls.estimate(s, K, grid)
            ts.append(time.perf_counter() - t0)
        times[mode], ests[mode] = float(np.median(ts)), est
    v, g = ests["verified"], ests["grid"]
    d = v.diagnostics
    if "origin_box" in d:
        ob = d["origin_box"]
    elif estimator in ESTIMATORS:  # cheap to prove again (a second or two)
        cert = rc.certify_lyapunov(v.lyapunov, rc.ClosedLoop(s, K).step, grid, mode="verified")
        ob = None if cert.origin_box is None else cert.origin_box[1]
    else:
        ob = None
    box = "" if ob is None or isinstance(ob, str) else " ".join(f"{r:.4g}" for r in np.ravel(ob)[-s.n_states :])
    return {
        "estimator": estimator,
        "system": name,
        "points_per_dim": grid.shape[0],
        "level_verified": v.level,
        "level_grid": g.level,
        "ratio": v.level / g.level if g.level else float("nan"),
        "level_grid_same_v": d.get("grid_level", float("nan")),
        "verified": d.get("verified"),
        "candidate": d.get("candidate", ""),
        "limited_by": d["limited_by"],
        "time_verified": times["verified"],
        "time_grid": times["grid"],
        "cells_evaluated": d.get("cells_evaluated", 0),
        "cells_split": d.get("cells_split", 0),
        "proof_time": d.get("verify_time", float("nan")),
        "origin_box": box,
        "count_verified": v.count,
        "count_grid": g.count,
        "repeat": repeat,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=os.path.join("results", "bench_verified.csv"))
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--neural-repeat", type=int, default=1)
    ap.add_argument(
        "--estimators",
        nargs="*",
        default=None,
        help="default: quadratic quadratic_sdp sos, and neural where it offers the verified mode",
    )
    args = ap.parse_args(argv)
    if args.estimators is None:
        args.estimators = default_estimators()
    names = args.only or rc.available_systems()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    rows = []
    for estimator, name in ((e, n) for e in args.estimators for n in names):
        row = bench(name, args.neural_repeat if estimator == "neural" else args.repeat, estimator)
        rows.append(row)
        print(
            f"{estimator:14s} {name:18s} proved {row['level_verified']:.6g} / grid {row['level_grid']:.6g} "
            f"(ratio {row['ratio']:.4f}, {row['limited_by']}), {row['time_verified']:.2f} s vs "
            f"{row['time_grid']:.3f} s, cells {row['cells_evaluated']} evaluated / {row['cells_split']} split",
            flush=True,
        )
    write_csv(args.out, FIELDS, rows)


if __name__ == "__main__":
    main()
