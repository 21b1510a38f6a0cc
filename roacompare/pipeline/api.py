"""The experiment runner from Python: :func:`run_experiment` returns the tables as
DataFrames (resume included), :func:`load_results` reads a results directory back, and
:func:`execute` is what the command line runs.
"""

from __future__ import annotations

import datetime
import json
import time
from pathlib import Path

import pandas as pd

from .calibration import plan
from .outputs import listed_tables, pivot_tables, write_tables
from .pivots import with_gain_columns
from .plots import make_plots
from .provenance import write_report
from .report import write_markdown
from .runner import Runner

__all__ = ["run_experiment", "load_results", "execute"]


def execute(
    names,
    *,
    profile: str = "quick",
    estimators=None,
    systems=None,
    out="results",
    seed: int = 0,
    fresh: bool = False,
    jobs: int = 1,
    executor: str | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    plots: bool = True,
    command: str | None = None,
    notes: list | None = None,
):
    """Run experiments through the runner (resume included) and write every output:
    the tables (CSV), ``report.csv``, the figures, ``report.md``.

    Returns ``(tables, specs, written, computed, skipped)``; ``tables`` maps file names to
    DataFrames. The CLI and :func:`run_experiment` both call this.
    """
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    names = [names] if isinstance(names, str) else list(names)
    notes = [] if notes is None else notes
    executor = executor or ("processes" if jobs > 1 else "inprocess")
    specs, ests = plan(names, profile, estimators=estimators, systems=systems)
    runner = Runner(out, profile=profile, seed=seed, fresh=fresh)
    t0 = time.perf_counter()
    computed, skipped = runner.run_experiments(
        specs, ests, executor=executor, jobs=jobs, scheduler=scheduler, progress=progress
    )
    out = Path(out)
    tables = pivot_tables(out, specs, notes, order=runner.cell_order)
    written = write_tables(out, specs, tables=tables)
    runner.record_outputs(written)
    # the reports describe the whole directory: the experiments of earlier commands too,
    # with their tables as those commands wrote them (read back, not pivoted again)
    earlier = runner.earlier_specs(specs)
    mine = {p.name for p in written}
    earlier_tables = listed_tables(out, [n for n in runner.manifest["files"] if n not in mine])
    if earlier:
        notes.append(
            "this report describes every experiment in the directory: "
            + ", ".join([f"{n} (this command)" for n in specs] + [f"{n} (an earlier command)" for n in earlier])
            + "; its command, times and cell counts are this command's"
        )
    # this command's experiments first: the claims are checked on the first spec of a kind
    all_specs = {**specs, **earlier}
    all_tables = {**tables, **earlier_tables}
    # the estimators of every spec's rows (the tables pivot them all: an earlier command
    # may have run the same spec with other --estimator)
    runs = pd.read_csv(out / "runs.csv")
    all_ests = {
        n: list(
            dict.fromkeys(
                list(ests.get(n, []))
                + sorted(
                    set(
                        runs.loc[(runs["experiment"] == n) & (runs["spec_hash"] == s["spec_hash"]), "estimator"]
                        .dropna()
                        .astype(str)
                    )
                    - {""}
                )
            )
        )
        for n, s in all_specs.items()
    }
    command = command or f"roacompare.run_experiment({names!r}, profile={profile!r})"
    ended = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    written.append(write_report(out, all_specs, all_ests, command, started, ended, computed, skipped))
    figures = []
    if plots:
        try:
            figures = make_plots(out, jobs=jobs if executor == "processes" else 1)
        except ImportError as exc:
            notes.append(f"no figures: {exc}")
    written += figures
    written.append(write_markdown(out, all_specs, all_tables, figures, command, seed, notes))
    runner.record_outputs(written)
    return tables, specs, written, computed, skipped, time.perf_counter() - t0


def _frames(tables: dict[str, pd.DataFrame], runs: pd.DataFrame) -> dict[str, pd.DataFrame]:
    out = {k[:-4] if k.endswith(".csv") else k: v for k, v in tables.items()}
    out["runs"] = with_gain_columns(runs.copy())
    return out


def run_experiment(
    name,
    *,
    profile: str = "quick",
    estimators=None,
    systems=None,
    out="results",
    seed: int = 0,
    fresh: bool = False,
    jobs: int = 1,
    progress: bool = False,
    plots: bool = False,
) -> dict[str, pd.DataFrame]:
    """Run one experiment (or a list) from Python, through the same runner as
    ``python -m roacompare.tables`` (resume included), and return its tables.

    Parameters
    ----------
    name : str or list of str
        Experiment name(s) or spec path(s) (with their dependencies, e.g. fig1 -> table1).
    profile, estimators, systems, out, seed, fresh, jobs
        As the CLI's ``--profile``, ``--estimator``, ``--system``, ``--out``, ``--seed``,
        ``--fresh``, ``--jobs``. Systems may be any registered name, including those
        registered in this process with :func:`roacompare.register_system` (with
        ``jobs=1``, or forked workers).
    progress, plots : bool

    Returns
    -------
    dict of str -> pandas.DataFrame
        One entry per table (its file name without ``.csv``: ``"table1_quadratic"``,
        ...) and ``"runs"`` (every row of runs.csv, gains also as ``K_i_j`` columns).
    """
    tables, *_ = execute(
        name,
        profile=profile,
        estimators=estimators,
        systems=systems,
        out=out,
        seed=seed,
        fresh=fresh,
        jobs=jobs,
        progress=progress,
        plots=plots,
    )
    return _frames(tables, pd.read_csv(Path(out) / "runs.csv"))


def load_results(out="results") -> dict[str, pd.DataFrame]:
    """Read a results directory written by roacompare back into the objects
    :func:`run_experiment` returns (tables by name and ``"runs"``)."""
    out = Path(out)
    manifest = out / "manifest.json"
    if not manifest.exists():
        raise FileNotFoundError(f"{out} is not a results directory of roacompare (no manifest.json)")
    tables = listed_tables(out, json.loads(manifest.read_text()).get("files", []))
    return _frames(tables, pd.read_csv(out / "runs.csv"))
