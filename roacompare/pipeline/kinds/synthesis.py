"""The ``synthesis`` kind: PSO runs (benchmark x sweep value x estimator x swarm size x
objective x run), each final gain re-scored on the report grid by its estimator and by
the simulated reference; tables ``policies`` (Table 1), ``benchmarks`` (Table 2) or
``sweep`` (Fig. 2).
"""

from __future__ import annotations

import json
import time

import numpy as np

from ...compare import pareto_front
from ...estimator import Status
from ...grid import StateGrid
from ...lqr import lqr_gain
from ...reference import reference_roa
from ...registry import get_estimator, get_system
from ...synthesis import synthesize
from ..errors import SpecError
from ..pivots import benchmarks_table, policies_table, sweep_table, usable
from ..schema import (
    COMMON_SCHEMA,
    NONNEG_INT,
    POS_INT,
    PPD,
    grid_points,
    is_int,
    list_of,
    scalar,
    sweep_value,
    weight_pair,
)
from .base import ExperimentKind, failed_fields

__all__ = ["SynthesisKind", "TABLES"]


SYNTHESIS_SCHEMA = {
    **COMMON_SCHEMA,
    "objectives": list_of(lambda x: x in ("K_O", "K_max"), "objective names ('K_O', 'K_max')"),
    "particles": list_of(lambda x: is_int(x) and x >= 1, "integers >= 1"),
    "weights": scalar(weight_pair, "two non-negative numbers [w1, w2], not both 0"),
    "variant": scalar(lambda v: v in ("trelea", "classic"), "'trelea' or 'classic'"),
    "gbest_update": scalar(lambda v: v in ("iteration", "particle"), "'iteration' or 'particle'"),
    "runs": POS_INT,
    "max_iter": NONNEG_INT,
    "patience": POS_INT,
    "points_per_dim": PPD,
    "search_grid": PPD,
    "report_grid": PPD,
}


#: Layouts of a synthesis spec's table.
TABLES = ("policies", "benchmarks", "sweep")


