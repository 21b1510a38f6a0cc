"""Cells: the units of work of a run, expanded from resolved specs and run anywhere.

Each cell is a pure function of its settings and a seed derived from the run seed and
the cell id, so any executor gives the same rows.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from .errors import RunnerError, SpecError
from .kinds import KINDS
from .provenance import code_version
from .runsfile import ROW_FIELDS

__all__ = ["expand", "unique_cells", "run_cell"]


def expand(spec: dict, estimators: list[str], seed: int, rows: Iterable[dict] = ()) -> list[dict]:
    """The cells of a resolved spec for the given estimators, given the rows on disk
    (an estimator named twice counts once)."""
    return KINDS[spec["kind"]].expand(spec, list(dict.fromkeys(estimators)), seed, rows)


def unique_cells(cells: Iterable[dict]) -> list[dict]:
    """The cells, each ``cell_id`` once (the first keeps its place). Two different cells
    with the same id (spec values that print alike in the id) are a :class:`SpecError`:
    runs.csv would hold one id for two computations."""
    out: dict[str, dict] = {}
    for c in cells:
        other = out.setdefault(c["cell_id"], c)
        if other is not c and other != c:
            diff = sorted(k for k in set(other) | set(c) if other.get(k) != c.get(k))
            raise SpecError(
                f"two different cells have the id {c['cell_id']!r} "
                f"(they differ in {diff}); make the values that name them distinct"
            )
    return list(out.values())


def run_cell(cell: dict) -> list[dict]:
    """Compute one cell; returns its runs.csv rows (timing columns end in ``_s``).

    An estimator failure is a row with status ``failed`` and the message; only a bug
    in the framework escapes as an exception. A worker whose code differs from the
    runner's (``cell["code_version"]``, set by :meth:`Runner.run`) refuses the cell: its
    rows would be mixed with rows of other code.
    """
    mine = code_version()
    if cell.get("code_version", mine) != mine:
        raise RunnerError(
            f"cell {cell['cell_id']}: this worker runs roacompare {mine}, the runner "
            f"{cell['code_version']}; install the same code on every worker"
        )
    common = {k: "" for k in ROW_FIELDS}
    common.update(
        cell_id=cell["cell_id"],
        experiment=cell["experiment"],
        kind=cell["kind"],
        profile=cell["profile"],
        spec_hash=cell["spec_hash"],
        code_version=code_version(),
        benchmark=cell["benchmark"],
        estimator=cell.get("estimator", ""),
        estimator_params=cell.get("estimator_params", {}),
        seed=cell["seed"],
        points_per_dim=cell["points_per_dim"],
    )
    rows = []
    for r in KINDS[cell["unit"]].run(cell):
        row = {**common, **{k: v for k, v in r.items() if k in common}}
        if isinstance(row["estimator_params"], dict):
            row["estimator_params"] = json.dumps(row["estimator_params"], sort_keys=True)
        rows.append(row)
    return rows
