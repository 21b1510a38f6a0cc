"""``python -m roacompare.tables``: the paper's tables and figures as CSV, for every estimator.

Runs the experiment specs (``experiments/*.toml``) on a profile, appending one row per
finished run to ``<out>/runs.csv`` (resumable), then pivots each spec's rows into the
tables its kind writes (``table1_<estimator>.csv``, ``table2_<estimator>.csv``,
``fig1_trajectories.csv``, ``fig2_mass_<estimator>.csv``, ``fig3_grid_<estimator>.csv``,
``comparison_*.csv``, ``audit.csv``, ``pareto_<estimator>.csv``) and writes
``report.csv``, the reproducibility report (section, key, value).

Tables only pivot runs.csv: rerunning with the same options recomputes nothing. This
module only parses arguments and prints; :mod:`roacompare.runner` runs,
:mod:`roacompare.kinds` pivots, :mod:`roacompare.report` writes.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from pathlib import Path

import pandas as pd

from .estimator import Status
from .report import write_report, write_tables
from .runner import PROFILES, Runner, RunnerError, SpecError, available_experiments, plan
from .systems import benchmarks

__all__ = ["main", "write_tables"]


def _now():
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.tables", description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", action="append", metavar="NAME",
                        help=f"experiment(s) to run (repeatable); default: all of {available_experiments()}")
    parser.add_argument("--estimator", action="append", metavar="NAME",
                        help="estimator(s) (repeatable); default: the installed ones each profile lists")
    parser.add_argument("--system", action="append", metavar="NAME",
                        help=f"run on these systems (repeatable) instead of each spec's benchmarks; one of "
                             f"{', '.join(benchmarks())}")
    parser.add_argument("--profile", default="quick", help=f"one of {', '.join(PROFILES)} (default quick)")
    parser.add_argument("--out", default="results", help="output directory (default results/)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel workers (processes or dask)")
    parser.add_argument("--executor", default=None, choices=["inprocess", "processes", "dask"],
                        help="default: inprocess, or processes when --jobs > 1")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a local cluster)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fresh", action="store_true", help="discard results already in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--plots", action="store_true", help="also write the figures (PNG; needs matplotlib)")
    args = parser.parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    executor = args.executor or ("processes" if args.jobs > 1 else "inprocess")
    if args.scheduler and executor != "dask":
        parser.error("--scheduler needs --executor dask")
    started = _now()
    out = Path(args.out)
    notes: list[str] = []
    try:
        specs, estimators = plan(args.experiment or available_experiments(), args.profile,
                                 estimators=args.estimator, systems=args.system)
        runner = Runner(out, profile=args.profile, seed=args.seed, fresh=args.fresh)
        t0 = time.perf_counter()
        try:
            computed, skipped = runner.run_experiments(specs, estimators, executor=executor, jobs=args.jobs,
                                                       scheduler=args.scheduler, progress=not args.quiet)
        except KeyboardInterrupt:
            print(f"\ninterrupted: {len(runner.done())} finished rows kept in {runner.runs_path}; rerun the same "
                  f"command to resume", file=sys.stderr)
            return 130
        written = write_tables(out, specs, notes)
        written.append(write_report(out, specs, estimators, argv_list, started, _now(), computed, skipped))
        if args.plots:
            from .plots import make_plots

            written += make_plots(out)
    except (SpecError, RunnerError, ValueError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    n_failed = int((pd.read_csv(out / "runs.csv")["status"] == Status.FAILED).sum())
    print(f"{computed} cells computed, {skipped} read back from {out / 'runs.csv'} "
          f"in {time.perf_counter() - t0:.1f}s" + (f"; {n_failed} failed (see the message column)" if n_failed else ""))
    for p in written:
        print(f"  {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
