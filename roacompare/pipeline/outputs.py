"""Each spec's output tables: pivoted by its kind from runs.csv, written as CSV with fixed
names, and read back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .kinds import KINDS
from .pivots import with_gain_columns

__all__ = ["pivot_tables", "write_tables", "read_table", "per_estimator_tables"]


def pivot_tables(
    out: Path, specs: dict[str, dict], notes: list[str] | None = None, order: list[str] | None = None
) -> dict[str, pd.DataFrame]:
    """Pivot ``out/runs.csv`` into each spec's tables (its kind decides which):
    ``{file name: DataFrame}``. Messages of the pivots (a skipped system) go to ``notes``.

    ``order``: cell ids in the order the pivots see their rows (a cell's rows stay in
    their order, cells not listed follow in runs.csv's order); runs.csv lists cells as the
    executor finished them, so without it a pool's tables may list rows in another order
    than a run in one process (the same rows)."""
    out = Path(out)
    runs = pd.read_csv(out / "runs.csv")
    if order:
        rank = {cid: i for i, cid in enumerate(order)}
        pos = runs["cell_id"].map(rank).fillna(len(rank)).to_numpy()
        runs = runs.iloc[np.argsort(pos, kind="stable")].reset_index(drop=True)
    context = {"runs": runs, "specs": specs, "notes": [] if notes is None else notes}
    tables = {}
    for name, spec in specs.items():
        rows = runs[(runs["experiment"] == name) & (runs["spec_hash"] == spec["spec_hash"])]
        tables.update(KINDS[spec["kind"]].pivot(spec, rows, context))
    return {k: with_gain_columns(v) for k, v in tables.items()}


def write_tables(
    out: Path, specs: dict[str, dict], notes: list[str] | None = None, *, tables: dict[str, pd.DataFrame] | None = None
) -> list[Path]:
    """Write each spec's tables (pivoted now, or ``tables`` already pivoted) as CSV into
    ``out``; returns the paths written."""
    out = Path(out)
    tables = pivot_tables(out, specs, notes) if tables is None else tables
    written = []
    for fname, df in tables.items():
        df.to_csv(out / fname, index=False)
        written.append(out / fname)
    return written


def read_table(path: Path) -> pd.DataFrame:
    """A table written by :func:`write_tables` (a table without rows keeps its columns;
    one written before 0.2 without rows is an empty file: an empty DataFrame)."""
    try:
        return pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame()


def listed_tables(out: Path, names) -> dict[str, pd.DataFrame]:
    """The tables among ``names`` (files a manifest lists) that exist in ``out``, read back
    with their gain columns (not runs.csv or report.csv)."""
    return {
        n: with_gain_columns(read_table(out / n))
        for n in names
        if n.endswith(".csv") and n not in ("runs.csv", "report.csv") and (out / n).exists()
    }


def per_estimator_tables(tables: dict, stem: str, specs: dict) -> dict[str, pd.DataFrame]:
    """The tables ``<stem>_<estimator>.csv`` by estimator, not those of another of the
    ``specs`` whose stem extends this one (``table1_clipped_quadratic.csv`` and
    ``table1_clipped.csv`` are table1_clipped's, not table1's tables of an estimator)."""
    pre = f"{stem}_"
    longer = [s for s in (KINDS[sp["kind"]].output(sp) for sp in specs.values()) if s.startswith(pre)]
    return {
        k[len(pre) : -4]: v
        for k, v in tables.items()
        if k.startswith(pre)
        and k.endswith(".csv")
        and not any(k.startswith(f"{o}_") or k == f"{o}.csv" for o in longer)
    }
