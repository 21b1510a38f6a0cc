"""The ``grid_sweep`` kind: the ROA estimate at K_LQR against points per dimension
(the paper's Fig. 3).
"""

from __future__ import annotations

import time

import numpy as np

from ...grid import StateGrid
from ...lqr import lqr_gain
from ...registry import get_estimator, get_system
from ..paper import paper_row
from ..schema import COMMON_SCHEMA, INTS_GE2, grid_points, per_benchmark
from .base import ExperimentKind, estimate_fields, failed_fields, gain_json

__all__ = ["GridSweepKind"]


class GridSweepKind(ExperimentKind):
    """ROA estimate at K_LQR against points per dimension (the paper's Fig. 3)."""

    name = "grid_sweep"
    schema = {**COMMON_SCHEMA, "points": per_benchmark(INTS_GE2, "a non-empty list of integers >= 2")}
    required = ("name", "kind", "benchmarks", "points")
    per_estimator = frozenset({"points"})

    def expand(self, spec, estimators, seed, rows=()):
        cells = []
        for est, s, params in self._per_estimator_specs(spec, estimators):
            for b in s["benchmarks"]:
                for n in grid_points(s["points"], b):
                    cells.append(
                        self._cell(
                            spec,
                            f"{spec['name']}/{b}/{est}/N{n}",
                            seed,
                            benchmark=b,
                            estimator=est,
                            estimator_params=params,
                            points_per_dim=n,
                        )
                    )
        return cells

    def planned_estimates(self, cell):
        return [(cell["estimator"], cell["estimator_params"], cell["benchmark"], {}, cell["points_per_dim"], 1, False)]

    def run(self, cell):
        t0 = time.perf_counter()
        row = {}
        try:
            system = get_system(cell["benchmark"])
            est = get_estimator(cell["estimator"], **cell["estimator_params"])
            grid = StateGrid(system, cell["points_per_dim"])
            row["n_points"] = grid.n_points
            K = lqr_gain(system)
            t1 = time.perf_counter()
            e = est.estimate(system, K, grid)
            row.update(estimate_fields(e), K=gain_json(K), estimate_time_s=time.perf_counter() - t1)
        except Exception as exc:
            row.update(failed_fields(exc))
        row["wall_time_s"] = time.perf_counter() - t0
        return [row]

    def pivot(self, spec, rows, context):
        cols = ["benchmark", "points_per_dim", "n_points", "count", "fraction", "status", "estimate_time_s"]

        def table(d):
            t = d[cols].sort_values(["benchmark", "points_per_dim"]).reset_index(drop=True)
            paper = [
                paper_row("fig3", benchmark=b, parameter="points_per_dim", parameter_value=n)
                for b, n in zip(t["benchmark"], t["points_per_dim"])
            ]
            t["paper_count"] = [q.get("count", np.nan) for q in paper]
            t["paper_estimate_time_s"] = [q.get("estimate_time", np.nan) for q in paper]
            return t

        return self._per_estimator_tables(rows, self.output(spec), table)
