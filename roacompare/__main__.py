"""``python -m roacompare``: a one-screen summary of every benchmark at K_LQR.

Prints K_LQR, J(K_LQR), the simulated reference ROA and the ROA fraction and time of each
installed estimator (``--estimator`` to choose). The paper's tables come from
``python -m roacompare.tables``.
"""

from __future__ import annotations

import argparse
import sys
import time

from . import StateGrid, available_estimators, available_systems, get_estimator, get_system, lqr_cost, lqr_gain
from .reference import reference_roa


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--estimator", action="append", help="estimator name (repeatable); default: every installed one"
    )
    parser.add_argument("--benchmark", action="append", choices=available_systems())
    parser.add_argument("--points", type=int, default=None, help="grid points per axis")
    args = parser.parse_args(argv)
    names = args.estimator or available_estimators(installed_only=True)
    try:
        estimators = [get_estimator(n) for n in names]
    except (ValueError, ImportError) as exc:
        parser.error(str(exc))
    print(
        f"{'benchmark':18s} {'K_LQR':34s} {'J(K_LQR)':>12s}  {'reference':>18s}  "
        + "  ".join(f"{n:>18s}" for n in names)
    )
    for b in args.benchmark or available_systems():
        system = get_system(b)
        K = lqr_gain(system)
        grid = StateGrid(system, args.points)
        t0 = time.perf_counter()
        ref = reference_roa(system, K, grid)
        cells = [f"{ref.fraction:7.2%} {time.perf_counter() - t0:7.2f}s"]
        for est in estimators:
            t0 = time.perf_counter()
            e = est.estimate(system, K, grid)
            cells.append(f"{e.fraction:7.2%} {time.perf_counter() - t0:7.2f}s")
        k = "[" + ", ".join(f"{v:.4g}" for v in K.ravel()) + "]"
        print(f"{b:18s} {k:34s} {lqr_cost(system, K):12.5g}  " + "  ".join(f"{c:>18s}" for c in cells))
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
