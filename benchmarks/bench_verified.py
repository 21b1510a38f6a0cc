"""Benchmark of the verified certifier; writes ``results/bench_verified.csv``.

One row per estimator (``quadratic``, ``quadratic_sdp``, ``sos`` at degree 4) and
benchmark, at K_LQR on the default grid (251 points per axis,
41 for the 3-state aircraft): the verified (proved) level and the grid-mode level of the
same V, their ratio, the median wall time of ``repeat`` estimates in each mode, the cells
whose decrease bound was evaluated and split, why the proved level stops
(``limited_by``) and the proved box around the origin.

Targets (pendulum_a): proved level >= 0.9 x the grid-mode level (0.8 x for sos), time
<= 3 s; a proved (nonzero) set on every benchmark where one exists. quadratic_sdp and sos
rank their candidates in grid mode and prove only the reported one (the ``proofs``
diagnostic); sos reports the connected component of {V < c} holding the origin. aircraft_pitch has none for this V:
its LQR-cost weight is only semidefinite and on the true RK4 loop
x^T (M^T P M - P) x has a positive eigenvalue, so no level decreases at every state
(the row says ``limited_by=origin``).

Run: ``python benchmarks/bench_verified.py [--repeat N] [--out PATH] [--only NAME ...]``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import roacompare as rc
from roacompare.bench import write_csv

ESTIMATORS = ("quadratic", "quadratic_sdp", "sos")
FIELDS = ["estimator", "system", "points_per_dim", "level_verified", "level_grid", "ratio", "verified", "limited_by",
          "time_verified", "time_grid", "cells_evaluated", "cells_split", "proof_time", "origin_box", "count_verified",
          "count_grid", "repeat"]


def bench(name: str, repeat: int, estimator: str = "quadratic") -> dict:
    s = rc.benchmark(name)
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
    cert = rc.certify_lyapunov(v.lyapunov, rc.ClosedLoop(s, K).step, grid, mode="verified")
    box = "" if cert.origin_box is None else " ".join(f"{r:.4g}" for r in cert.origin_box[1])
    return {
        "estimator": estimator, "system": name, "points_per_dim": grid.shape[0], "level_verified": v.level, "level_grid": g.level,
        "ratio": v.level / g.level if g.level else float("nan"), "verified": d["verified"],
        "limited_by": d["limited_by"], "time_verified": times["verified"], "time_grid": times["grid"],
        "cells_evaluated": d["cells_evaluated"], "cells_split": d["cells_split"],
        "proof_time": d["verify_time"], "origin_box": box, "count_verified": v.count, "count_grid": g.count,
        "repeat": repeat,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default=os.path.join("results", "bench_verified.csv"))
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--estimators", nargs="*", default=list(ESTIMATORS))
    args = ap.parse_args(argv)
    names = args.only or rc.benchmarks()
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    rows = []
    for estimator, name in ((e, n) for e in args.estimators for n in names):
        row = bench(name, args.repeat, estimator)
        rows.append(row)
        print(f"{estimator:14s} {name:18s} proved {row['level_verified']:.6g} / grid {row['level_grid']:.6g} "
              f"(ratio {row['ratio']:.4f}, {row['limited_by']}), {row['time_verified']:.2f} s vs "
              f"{row['time_grid']:.3f} s, cells {row['cells_evaluated']} evaluated / {row['cells_split']} split",
              flush=True)
    write_csv(args.out, FIELDS, rows)


if __name__ == "__main__":
    main()
