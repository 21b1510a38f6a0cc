"""Verified mode on systems written about an operating point (issue 37, item 3).

    python benchmarks/bench_offset.py [--estimators quadratic,quadratic_sdp,sos,neural]
                                      [--points 151] [--audit 100000] [--out results]

Two user systems whose equilibrium at the origin holds by cancellation, declared with
``ControlSystem(..., equilibrium="declared")``: a damped pendulum about a tilted trim
(``x2' = -0.8 x2 - 2 (sin(x1 + 0.6) - sin(0.6)) + u``) and a damped oscillator with an
offset arctan spring (``x2' = -x1 - 0.6 x2 + 0.8 (arctan(x1 + 0.4) - arctan(0.4)) + u``),
both on [-3, 3]^2 with tau = 0.02 and K = 0. For each estimator: the grid-mode and the
verified level and count, their ratio, the time, the simulated reference ROA's count,
and an independent audit: ``--audit`` states drawn uniformly in the domain and kept where
the verified estimate contains them, simulated with 8 RK4 sub-steps per step for 600
steps; ``audit_left`` counts those that ever leave the verified sublevel set or the
domain. Writes ``<out>/bench_offset.csv``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import roacompare as rc
from roacompare.bench import write_csv
from roacompare.compare import invariance

FIELDS = [
    "system",
    "estimator",
    "points_per_dim",
    "grid_count",
    "grid_level",
    "verified_count",
    "verified_level",
    "level_ratio",
    "limited_by",
    "equilibrium",
    "equilibrium_shift",
    "reference_count",
    "audit_n",
    "audit_left",
    "grid_s",
    "verified_s",
]


def tilted_pendulum(x, u):
    return np.stack([x[..., 1], -0.8 * x[..., 1] - 2.0 * (np.sin(x[..., 0] + 0.6) - np.sin(0.6)) + u[..., 0]], axis=-1)


def offset_oscillator(x, u):
    return np.stack(
        [x[..., 1], -x[..., 0] - 0.6 * x[..., 1] + 0.8 * (np.arctan(x[..., 0] + 0.4) - np.arctan(0.4)) + u[..., 0]],
        axis=-1,
    )


def systems():
    return [
        rc.ControlSystem(name, f, ([-3.0, -3.0], [3.0, 3.0]), [1.0], tau=0.02, equilibrium="declared")
        for name, f in (("tilted_pendulum", tilted_pendulum), ("offset_oscillator", offset_oscillator))
    ]


def audit(system, est, n, rng, steps=600, substeps=8):
    """States the verified estimate contains that leave its sublevel set or the domain
    in a fine simulation (:func:`roacompare.compare.invariance`): (states audited, states
    that left)."""
    lo, hi = system.domain
    x = rng.uniform(lo, hi, (n, system.n_states))
    x = x[est.contains(x)]
    if not len(x):
        return 0, 0
    K = np.zeros((system.n_inputs, system.n_states))
    left_set, left_domain, _ = invariance(system, K, est.lyapunov, est.level, x, steps=steps, substeps=substeps)
    return len(x), int((left_set | left_domain).sum())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", default="quadratic,quadratic_sdp,sos,neural")
    ap.add_argument("--points", type=int, default=151)
    ap.add_argument("--audit", type=int, default=100_000)
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    rows = []
    rng = np.random.default_rng(0)
    for system in systems():
        K = np.zeros((system.n_inputs, system.n_states))
        grid = rc.StateGrid(system, args.points)
        ref = rc.reference_roa(system, K, grid).count
        for name in args.estimators.split(","):
            t0 = time.perf_counter()
            plain = rc.get_estimator(name).estimate(system, K, grid)
            t1 = time.perf_counter()
            est = rc.get_estimator(name, certifier="verified").estimate(system, K, grid)
            t2 = time.perf_counter()
            n, left = audit(system, est, args.audit, rng) if est.ok else (0, 0)
            d = est.diagnostics
            rows.append(
                dict(
                    system=system.name,
                    estimator=name,
                    points_per_dim=args.points,
                    grid_count=plain.count,
                    grid_level=plain.level,
                    verified_count=est.count,
                    verified_level=est.level,
                    level_ratio=(est.level or 0.0) / plain.level if plain.level else float("nan"),
                    limited_by=d.get("limited_by", est.message),
                    equilibrium=d.get("equilibrium", ""),
                    equilibrium_shift=d.get("equilibrium_shift", float("nan")),
                    reference_count=ref,
                    audit_n=n,
                    audit_left=left,
                    grid_s=t1 - t0,
                    verified_s=t2 - t1,
                )
            )
            r = rows[-1]
            print(
                f"{system.name:18s} {name:14s} grid {plain.count:6d} verified {est.count:6d} "
                f"(level ratio {r['level_ratio']:.3f}, {r['limited_by']}), reference {ref}, "
                f"audit {left} of {n} left, {r['verified_s']:.1f} s",
                flush=True,
            )
    write_csv(Path(args.out) / "bench_offset.csv", FIELDS, rows)


if __name__ == "__main__":
    main()
