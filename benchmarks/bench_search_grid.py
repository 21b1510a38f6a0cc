"""What the coarse search costs in result quality (issue 11, "search coarse, report fine").

    python benchmarks/bench_search_grid.py [--estimators quadratic,sampling,...] [--seeds 3]
                                           [--particles 6] [--max-iter 3] [--out results]

For each estimator on pendulum_a and vehicle_steering: a K_O synthesis searching on the
estimator's default quick-profile search grid and one searching on the report grid
itself (251 points per axis), same seed, swarm and iterations; both gains scored on the
report grid by the estimator (fitness w1 J/J_LQR - w2 |R|/|R_LQR| with the report-grid
sizes, the same K_LQR reference) and by the simulated reference ROA. Writes
``<out>/bench_search_grid.csv``: one row per (estimator, system, seed, search grid), and
prints the medians over seeds of the fitness gap (coarse minus fine: > 0 means the coarse
search found a worse gain) and of the time ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import roacompare as rc
from roacompare.bench import write_csv
from roacompare.pipeline.schema import per_key
from roacompare.pipeline.specs import load_spec
from roacompare.reference import reference_roa

FIELDS = [
    "estimator",
    "system",
    "seed",
    "search_grid",
    "report_grid",
    "fitness_report",
    "pct_cost",
    "pct_roa_report",
    "pct_true_roa",
    "synthesis_s",
]


def _search_grid(est, system):
    spec = load_spec("table2", "quick")
    s = {**spec, **spec["estimator_overrides"].get(est, {})}
    return per_key(s.get("search_grid", s.get("points_per_dim")), system)


def one(est, name, seed, search, report, particles, max_iter):
    system = rc.get_system(name)
    grid, rep = rc.StateGrid(system, search), rc.StateGrid(system, report)
    t0 = time.perf_counter()
    r = rc.synthesize(
        system, est, objective="K_O", particles=particles, seed=seed, grid=grid, max_iter=max_iter, patience=max_iter
    )
    dt = time.perf_counter() - t0
    K0 = rc.lqr_gain(system)
    own = rc.get_estimator(est).estimate(system, r.K, rep).count
    own0 = rc.get_estimator(est).estimate(system, K0, rep).count
    true, true0 = reference_roa(system, r.K, rep).count, reference_roa(system, K0, rep).count
    fit = r.J / r.J_lqr - own / own0 if own0 else float("nan")
    return dict(
        estimator=est,
        system=name,
        seed=seed,
        search_grid=search,
        report_grid=report,
        fitness_report=fit,
        pct_cost=r.pct_cost,
        pct_roa_report=100 * (own / own0 - 1) if own0 else float("nan"),
        pct_true_roa=100 * (true / true0 - 1) if true0 else float("nan"),
        synthesis_s=dt,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", default="quadratic,sampling,quadratic_sdp,sos,neural")
    ap.add_argument("--systems", default="pendulum_a,vehicle_steering")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--particles", type=int, default=6)
    ap.add_argument("--max-iter", type=int, default=3)
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    rows = []
    for est in args.estimators.split(","):
        for name in args.systems.split(","):
            report = rc.get_system(name).default_points_per_dim
            coarse = _search_grid(est, name)
            gaps, ratios = [], []
            for seed in range(args.seeds):
                a = one(est, name, seed, coarse, report, args.particles, args.max_iter)
                b = one(est, name, seed, report, report, args.particles, args.max_iter)
                rows += [a, b]
                gaps.append(a["fitness_report"] - b["fitness_report"])
                ratios.append(b["synthesis_s"] / a["synthesis_s"])
            print(
                f"{est:14s} {name:17s} search {coarse:3d} vs {report}: median fitness gap "
                f"{statistics.median(gaps):+.4f} (coarse - fine), fine search {statistics.median(ratios):.1f}x "
                f"slower",
                flush=True,
            )
    write_csv(Path(args.out) / "bench_search_grid.csv", FIELDS, rows)


if __name__ == "__main__":
    main()
