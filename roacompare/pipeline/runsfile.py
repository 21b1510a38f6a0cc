"""``runs.csv``: the long-form log of a run, one complete row per finished cell, appended
and fsynced as cells finish (a torn last line from a crash is dropped when read).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from .errors import RunnerError

__all__ = ["ROW_FIELDS", "RunsFile"]


#: Columns of runs.csv, fixed. Timing columns end in ``_s``; everything else is
#: deterministic for a given spec, seed and code version.
ROW_FIELDS = [
    "cell_id",
    "experiment",
    "kind",
    "profile",
    "spec_hash",
    "code_version",
    "benchmark",
    "sweep_parameter",
    "sweep_value",
    "estimator",
    "estimator_params",
    "objective",
    "w1",
    "w2",
    "particles",
    "run",
    "seed",
    "points_per_dim",
    "n_points",
    "status",
    "K",
    "fitness",
    "J",
    "count",
    "fraction",
    "J_lqr",
    "count_lqr",
    "pct_cost",
    "pct_roa",
    "iterations",
    "evaluations",
    "estimates",
    "stop_reason",
    "pso_parameters",
    "failures",
    "level",
    "certified",
    "message",
    "gain_id",
    "gain_source",
    "count_sampling",
    "tightness",
    "coverage",
    "outside",
    "audit_n",
    "audit_failed",
    "audit_left_domain",
    "audit_left_set",
    "audit_undecided",
    "audit_worst",
    "undecided",
    "front",
    "search_points_per_dim",
    "count_search",
    "count_lqr_search",
    "pct_roa_search",
    "count_true",
    "count_lqr_true",
    "pct_true_roa",
    "undecided_true",
    "wall_time_s",
    "estimate_time_s",
    "cost_time_s",
]


class RunsFile:
    """Append-only CSV of rows: one complete line per ``os.write``, fsynced."""

    def __init__(self, path: Path):
        self.path = path
        if path.exists():
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):  # a torn last line: drop it
                cut = data.rfind(b"\n") + 1
                with path.open("r+b") as fh:
                    fh.truncate(cut)
            with path.open(newline="") as fh:
                reader = csv.reader(fh)
                header = next(reader, None)
            if header is not None and header != ROW_FIELDS:
                raise RunnerError(
                    f"{path} has different columns than this version writes; use --fresh or another --out"
                )
            if header is None:
                path.unlink()
        if not path.exists():
            self.append([dict(zip(ROW_FIELDS, ROW_FIELDS))])

    def append(self, rows: list[dict]) -> None:
        """Append a cell's rows in one write, so a crash keeps all of them or none."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for row in rows:
            w.writerow([_fmt(row.get(k, "")) for k in ROW_FIELDS])
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, buf.getvalue().encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def rows(self) -> list[dict]:
        with self.path.open(newline="") as fh:
            return list(csv.DictReader(fh))


def _fmt(v):
    if isinstance(v, float):
        return repr(v)
    if v is None:
        return ""
    return v