class SynthesisKind(ExperimentKind):
    """PSO syntheses: benchmark x sweep value x estimator x swarm size x objective x run.

    ``table`` picks the layout: ``policies`` (one row per K_max / K_O, the paper's Table
    1), ``benchmarks`` (benchmark x swarm size, Table 2; the default) or ``sweep`` (one row
    per value of the swept system parameter, Fig. 2; the default with a ``sweep`` key).
    """

    name = "synthesis"
    schema = {
        **SYNTHESIS_SCHEMA,
        "sweep": sweep_value,
        "table": scalar(lambda v: v in TABLES, "one of " + ", ".join(map(repr, TABLES))),
    }
    required = ("name", "kind", "benchmarks", "objectives", "particles", "runs", "max_iter", "patience", "weights")
    per_estimator = frozenset({"points_per_dim", "search_grid", "max_iter", "patience", "runs", "particles"})

    def table(self, spec: dict) -> str:
        return spec.get("table", "sweep" if "sweep" in spec else "benchmarks")

    def cost(self, cell):
        # estimates ~ particles x iterations (the stopping rule ends most runs early);
        # an evaluation cell: one estimate per scorer
        if "particles" not in cell:
            return float(len(cell.get("evaluators", ())) or 1)
        return float(cell["particles"] * (min(cell["max_iter"], 60) + 1))

    def planned_estimates(self, cell):
        if cell["kind"] == "evaluation":
            return [(n, p, cell["benchmark"], {}, cell["points_per_dim"], 1, False) for n, p in cell["evaluators"]] + [
                (None, {}, cell["benchmark"], {}, cell["points_per_dim"], 1, False)
            ]
        ov = {cell["sweep_parameter"]: cell["sweep_value"]} if cell.get("sweep_parameter") else {}
        # the stopping rule: about 2 x patience iterations (measured: 197 with patience 100)
        iters = min(cell["max_iter"], 2 * cell["patience"])
        est, par, b = cell["estimator"], cell["estimator_params"], cell["benchmark"]
        out = [
            (est, par, b, ov, cell["points_per_dim"], cell["particles"], False),
            (est, par, b, ov, cell["points_per_dim"], cell["particles"] * iters, True),
        ]
        if cell.get("report_points_per_dim"):
            out += [
                (est, par, b, ov, cell["report_points_per_dim"], 2, False),
                (None, {}, b, ov, cell["report_points_per_dim"], 2, False),
            ]
        return out

    def check(self, spec, where):
        if "search_grid" not in spec and "points_per_dim" not in spec:
            raise SpecError(
                f"{where}: missing key 'search_grid' (the grid the PSO searches on; 'points_per_dim' is its older name)"
            )
        if (self.table(spec) == "sweep") != ("sweep" in spec):
            raise SpecError(
                f"{where}: key 'table': 'sweep' goes with a 'sweep' key and only with one "
                f"(table {self.table(spec)!r}, sweep {'given' if 'sweep' in spec else 'missing'})"
            )

    @staticmethod
    def _grids(spec, s, b):
        """(search grid, report grid or None) of benchmark b's cells: one system built per
        benchmark, not per cell."""
        n = get_system(b).n_states
        report = spec.get("report_grid")
        return (
            grid_points(s.get("search_grid", s.get("points_per_dim")), b, n),
            None if report is None else grid_points(report, b, n),
        )

    def _synthesis_cell(
        self,
        spec,
        s,
        seed,
        cell_id,
        b,
        est,
        params,
        objective,
        weights,
        particles,
        run,
        grids,
        *,
        sweep=None,
        value=None,
        record_front=False,
    ):
        return self._cell(
            spec,
            cell_id,
            seed,
            kind="synthesis",
            benchmark=b,
            estimator=est,
            estimator_params=params,
            objective=objective,
            weights=weights,
            particles=particles,
            run=run,
            points_per_dim=grids[0],
            report_points_per_dim=grids[1],
            max_iter=s["max_iter"],
            gbest_update=s.get("gbest_update", "iteration"),
            patience=s["patience"],
            variant=s.get("variant", "trelea"),
            sweep_parameter=None if sweep is None else sweep["parameter"],
            sweep_value=value,
            record_front=record_front,
        )

    def expand(self, spec, estimators, seed, rows=()):
        cells = []
        for est, s, params in self._per_estimator_specs(spec, estimators):
            sweep = s.get("sweep")
            values = [None] if sweep is None else sweep["values"]
            for b in s["benchmarks"]:
                grids = self._grids(spec, s, b)
                for value in values:
                    sw = "" if value is None else f"/{sweep['parameter']}={value:g}"
                    for p in s["particles"]:
                        for obj in s["objectives"]:
                            weights = spec["weights"] if obj == "K_O" else [0.0, 1.0]
                            for r in range(s["runs"]):
                                cid = f"{spec['name']}/{b}{sw}/{est}/{obj}/p{p}/r{r}"
                                cells.append(
                                    self._synthesis_cell(
                                        spec,
                                        s,
                                        seed,
                                        cid,
                                        b,
                                        est,
                                        params,
                                        obj,
                                        weights,
                                        p,
                                        r,
                                        grids,
                                        sweep=sweep,
                                        value=value,
                                    )
                                )
        return cells

    def run(self, cell):
        t0 = time.perf_counter()
        row = dict(
            objective=cell["objective"],
            particles=cell["particles"],
            run=cell["run"],
            sweep_parameter=cell["sweep_parameter"],
            sweep_value=cell["sweep_value"],
        )
        overrides = {cell["sweep_parameter"]: cell["sweep_value"]} if cell["sweep_parameter"] else {}
        try:
            system = get_system(cell["benchmark"], **overrides)
            est = get_estimator(cell["estimator"], **cell["estimator_params"])
            grid = StateGrid(system, cell["points_per_dim"])
            row["n_points"] = grid.n_points
            res = synthesize(
                system,
                est,
                cell["weights"],
                objective=cell["objective"],
                particles=cell["particles"],
                seed=cell["seed"],
                grid=grid,
                max_iter=cell["max_iter"],
                patience=cell["patience"],
                variant=cell["variant"],
                record=cell["record_front"],
                gbest_update=cell.get("gbest_update", "iteration"),
            )
            row.update({k: v for k, v in res.to_record().items() if k != "seed"})
            if res.visited is not None:
                v = res.visited
                idx = pareto_front(v["J"], v["count"])[:64]
                row["front"] = json.dumps(
                    [[float(v["J"][i]), int(v["count"][i]), np.round(v["K"][i], 8).tolist()] for i in idx]
                )
            row.update(level="" if res.estimate.level is None else res.estimate.level, certified=res.estimate.certified)
            if cell.get("report_points_per_dim"):
                row.update(_report_scores(cell, system, res))
        except Exception as exc:  # recorded, the run goes on
            row.update(failed_fields(exc))
        row["wall_time_s"] = time.perf_counter() - t0
        return [row]

    def pivot(self, spec, rows, context):
        layout = {
            "policies": policies_table,
            "benchmarks": lambda d: benchmarks_table(usable(d)),
            "sweep": lambda d: sweep_table(d[d["status"] != Status.FAILED]),
        }[self.table(spec)]
        return self._per_estimator_tables(rows, self.output(spec), layout)


