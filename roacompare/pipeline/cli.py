"""python -m roacompare.tables: the paper's tables and figures as CSV, for every estimator.

Runs the experiment specs (``experiments/*.toml``) on a profile, appending one row per
finished run to ``<out>/runs.csv`` (resumable), then pivots each spec's rows into the
tables its kind writes (``table1_<estimator>.csv``, ``table2_<estimator>.csv``,
``fig1_trajectories.csv``, ``fig2_mass_<estimator>.csv``, ``fig3_grid_<estimator>.csv``,
``comparison_*.csv``, ``audit.csv``, ``pareto_<estimator>.csv``), writes ``report.csv``
(the reproducibility report: section, key, value), the figures (PNG, when matplotlib is
installed) and ``report.md``, and prints a compact summary of every table.

Exit status: 0 when every table asked for has a successful row (a failed run beside
successful ones is reported, not fatal), 1 when every run of some estimator in some table
failed (everything else is still written), 2 for a refused spec, option or input, 130
when interrupted (finished rows kept).

Tables only pivot runs.csv: rerunning with the same options recomputes nothing. This
module only parses arguments and prints.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import pandas as pd

from .._version import __version__
from ..estimator import Status
from ..registry import available_estimators, available_systems, estimator_class, get_system, missing_modules
from .api import execute
from .calibration import plan, project
from .errors import RunnerError, SpecError
from .report import failed_tables, format_summary, summary_tables
from .specs import PROFILES, available_experiments, load_spec

__all__ = ["main"]


def default_jobs(executor=None) -> int:
    """Workers when --jobs is not given: ``$ROACOMPARE_JOBS`` if set, else one per CPU (at
    most 8); 1 for the in-process executor."""
    if executor == "inprocess":
        return 1
    env = os.environ.get("ROACOMPARE_JOBS", "")
    if env:
        try:
            jobs = int(env)
        except ValueError:
            jobs = 0
        if jobs < 1:  # as --jobs: a count of 0 or less is refused, not raised to 1
            raise ValueError(f"the environment variable ROACOMPARE_JOBS must be an integer >= 1, got {env!r}")
        return jobs
    return min(os.cpu_count() or 1, 8)


def _paper_order(names, profile="quick", systems=None):
    """The experiments a plain run runs (not those with ``run_by_default = false``), in
    the paper's order (Table 1, Table 2, Fig. 1-3), then the comparison, then others."""
    order = ["table1", "table2", "fig1", "fig2", "fig3", "comparison"]
    names = [n for n in names if load_spec(n, profile, systems=systems).get("run_by_default", True)]
    return sorted(names, key=lambda n: (order.index(n) if n in order else len(order), n))


