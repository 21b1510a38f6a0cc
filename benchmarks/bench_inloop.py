"""What one estimate costs inside the PSO loop, per estimator (issue 36's in-loop targets).

    python benchmarks/bench_inloop.py [--estimators quadratic,sampling,...] [--system pendulum_a]
                                      [--points 21,51] [--gains 20] [--repeats 3] [--out results]

For each estimator, with the in-loop hyperparameters that Table 1's quick profile gives it
(``estimator_params`` of ``experiments/table1.toml``), on one system and search grid: a
first batch of ``--gains`` gains around K_LQR (each entry scaled by a factor in [0.7,
1.3], seeded, clipped to the gain range) is estimated once to warm the estimator (solver
set-up, neural's pre-trained network and cache); then ``--repeats`` batches of other gains
of the same distribution are timed, each by ``estimate_batch`` as the synthesis calls it.
``per_estimate_ms`` is a batch's wall time over its gains. The ``cold`` rows time a new
estimator instance's first batch (no cache of its own; what a swarm's first iteration
pays). Writes ``<out>/bench_inloop.csv``, one row per (estimator, points, phase, repeat),
and prints the medians.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

import roacompare as rc
from roacompare.bench import write_csv
from roacompare.pipeline.specs import load_spec

FIELDS = [
    "estimator",
    "system",
    "points_per_dim",
    "phase",
    "repeat",
    "gains",
    "batch_s",
    "per_estimate_ms",
    "count_median",
    "estimator_params",
]


def inloop_params(est: str) -> dict:
    """The estimator's hyperparameters inside Table 1's quick-profile synthesis."""
    return dict(load_spec("table1", "quick").get("estimator_params", {}).get(est, {}))


def gains_around(system, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` gains with each entry of K_LQR scaled by a factor in [0.7, 1.3], in the range."""
    K = rc.lqr_gain(system)
    lo, hi = system.gain_range
    Ks = K[None] * rng.uniform(0.7, 1.3, (n,) + K.shape)
    return np.clip(Ks, lo, hi)


def _batch(est, system, Ks, grid):
    t0 = time.perf_counter()
    out = est.estimate_batch(system, Ks, grid)
    return time.perf_counter() - t0, float(np.median([e.count for e in out]))


def measure(name: str, system, points: int, gains: int, repeats: int, seed: int = 0) -> list[dict]:
    params = inloop_params(name)
    grid = rc.StateGrid(system, points)
    rng = np.random.default_rng(seed)
    rows = []

    def row(phase, r, dt, count):
        return dict(
            estimator=name,
            system=system.name,
            points_per_dim=points,
            phase=phase,
            repeat=r,
            gains=gains,
            batch_s=dt,
            per_estimate_ms=1e3 * dt / gains,
            count_median=count,
            estimator_params=repr(params),
        )

    est = rc.get_estimator(name, **params)
    dt, count = _batch(est, system, gains_around(system, gains, rng), grid)
    rows.append(row("cold", 0, dt, count))
    for r in range(repeats):
        dt, count = _batch(est, system, gains_around(system, gains, rng), grid)
        rows.append(row("warm", r, dt, count))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", default="quadratic,sampling,quadratic_sdp,sos,neural")
    ap.add_argument("--system", default="pendulum_a")
    ap.add_argument("--points", default="21,51")
    ap.add_argument("--gains", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    system = rc.get_system(args.system)
    rows = []
    for name in args.estimators.split(","):
        for points in (int(p) for p in args.points.split(",")):
            got = measure(name, system, points, args.gains, args.repeats)
            rows += got
            warm = statistics.median(r["per_estimate_ms"] for r in got if r["phase"] == "warm")
            print(
                f"{name:14s} {points:4d} points: warm {warm:8.2f} ms per estimate (median of {args.repeats}), "
                f"first batch {got[0]['per_estimate_ms']:8.2f} ms",
                flush=True,
            )
    write_csv(Path(args.out) / "bench_inloop.csv", FIELDS, rows)


if __name__ == "__main__":
    main()