#: Report-grid scores per process: (system key, grid, estimator, parameters, gain) ->
#: own score, (system key, grid, gain) -> true score. Exact: both are functions of those
#: (a fresh estimator instance, the simulated reference), so a gain met again -- K_LQR in
#: every cell group, a K_O equal to K_LQR, the same gain found by two swarms -- is scored
#: once per process.
_OWN_SCORES: dict = {}


_TRUE_SCORES: dict = {}


def _own_score(system, cell, K, grid):
    """(count, message) of gain K on ``grid`` by the estimator that synthesized it (a
    fresh instance, so the score does not depend on what the search estimated before)."""
    est = get_estimator(cell["estimator"], **cell["estimator_params"]).estimate(system, K, grid)
    return (est.count if est.ok else np.nan), est.message if not est.ok else ""


def _true_score(system, K, grid):
    """(count, undecided) of gain K on ``grid`` by the simulated reference ROA."""
    # one doubling of the horizon for undecided points (slow synthesized gains on the
    # vehicle otherwise cost minutes at 251 points per axis); what is still undecided is
    # counted in undecided_true, never as inside
    ref = reference_roa(system, K, grid, max_horizon=2 * int(system.hint("horizon")))
    return ref.count, ref.n_undecided


def _memo(store, key, compute):
    if key not in store:
        store[key] = compute()
    return store[key]


def _report_scores(cell, system, res) -> dict:
    """The synthesized gain and K_LQR re-scored on the report grid (search coarse, report
    fine): own and true (reference) ROA, and the % increases w.r.t. K_LQR. Each score is
    computed once per process and gain (see ``_OWN_SCORES``): K_LQR's own score once per
    cell group (system and parameters, estimator, grid), its reference ROA once per
    system and grid (every estimator's cells share it)."""
    grid = StateGrid(system, cell["report_points_per_dim"])
    system_key = (cell["benchmark"], cell["sweep_parameter"], cell["sweep_value"], grid.shape)
    key = system_key + (cell["estimator"], json.dumps(cell["estimator_params"], sort_keys=True))
    K_lqr = lqr_gain(system)
    K = np.asarray(res.K, float)

    def own(G):
        return _memo(_OWN_SCORES, key + (G.tobytes(),), lambda: _own_score(system, cell, G, grid))

    def true(G):
        return _memo(_TRUE_SCORES, system_key + (G.tobytes(),), lambda: _true_score(system, G, grid))

    c0, m0 = own(K_lqr)
    t0, _ = true(K_lqr)
    c, m = own(K)
    t, u = true(K)

    def pct(a, b):
        return 100.0 * (a / b - 1.0) if b and np.isfinite(a) and np.isfinite(b) else np.nan

    out = dict(
        search_points_per_dim=cell["points_per_dim"],
        points_per_dim=cell["report_points_per_dim"],
        n_points=grid.n_points,
        count_search=res.count,
        count_lqr_search=res.count_lqr,
        pct_roa_search=res.pct_roa,
        count=c,
        count_lqr=c0,
        fraction=c / grid.n_points,
        pct_roa=pct(c, c0),
        count_true=t,
        count_lqr_true=t0,
        pct_true_roa=pct(t, t0),
        undecided_true=u,
    )
    if m or m0:
        out["message"] = "; ".join(x for x in (res.to_record()["message"], f"report grid: {m or m0}") if x)
    return out