def list_everything() -> str:
    """One line per experiment, estimator (availability, capabilities), system, profile."""
    lines = ["experiments:"]
    for name in available_experiments():
        spec = load_spec(name, "quick")
        lines.append(f"  {name:14s} {spec['kind']:13s} {spec.get('description', '')}")
    lines.append("estimators:")
    usable = set(available_estimators(installed_only=True))
    for name in available_estimators():
        try:
            cls = estimator_class(name)
        except ValueError as exc:
            lines.append(f"  {name:14s} refused: {exc}")
            continue
        caps = [
            c
            for c in ("certified", "supports_batch", "supports_device", "stochastic", "requires_polynomial")
            if getattr(cls, c)
        ]
        if cls.certifier_modes:
            caps.append("modes " + "/".join(cls.certifier_modes))
        state = "available" if name in usable else f"needs {', '.join(missing_modules(cls))}"
        lines.append(f"  {name:14s} {state:10s} {', '.join(caps)}")
    lines.append("systems:")
    for name in available_systems():
        try:
            s = get_system(name)
            lines.append(f"  {name:18s} n={s.n_states} m={s.n_inputs}  {s.description.split('. ')[0][:70]}")
        except (ValueError, TypeError) as exc:
            lines.append(f"  {name:18s} does not build: {exc}")
    lines.append("profiles:")
    for p, what in (
        ("smoke", "seconds: CI"),
        ("quick", "minutes: the default, every estimator"),
        ("paper", "the paper's protocol: 30 runs, max_iter 15000, patience 100, 251-point grids"),
    ):
        lines.append(f"  {p:8s} {what}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.tables", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"roacompare {__version__}")
    parser.add_argument(
        "--list", action="store_true", help="list experiments, estimators, systems and profiles, then exit"
    )
    parser.add_argument(
        "--plan",
        action="store_true",
        help="print the cells per experiment and estimator and the projected wall time (from a "
        "short, cached calibration probe per estimator and system), run nothing, exit",
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="with --plan: project for this many workers (default --jobs)"
    )
    parser.add_argument(
        "--experiment",
        action="append",
        metavar="NAME",
        help=f"experiment(s) to run (repeatable); default: all of {', '.join(available_experiments())}",
    )
    parser.add_argument(
        "--estimator",
        action="append",
        metavar="NAME",
        help="estimator(s) (repeatable); default: the installed ones each profile lists",
    )
    parser.add_argument(
        "--system",
        action="append",
        metavar="NAME",
        help="run on these systems (repeatable) instead of each spec's benchmarks; see --list",
    )
    parser.add_argument("--profile", default="quick", help=f"one of {', '.join(PROFILES)} (default quick)")
    parser.add_argument("--out", default="results", help="output directory (default results/)")
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="parallel worker processes (default: $ROACOMPARE_JOBS, else the number of CPUs, at most 8)",
    )
    parser.add_argument(
        "--executor",
        default=None,
        choices=["inprocess", "processes", "dask"],
        help="default: processes when --jobs > 1, else inprocess",
    )
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a local cluster)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="remove the results roacompare wrote in --out first (only files its manifest lists)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar or progress lines")
    parser.add_argument("--no-plots", action="store_true", help="do not write the figures (PNG)")
    parser.add_argument("--plots", action="store_true", help=argparse.SUPPRESS)  # figures are the default now
    args = parser.parse_args(argv)
    if args.list:
        print(list_everything())
        return 0
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if args.jobs is None:
        try:
            jobs = default_jobs(args.executor)
        except ValueError as exc:
            parser.error(str(exc))
    else:
        jobs = args.jobs
    if jobs < 1:
        parser.error("--jobs must be >= 1")
    if args.workers is not None and args.workers < 1:
        parser.error("--workers must be >= 1")
    if args.workers is not None and not args.plan:
        parser.error("--workers is for --plan (a run's workers are --jobs)")
    if args.executor == "inprocess" and args.jobs is not None and args.jobs > 1:
        parser.error(
            f"--executor inprocess runs one cell at a time; --jobs {args.jobs} needs --executor processes or dask"
        )
    executor = args.executor or ("processes" if jobs > 1 else "inprocess")
    if args.scheduler and executor != "dask":
        parser.error("--scheduler needs --executor dask")
    if args.plan:
        try:
            names = args.experiment or _paper_order(available_experiments(), args.profile, args.system)
            specs, ests = plan(names, args.profile, estimators=args.estimator, systems=args.system)
            workers = jobs if args.workers is None else args.workers

            def note(est, b, ppd):
                if not args.quiet:
                    print(
                        f"calibrating {est or 'reference'} on {b} ({ppd} points per axis) ...",
                        file=sys.stderr,
                        flush=True,
                    )

            table = project(specs, ests, seed=args.seed, workers=workers, progress=note)
        except (SpecError, RunnerError, ValueError, ImportError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"plan for profile {args.profile!r} on {workers} worker(s) (nothing is run):")
        print(table.to_string(index=False, float_format=lambda v: f"{v:.0f}"))
        total = table["wall_s"].iloc[-1]
        print(f"projected wall time: {total:.0f} s ({total / 3600:.2f} h)")
        return 0
    out = Path(args.out)
    notes: list[str] = []
    command = " ".join(["python -m roacompare.tables"] + argv_list)
    try:
        tables, specs, written, computed, skipped, wall = execute(
            args.experiment or _paper_order(available_experiments(), args.profile, args.system),
            profile=args.profile,
            estimators=args.estimator,
            systems=args.system,
            out=out,
            seed=args.seed,
            fresh=args.fresh,
            jobs=jobs,
            executor=executor,
            scheduler=args.scheduler,
            progress=not args.quiet,
            plots=not args.no_plots,
            command=command,
            notes=notes,
        )
    except KeyboardInterrupt:
        n = len(pd.read_csv(out / "runs.csv")) if (out / "runs.csv").exists() else 0
        print(
            f"\ninterrupted: {n} finished rows kept in {out / 'runs.csv'}; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    except (SpecError, RunnerError, ValueError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    runs = pd.read_csv(out / "runs.csv")
    summary = summary_tables(tables, specs, runs)
    print(format_summary(summary))
    n_failed = int((runs["status"] == Status.FAILED).sum())
    print(
        f"\n{computed} cells computed, {skipped} read back from {out / 'runs.csv'} "
        f"in {wall:.1f}s" + (f"; {n_failed} failed (see the message column)" if n_failed else "")
    )
    print(f"wrote {len(written)} files to {out}/ (report: {out / 'report.md'})")
    # a table asked for and not produced because every run of an estimator failed is the
    # run's failure: exit 1, after everything else is written (a failed row beside ok ones
    # is data)
    lost = failed_tables(summary)
    if lost:
        print(
            f"error: every run failed for {'; '.join(lost)}: see the first failures above and {out / 'report.md'}",
            file=sys.stderr,
        )
        return 1
    return 0
