"""Experiment kinds: each kind is one unit that declares its spec schema, expands a
resolved spec into cells, runs one cell and pivots its rows into output tables.

The runner (:mod:`roacompare.runner`) is generic: it validates a spec against its kind's
``schema``/``required``/``per_estimator`` keys, asks the kind for cells given the rows
already on disk (a staged kind returns its later stages once the earlier rows exist),
runs them through :func:`roacompare.runner.run_cell` (which calls :meth:`ExperimentKind.run`
in whatever process executes the cell) and finally hands each spec's rows to
:meth:`ExperimentKind.pivot`. Which table a spec gets comes from the spec (its kind and
its ``table``/``output`` keys), never from its name.

Kinds: ``synthesis`` (PSO runs; tables ``policies``, ``benchmarks`` or ``sweep``),
``grid_sweep`` (ROA at K_LQR against grid resolution), ``trajectories`` (closed-loop
simulations of the gains of another experiment; no cells of its own) and ``comparison``
(stage 1: syntheses per estimator; stage 2: evaluation cells scoring every gain with every
estimator against the simulated reference ROA).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterable

import numpy as np
import pandas as pd

from .closedloop import ClosedLoop
from .compare import audit, audits, pareto_front, ranking_agreement, tightness
from .estimator import Status
from .grid import StateGrid
from .lqr import lqr_cost, lqr_gain
from .reference import reference_roa
from .registry import available_estimators, estimator_class, get_estimator
from .synthesis import synthesize
from .systems import benchmark

__all__ = [
    "SpecError",
    "ExperimentKind",
    "SynthesisKind",
    "GridSweepKind",
    "TrajectoriesKind",
    "ComparisonKind",
    "KINDS",
    "cell_seed",
    "per_key",
    "policies_table",
    "benchmarks_table",
    "sweep_table",
    "paper_values",
]


class SpecError(ValueError):
    """A malformed experiment spec: the message names the file, the key and what was expected."""


#: Statuses of a run whose estimate is usable.
_USABLE = (Status.OK, Status.INACCURATE)


# ----------------------------------------------------------------------------- validators
def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _list_of(pred, what, nonempty=True):
    def check(v):
        if not isinstance(v, list) or (nonempty and not v) or not all(pred(x) for x in v):
            return f"a {'non-empty ' if nonempty else ''}list of {what}"
        return None

    return check


def _scalar(pred, what):
    return lambda v: None if pred(v) else what


def _per_benchmark(check_value, what):
    def check(v):
        if isinstance(v, dict):
            if not v or not all(isinstance(k, str) for k in v) or any(check_value(x) is not None for x in v.values()):
                return f"{what}, or a table of benchmark name (or 'default') -> {what}"
            return None
        return check_value(v)

    return check


def _sweep(v):
    if (
        not isinstance(v, dict)
        or set(v) != {"parameter", "values"}
        or not isinstance(v["parameter"], str)
        or not isinstance(v["values"], list)
        or not v["values"]
        or not all(_is_num(x) for x in v["values"])
    ):
        return "a table {parameter = NAME, values = [numbers, ...]} with a non-empty list"
    return None


def _estimator_params(v):
    if not isinstance(v, dict) or not all(isinstance(k, str) and isinstance(p, dict) for k, p in v.items()):
        return "a table of estimator name -> table of hyperparameters"
    return None


def _weight_pair(x):
    return isinstance(x, list) and len(x) == 2 and all(_is_num(y) and y >= 0 for y in x) and any(y > 0 for y in x)


_STR = _scalar(lambda v: isinstance(v, str) and v != "", "a non-empty string")
_POS_INT = _scalar(lambda v: _is_int(v) and v >= 1, "an integer >= 1")
_NONNEG_INT = _scalar(lambda v: _is_int(v) and v >= 0, "an integer >= 0")
_STRS = _list_of(lambda x: isinstance(x, str) and x, "strings")
_INTS_GE2 = _list_of(lambda x: _is_int(x) and x >= 2, "integers >= 2")
_PPD = _per_benchmark(_scalar(lambda v: _is_int(v) and v >= 2, "an integer >= 2"), "an integer >= 2")

#: Keys every kind accepts. ``output``: the stem of the output file names (default: the
#: spec's name); ``run_by_default = false``: run only when named with ``--experiment``.
COMMON_SCHEMA: dict[str, Callable] = {
    "name": _STR,
    "kind": _STR,
    "description": _STR,
    "benchmarks": _STRS,
    "estimators": _STRS,
    "estimator_params": _estimator_params,
    "output": _STR,
    "run_by_default": _scalar(lambda v: isinstance(v, bool), "true or false"),
}


def per_key(value, key):
    """A spec value given once, or per benchmark / estimator name with a 'default'."""
    if isinstance(value, dict):
        if key in value:
            return value[key]
        if "default" in value:
            return value["default"]
        raise SpecError(f"no value for {key!r} and no 'default' in {value!r}")
    return value


def grid_points(value, name: str, n_states: int | None = None):
    """Points per axis of a grid key (``points_per_dim``, ``search_grid``, ``report_grid``;
    ``points``, a list, entry by entry) for benchmark ``name``. A value listed under the
    benchmark's own name is used as given; one given once for every benchmark or under
    'default' is a 2-state resolution, and a system with n states gets about as many grid
    points in all: ``v^(2/n)`` per axis, rounded to an odd number when v is odd (a
    symmetric domain keeps the origin on the grid), at least 3 (``--system`` with a
    4-state system asked the quick profile's 251 points per axis, 4e9 states, before).
    ``n_states``: the system's, where the caller has it (building the system to read it
    costs more than the rest; a loop over cells passes it)."""
    listed = isinstance(value, dict) and name in value
    v = per_key(value, name)
    n = benchmark(name).n_states if n_states is None else n_states
    if listed or n == 2:
        return v

    def scale(p):
        x = float(p) ** (2.0 / n)
        q = 2 * int(round((x - 1.0) / 2.0)) + 1 if p % 2 else int(round(x))
        return max(3, q)

    return list(dict.fromkeys(scale(p) for p in v)) if isinstance(v, list) else scale(v)


def _check_params(spec: dict, est: str, params: dict) -> None:
    """The estimator accepts the hyperparameters (it validates them when constructed)."""
    try:
        get_estimator(est, **params)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{spec.get('source', spec['name'])}: key 'estimator_params.{est}': {exc}") from None


def cell_seed(global_seed: int, cell_id: str) -> int:
    """The seed of a cell: a hash of the run seed and the cell id (executor-independent)."""
    return int(hashlib.sha256(f"{global_seed}:{cell_id}".encode()).hexdigest()[:8], 16)


def _usable(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"].isin(_USABLE)]


def _gain_json(K, digits=12) -> str:
    return json.dumps(np.round(np.asarray(K, float), digits).tolist())


def _failed(exc: Exception) -> dict:
    return dict(status=Status.FAILED, message=f"{type(exc).__name__}: {exc}")


def _estimate_fields(e) -> dict:
    """The row fields of one RoaEstimate."""
    return dict(
        status=e.status,
        count=e.count,
        fraction=e.fraction,
        certified=e.certified,
        level="" if e.level is None else e.level,
        message=e.message,
    )


# ----------------------------------------------------------------------------- base
class ExperimentKind:
    """One kind of experiment: schema, cells, execution of a cell, pivot of its rows.

    Subclasses set ``name``, ``schema`` (key -> checker returning ``None`` or what was
    expected), ``required`` and ``per_estimator`` (keys that
    ``[profiles.<p>.estimator_overrides.<estimator>]`` may override), and implement
    :meth:`expand`, :meth:`run` and :meth:`pivot`.

    A cell is a plain (picklable) dict with at least ``cell_id``, ``unit`` (the name of
    the kind that runs it), ``kind`` (the row kind written to runs.csv), ``experiment``,
    ``benchmark``, ``seed``, ``points_per_dim``, ``profile`` and ``spec_hash``; the runner
    adds these identity columns to every row :meth:`run` returns.
    """

    name: str = ""
    schema: dict[str, Callable] = COMMON_SCHEMA
    required: tuple[str, ...] = ("name", "kind", "benchmarks")
    per_estimator: frozenset[str] = frozenset()

    def check(self, spec: dict, where: str) -> None:
        """Checks across keys of a resolved spec; raises :class:`SpecError`."""

    def check_estimators(self, spec: dict, estimators: list[str]) -> None:
        """Checks of a resolved spec against the estimators it will run (known once the
        command line has chosen them, before any cell runs); raises :class:`SpecError`.
        Here: every estimator accepts its ``estimator_params`` (a misspelt hyperparameter
        failed each cell at run time)."""
        for est, _, params in self._per_estimator_specs(spec, estimators):
            _check_params(spec, est, params)

    def dependencies(self, spec: dict) -> list[str]:
        """Experiments whose rows this one's pivot reads."""
        return []

    def output(self, spec: dict) -> str:
        return spec.get("output", spec["name"])

    def cost(self, cell: dict) -> float:
        """Planned cost of a cell in arbitrary units (only ratios matter): the runner's
        progress ETA weights cells by it."""
        return 1.0

    def planned_estimates(self, cell: dict) -> list[tuple]:
        """The estimates a cell will make, for ``--plan``: tuples ``(estimator, params,
        system, overrides, points_per_dim, count, warm)`` (estimator ``None`` is the
        reference ROA; ``warm``: inside a PSO, where estimates of nearby gains follow)."""
        return []

    def expand(self, spec: dict, estimators: list[str], seed: int, rows: Iterable[dict] = ()) -> list[dict]:
        """The cells of a resolved spec, given the rows already on disk."""
        raise NotImplementedError

    def run(self, cell: dict) -> list[dict]:
        """Compute one cell: its rows (an estimator failure is a ``failed`` row)."""
        raise NotImplementedError

    def pivot(self, spec: dict, rows: pd.DataFrame, context: dict) -> dict[str, pd.DataFrame]:
        """This spec's rows (of runs.csv) -> {file name: table}. ``context``: ``runs`` (all
        rows), ``specs`` (name -> resolved spec), ``notes`` (a list to append messages to)."""
        raise NotImplementedError

    # -- helpers for subclasses
    def _cell(self, spec: dict, cell_id: str, seed: int, **fields) -> dict:
        fields.setdefault("kind", self.name)
        return dict(
            cell_id=cell_id,
            unit=self.name,
            experiment=spec["name"],
            seed=cell_seed(seed, cell_id),
            profile=spec["profile"],
            spec_hash=spec["spec_hash"],
            **fields,
        )

    @staticmethod
    def _per_estimator_specs(spec: dict, estimators: list[str]):
        """(estimator, spec with its overrides, its hyperparameters) per estimator."""
        for est in estimators:
            params = spec.get("estimator_params", {}).get(est, {})
            yield est, {**spec, **spec["estimator_overrides"].get(est, {})}, params

    @staticmethod
    def _per_estimator_tables(rows: pd.DataFrame, stem: str, table: Callable) -> dict[str, pd.DataFrame]:
        return {f"{stem}_{est}.csv": table(d) for est, d in rows.groupby("estimator")}


# ----------------------------------------------------------------------------- synthesis
_SYNTHESIS_SCHEMA = {
    **COMMON_SCHEMA,
    "objectives": _list_of(lambda x: x in ("K_O", "K_max"), "objective names ('K_O', 'K_max')"),
    "particles": _list_of(lambda x: _is_int(x) and x >= 1, "integers >= 1"),
    "weights": _scalar(_weight_pair, "two non-negative numbers [w1, w2], not both 0"),
    "variant": _scalar(lambda v: v in ("trelea", "classic"), "'trelea' or 'classic'"),
    "gbest_update": _scalar(lambda v: v in ("iteration", "particle"), "'iteration' or 'particle'"),
    "runs": _POS_INT,
    "max_iter": _NONNEG_INT,
    "patience": _POS_INT,
    "points_per_dim": _PPD,
    "search_grid": _PPD,
    "report_grid": _PPD,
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
        **_SYNTHESIS_SCHEMA,
        "sweep": _sweep,
        "table": _scalar(lambda v: v in TABLES, "one of " + ", ".join(map(repr, TABLES))),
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
        n = benchmark(b).n_states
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
            system = benchmark(cell["benchmark"], **overrides)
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
            row.update(_failed(exc))
        row["wall_time_s"] = time.perf_counter() - t0
        return [row]

    def pivot(self, spec, rows, context):
        layout = {
            "policies": policies_table,
            "benchmarks": lambda d: benchmarks_table(_usable(d)),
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


@functools.lru_cache(maxsize=1)
def _paper_table() -> pd.DataFrame:
    from importlib import resources

    with (resources.files("roacompare.experiments") / "paper_values.csv").open() as fh:
        return pd.read_csv(fh)


def paper_values() -> pd.DataFrame:
    """The paper's own numbers (``experiments/paper_values.csv``: Tables 1-2, Figs. 2-3;
    long form with units; the paper's estimator is ``neural``)."""
    return _paper_table().copy()


def _paper(table: str, **match) -> dict[str, float]:
    """The paper's values of one table row as ``{quantity[_policy]: value}``."""
    d = _paper_table()
    d = d[d["table"] == table]
    for k, v in match.items():
        d = d[np.isclose(d[k].astype(float), float(v))] if k in ("particles", "parameter_value") else d[d[k] == v]
    out = {}
    for _, r in d.iterrows():
        key = (
            r["quantity"]
            if not isinstance(r["policy"], str) or table in ("table1", "fig2", "fig3")
            else f"{r['quantity']}_{r['policy']}"
        )
        out[key] = float(r["value"])
    return out


def _mean_std(d, col):
    v = pd.to_numeric(d[col], errors="coerce") if col in d else pd.Series(dtype=float)
    return (v.mean(), v.std(ddof=0)) if len(v) and v.notna().any() else (np.nan, np.nan)


def _single(d, col):
    vals = d[col].dropna().unique() if col in d else []
    return vals[0] if len(vals) == 1 else None


#: Table 1's columns (a table whose every run failed keeps them: its CSV reads back).
_POLICIES_COLUMNS = [
    "policy",
    "n_runs",
    "n_failed",
    "pct_cost",
    "pct_cost_std",
    "pct_roa",
    "pct_roa_std",
    "J_mean",
    "J_lqr",
    "count_mean",
    "count_lqr",
    "n_points",
    "time_median_s",
    "pct_true_roa",
    "pct_true_roa_std",
    "pct_roa_search",
    "paper_pct_cost",
    "paper_pct_roa",
]


def policies_table(df: pd.DataFrame) -> pd.DataFrame:
    """Table 1's layout: one row per policy (K_max, K_O) of one estimator's runs.

    ``pct_roa`` is the estimator's own ROA change on the report grid (the search grid
    when the spec has none, ``pct_roa_search`` beside it), ``pct_true_roa`` the simulated
    reference's; ``paper_*`` the paper's numbers where it has a row for this benchmark and
    swarm size.
    """
    rows = []
    b, p = _single(df, "benchmark"), _single(df, "particles")
    for obj in ("K_max", "K_O"):
        every = df[df["objective"] == obj]
        d = _usable(every)
        if d.empty:
            continue
        row = dict(policy=obj, n_runs=len(d), n_failed=len(every) - len(d))
        for col in ("pct_cost", "pct_roa"):
            row[col], row[f"{col}_std"] = _mean_std(d, col)
        row.update(
            J_mean=d["J"].mean(),
            J_lqr=d["J_lqr"].iloc[0],
            count_mean=d["count"].mean(),
            count_lqr=d["count_lqr"].iloc[0],
            n_points=d["n_points"].iloc[0],
            time_median_s=d["wall_time_s"].median(),
        )
        row["pct_true_roa"], row["pct_true_roa_std"] = _mean_std(d, "pct_true_roa")
        row["pct_roa_search"], _ = _mean_std(d, "pct_roa_search")
        paper = _paper("table1", benchmark=b, particles=p, policy=obj) if b is not None and p is not None else {}
        row.update(paper_pct_cost=paper.get("pct_cost", np.nan), paper_pct_roa=paper.get("pct_roa", np.nan))
        rows.append(row)
    return pd.DataFrame(rows, columns=_POLICIES_COLUMNS)


def _gain_range(name):
    lo, hi = benchmark(name).gain_range
    return " x ".join(f"[{a:g},{b:g}]" for a, b in zip(lo.ravel(), hi.ravel()))


_BENCHMARKS_COLUMNS = [
    "benchmark",
    "gain_range",
    "particles",
    "pct_cost_K_O",
    "pct_cost_K_max",
    "pct_roa_K_O",
    "pct_roa_K_max",
    "time_min_s",
    "time_median_s",
    "time_max_s",
    "n_runs",
    "pct_cost_K_O_std",
    "pct_cost_K_max_std",
    "pct_roa_K_O_std",
    "pct_roa_K_max_std",
    "n_runs_K_O",
    "n_runs_K_max",
    "n_points",
    "pct_true_roa_K_O",
    "pct_true_roa_K_max",
    "pct_true_roa_K_O_std",
    "pct_true_roa_K_max_std",
    "paper_pct_cost_K_O",
    "paper_pct_cost_K_max",
    "paper_pct_roa_K_O",
    "paper_pct_roa_K_max",
    "paper_time_min_s",
    "paper_time_max_s",
]


def benchmarks_table(df: pd.DataFrame) -> pd.DataFrame:
    """Table 2's layout: benchmark x swarm size, % changes of K_O and K_max (own on the
    report grid, ``pct_true_roa_*`` the reference's), synthesis times, the paper's values."""
    rows = []
    for (b, p), d in df.groupby(["benchmark", "particles"], sort=False):
        row = dict(benchmark=b, gain_range=_gain_range(b), particles=int(p))
        for obj in ("K_O", "K_max"):
            o = d[d["objective"] == obj]
            for col in ("pct_cost", "pct_roa", "pct_true_roa"):
                row[f"{col}_{obj}"], row[f"{col}_{obj}_std"] = _mean_std(o, col)
            row[f"n_runs_{obj}"] = len(o)
        row.update(
            time_min_s=d["wall_time_s"].min(),
            time_median_s=d["wall_time_s"].median(),
            time_max_s=d["wall_time_s"].max(),
            n_runs=int(min(row["n_runs_K_O"], row["n_runs_K_max"])),
            n_points=int(d["n_points"].iloc[0]),
        )
        row.update({f"paper_{k}": v for k, v in _paper("table2", benchmark=b, particles=p).items()})
        rows.append(row)
    return pd.DataFrame(rows, columns=_BENCHMARKS_COLUMNS)


_SWEEP_COLUMNS = [
    "parameter",
    "value",
    "n_runs",
    "n_stabilized",
    "count",
    "count_std",
    "fraction",
    "count_lqr",
    "pct_roa",
    "pct_cost",
    "K_first_run",
    "n_points",
    "count_true",
    "pct_true_roa",
    "paper_count",
    "paper_fraction",
]


def sweep_table(df: pd.DataFrame) -> pd.DataFrame:
    """Fig. 2's layout: one row per value of the swept parameter (own and reference ROA
    of K_O, the paper's count where it has one)."""
    # Every run counts: a sweep value where no stabilizing gain was found in the gain
    # range (a heavy pendulum at the fixed torque limit) has ROA 0, not a missing point.
    rows = []
    for v, d in df.groupby("sweep_value"):
        ok = _usable(d)
        usable = d["status"].isin(_USABLE)
        count = np.where(usable, d["count"], 0)
        true = (
            np.where(usable, pd.to_numeric(d.get("count_true"), errors="coerce"), 0)
            if "count_true" in d
            else np.full(len(d), np.nan)
        )
        b, par = d["benchmark"].iloc[0], d["sweep_parameter"].iloc[0]
        paper = _paper("fig2", benchmark=b, parameter=par, parameter_value=v)
        n = d["n_points"].iloc[0]
        rows.append(
            dict(
                parameter=par,
                value=float(v),
                n_runs=len(d),
                n_stabilized=len(ok),
                count=count.mean(),
                count_std=count.std(),
                fraction=count.mean() / n,
                count_lqr=d["count_lqr"].iloc[0],
                pct_roa=ok["pct_roa"].mean() if len(ok) else np.nan,
                pct_cost=ok["pct_cost"].mean() if len(ok) else np.nan,
                K_first_run=d.sort_values("run")["K"].iloc[0],
                n_points=int(n),
                count_true=np.nanmean(true) if np.isfinite(true).any() else np.nan,
                pct_true_roa=_mean_std(ok, "pct_true_roa")[0],
                paper_count=paper.get("count", np.nan),
                paper_fraction=paper.get("count", np.nan) / 251**2,
            )
        )
    return pd.DataFrame(rows, columns=_SWEEP_COLUMNS)


# ----------------------------------------------------------------------------- grid sweep
class GridSweepKind(ExperimentKind):
    """ROA estimate at K_LQR against points per dimension (the paper's Fig. 3)."""

    name = "grid_sweep"
    schema = {**COMMON_SCHEMA, "points": _per_benchmark(_INTS_GE2, "a non-empty list of integers >= 2")}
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
            system = benchmark(cell["benchmark"])
            est = get_estimator(cell["estimator"], **cell["estimator_params"])
            grid = StateGrid(system, cell["points_per_dim"])
            row["n_points"] = grid.n_points
            K = lqr_gain(system)
            t1 = time.perf_counter()
            e = est.estimate(system, K, grid)
            row.update(_estimate_fields(e), K=_gain_json(K), estimate_time_s=time.perf_counter() - t1)
        except Exception as exc:
            row.update(_failed(exc))
        row["wall_time_s"] = time.perf_counter() - t0
        return [row]

    def pivot(self, spec, rows, context):
        cols = ["benchmark", "points_per_dim", "n_points", "count", "fraction", "status", "estimate_time_s"]

        def table(d):
            t = d[cols].sort_values(["benchmark", "points_per_dim"]).reset_index(drop=True)
            paper = [
                _paper("fig3", benchmark=b, parameter="points_per_dim", parameter_value=n)
                for b, n in zip(t["benchmark"], t["points_per_dim"])
            ]
            t["paper_count"] = [q.get("count", np.nan) for q in paper]
            t["paper_estimate_time_s"] = [q.get("estimate_time", np.nan) for q in paper]
            return t

        return self._per_estimator_tables(rows, self.output(spec), table)


# ----------------------------------------------------------------------------- trajectories
class TrajectoriesKind(ExperimentKind):
    """Closed-loop trajectories of K_LQR and the K_O / K_max that ``gains_from`` (a
    synthesis experiment) found, from the given initial states (the paper's Fig. 1). No
    cells of its own: the pivot simulates. A system whose state dimension differs from
    the initial states' is skipped with a note."""

    name = "trajectories"
    schema = {
        **COMMON_SCHEMA,
        "gains_from": _STR,
        "initial_states": _list_of(
            lambda x: isinstance(x, list) and x and all(_is_num(y) for y in x), "lists of numbers"
        ),
        "labels": _STRS,
        "steps": _POS_INT,
        "every": _POS_INT,
    }
    required = ("name", "kind", "gains_from", "benchmarks", "initial_states", "labels", "steps")

    def check(self, spec, where):
        if len(spec["labels"]) != len(spec["initial_states"]):
            raise SpecError(f"{where}: 'labels' must have one entry per initial state")
        if len({len(x) for x in spec["initial_states"]}) != 1:
            raise SpecError(f"{where}: 'initial_states' must all have the same dimension")

    def dependencies(self, spec):
        return [spec["gains_from"]]

    def expand(self, spec, estimators, seed, rows=()):
        return []

    def run(self, cell):
        raise TypeError("a trajectories experiment has no cells")

    def pivot(self, spec, rows, context):
        src = context["specs"].get(spec["gains_from"])
        if src is None:
            return {}
        runs = context["runs"]
        dep = runs[(runs["experiment"] == spec["gains_from"]) & (runs["spec_hash"] == src["spec_hash"])]
        x0 = np.array(spec["initial_states"], float)
        every = spec.get("every", 1)
        out = []
        for b in spec["benchmarks"]:
            system = benchmark(b)
            if system.n_states != x0.shape[1]:
                context["notes"].append(
                    f"{spec['name']}: skipped {b}: its {system.n_states} states do not match "
                    f"the {x0.shape[1]}-dimensional initial states of the spec"
                )
                continue
            for est, d in dep[dep["benchmark"] == b].groupby("estimator"):
                gains = {"K_LQR": lqr_gain(system)}
                for obj in ("K_O", "K_max"):
                    o = _usable(d[d["objective"] == obj]).sort_values(["particles", "run"])
                    if len(o):
                        gains[obj] = np.array(json.loads(o["K"].iloc[0]))
                for ctrl, K in gains.items():
                    cl = ClosedLoop(system, K)
                    traj = cl.simulate(x0, spec["steps"])
                    for r in range(0, spec["steps"] + 1, every):
                        u = cl.control(traj[r])
                        for i, label in enumerate(spec["labels"]):
                            row = dict(
                                benchmark=b,
                                estimator=est,
                                controller=ctrl,
                                K=_gain_json(K, 6),
                                initial=label,
                                step=r,
                                t=r * system.tau,
                            )
                            row.update({f"x{j}": traj[r, i, j] for j in range(system.n_states)})
                            if system.n_inputs == 1:
                                row["u"] = u[i, 0]
                            else:  # one column per input (u0, u1, ...), as the states
                                row.update({f"u{j}": u[i, j] for j in range(system.n_inputs)})
                            out.append(row)
        if not out:  # every benchmark skipped or without runs: the spec's columns, without rows
            return {
                f"{self.output(spec)}.csv": pd.DataFrame(
                    columns=[
                        "benchmark",
                        "estimator",
                        "controller",
                        "K",
                        "initial",
                        "step",
                        "t",
                        *(f"x{j}" for j in range(x0.shape[1])),
                        "u",
                    ]
                )
            }
        return {f"{self.output(spec)}.csv": pd.DataFrame(out)}


# ----------------------------------------------------------------------------- comparison
_COMPARISON_SCHEMA = {
    **_SYNTHESIS_SCHEMA,
    "sample_gains": _NONNEG_INT,
    "pareto_weights": _list_of(_weight_pair, "pairs [w1, w2] of non-negative numbers, not both 0", nonempty=False),
    "pareto_estimators": _list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "evaluators": _list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "certifier_modes": _per_benchmark(
        _list_of(lambda x: x in ("grid", "lipschitz", "verified", "clipped"), "certifier modes"),
        "a list of certifier modes",
    ),
    "audit_samples": _NONNEG_INT,
    "audit_steps": _POS_INT,
    "audit_substeps": _POS_INT,
    "reference_horizon": _POS_INT,
}


class ComparisonKind(SynthesisKind):
    """Every estimator against the simulated reference ROA, in two stages.

    Stage 1 (synthesis cells): each estimator's K_O and K_max and, for the Pareto front,
    a sweep of weights, recording the visited front. Stage 2 (evaluation cells, returned
    by :meth:`expand` once every stage-1 row is on disk): one cell per (benchmark, gain)
    scoring the gain with every scorer (the spec's estimators plus its installed
    ``evaluators``; one per certifier mode the estimator class declares in
    ``certifier_modes``) against :func:`roacompare.reference.reference_roa`. Gains:
    K_LQR, a seeded sample of stabilizing gains from the gain range, the stage-1 K_O and
    K_max.
    """

    name = "comparison"
    schema = _COMPARISON_SCHEMA
    required = (
        "name",
        "kind",
        "benchmarks",
        "objectives",
        "particles",
        "max_iter",
        "patience",
        "points_per_dim",
        "weights",
        "sample_gains",
    )

    def check(self, spec, where):
        """No cross-key checks: a comparison has no ``table`` or ``sweep``."""

    def check_estimators(self, spec, estimators):
        """Every scorer has its certifier modes: a ``certifier_modes`` table without a
        'default' must name every estimator the comparison scores with (else stage 2,
        after every synthesis, would be the first to find out)."""
        super().check_estimators(spec, estimators)
        try:
            scorers = self._scorers(spec, estimators)
        except SpecError as exc:
            raise SpecError(f"{spec.get('source', spec['name'])}: key 'certifier_modes': {exc}") from None
        for est, params in scorers:
            _check_params(spec, est, params)

    def _syntheses(self, spec, estimators, seed):
        cells = []
        for est, s, params in self._per_estimator_specs(spec, estimators):
            jobs = [(obj, spec["weights"] if obj == "K_O" else [0.0, 1.0]) for obj in s["objectives"]]
            if est in spec.get("pareto_estimators", [est]):
                jobs += [(f"w={w[0]:g},{w[1]:g}", list(w)) for w in spec.get("pareto_weights", [])]
            p = s["particles"][0]
            for b in s["benchmarks"]:
                grids = self._grids(spec, s, b)
                for obj, w in jobs:
                    cells.append(
                        self._synthesis_cell(
                            spec,
                            s,
                            seed,
                            f"{spec['name']}/{b}/{est}/{obj}/p{p}",
                            b,
                            est,
                            params,
                            obj if obj in ("K_O", "K_max") else None,
                            w,
                            p,
                            0,
                            grids,
                            record_front=True,
                        )
                    )
        return cells

    def _scorers(self, spec, estimators):
        installed = available_estimators(installed_only=True)
        out = []
        for est in dict.fromkeys(estimators + [e for e in spec.get("evaluators", []) if e in installed]):
            params = spec.get("estimator_params", {}).get(est, {})
            declared = estimator_class(est).certifier_modes
            modes = (
                []
                if "certifier" in params
                else [m for m in per_key(spec.get("certifier_modes", ["grid"]), est) if m in declared]
            )
            out += [(est, {**params, "certifier": m}) for m in modes] or [(est, params)]
        return out

    def _gains(self, spec, seed, b, synthesized):
        system = benchmark(b)
        gains = [("K_LQR", "K_LQR", lqr_gain(system).tolist())]
        rng = np.random.default_rng(cell_seed(seed, f"{spec['name']}/{b}/sample"))
        lo, hi = system.gain_range
        tries = k = 0
        while k < spec["sample_gains"] and tries < 200 * max(1, spec["sample_gains"]):
            tries += 1
            K = lo + (hi - lo) * rng.random(lo.shape)
            if ClosedLoop(system, K).is_stable:
                gains.append((f"sample{k}", "sample", K.tolist()))
                k += 1
        gains += [(f"{obj}[{est}]", f"{obj}[{est}]", K) for (bb, est, obj), K in sorted(synthesized.items()) if bb == b]
        return gains

    def expand(self, spec, estimators, seed, rows=()):
        stage1 = self._syntheses(spec, estimators, seed)
        rows = list(rows)
        scorers = self._scorers(spec, estimators)
        self._check_scorers(spec, scorers, rows)  # before stage 1 computes anything
        on_disk = {r["cell_id"] for r in rows}
        if not all(c["cell_id"] in on_disk for c in stage1):
            return stage1
        synthesized = {
            (r["benchmark"], r["estimator"], r["objective"]): json.loads(r["K"])
            for r in rows
            if r.get("experiment") == spec["name"]
            and r.get("spec_hash") == spec["spec_hash"]
            and r.get("kind") == "synthesis"
            and r.get("objective") in ("K_O", "K_max")
            and r.get("status") in _USABLE
        }
        cells = []
        for b in spec["benchmarks"]:
            for gid, source, K in self._gains(spec, seed, b, synthesized):
                cells.append(
                    self._cell(
                        spec,
                        f"{spec['name']}/{b}/eval/{gid}",
                        seed,
                        kind="evaluation",
                        benchmark=b,
                        gain_id=gid,
                        gain_source=source,
                        K=K,
                        evaluators=scorers,
                        points_per_dim=grid_points(spec["points_per_dim"], b),
                        audit_samples=spec.get("audit_samples", 100),
                        audit_steps=spec.get("audit_steps", 1000),
                        audit_substeps=spec.get("audit_substeps", 10),
                        reference_horizon=spec.get("reference_horizon", 4),
                        estimator="",
                        estimator_params={},
                    )
                )
        return stage1 + cells

    @staticmethod
    def _check_scorers(spec, scorers, rows):
        """An evaluation cell scores a gain with every scorer at once, and its id does not
        name them: evaluations on disk scored by another set (a run with more or fewer
        ``--estimator``s into the same --out) would be read back as done, the new scorers
        never scored on those gains. Refused, naming both sets."""

        def key(name, params):
            params = json.loads(params or "{}") if isinstance(params, str) else params
            return name, json.dumps(params, sort_keys=True)

        want = {key(name, params) for name, params in scorers}
        have: dict[str, set] = {}
        for r in rows:
            if (
                r.get("experiment") == spec["name"]
                and r.get("spec_hash") == spec["spec_hash"]
                and r.get("kind") == "evaluation"
            ):
                have.setdefault(r["cell_id"], set()).add(key(r["estimator"], r.get("estimator_params")))
        for cell_id, scored in have.items():
            if scored != want:
                raise SpecError(
                    f"{spec['name']}: the evaluations in this --out were scored by "
                    f"{sorted({n for n, _ in scored})} ({cell_id}), this run scores by "
                    f"{sorted({n for n, _ in want})}: a comparison's gains are scored by one set of "
                    f"estimators; rerun with the same --estimator set, or use --fresh or another --out"
                )

    def run(self, cell):
        return self._evaluate(cell) if cell["kind"] == "evaluation" else super().run(cell)

    @staticmethod
    def _evaluate(cell):
        system = benchmark(cell["benchmark"])
        grid = StateGrid(system, cell["points_per_dim"])
        K = np.array(cell["K"], float)
        # The reference simulates longer than the system's default horizon, so slowly
        # converging gains from the range are decided rather than counted outside.
        ref = reference_roa(system, K, grid, horizon=cell["reference_horizon"] * system.hint("horizon"))
        common = dict(
            n_points=grid.n_points,
            gain_id=cell["gain_id"],
            gain_source=cell["gain_source"],
            K=_gain_json(K),
            J=lqr_cost(system, K),
            count_sampling=ref.count,
            undecided=int(ref.n_undecided),
        )
        rows, audited = [], []
        for name, params in cell["evaluators"]:
            t0 = time.perf_counter()
            row = dict(common, estimator=name, estimator_params=params)
            try:
                e = get_estimator(name, **params).estimate(system, K, grid)
                t = tightness(e, ref)
                row.update(
                    _estimate_fields(e),
                    tightness=t["ratio"],
                    coverage=t["coverage"],
                    outside=t["outside"],
                    estimate_time_s=e.wall_time,
                )
                if e.certified and cell["audit_samples"] > 0:
                    audited.append((row, e))
            except Exception as exc:
                row.update(_failed(exc))
            row["wall_time_s"] = time.perf_counter() - t0
            rows.append(row)
        ComparisonKind._audit(cell, system, audited)
        return rows

    @staticmethod
    def _audit(cell, system, audited):
        """The soundness audits of a cell's certified estimates (one gain), simulated
        together (:func:`roacompare.compare.audits`); each row's ``wall_time_s`` gets its
        share of their time by states sampled. Should that fail, each is audited alone,
        so a failure is its own row's."""
        if not audited:
            return
        kw = dict(
            n=cell["audit_samples"], steps=cell["audit_steps"], substeps=cell["audit_substeps"], seed=cell["seed"]
        )
        t0 = time.perf_counter()
        try:
            results = audits([e for _, e in audited], system, **kw)
        except Exception:
            results = None
        if results is not None:
            dt, total = time.perf_counter() - t0, sum(a["n_sampled"] for a in results)
            for (row, _), a in zip(audited, results):
                row.update(ComparisonKind._audit_fields(a))
                row["wall_time_s"] += dt * (a["n_sampled"] / total if total else 1.0 / len(audited))
            return
        for row, e in audited:
            t0 = time.perf_counter()
            try:
                row.update(ComparisonKind._audit_fields(audit(e, system, **kw)))
            except Exception as exc:
                row.update(_failed(exc))
            row["wall_time_s"] += time.perf_counter() - t0

    @staticmethod
    def _audit_fields(a) -> dict:
        return dict(
            audit_n=a["n_sampled"],
            audit_failed=a["n_failed"],
            audit_left_domain=a["n_left_domain"],
            audit_left_set=a["n_left_set"],
            audit_undecided=a["n_undecided"],
            audit_worst="" if a["worst_state"] is None else json.dumps(a["worst_state"]),
        )

    def pivot(self, spec, rows, context):
        ev = rows[rows["kind"] == "evaluation"].copy()
        syn = rows[rows["kind"] == "synthesis"].copy()
        stem = self.output(spec)
        out = {}
        if len(ev):
            ev["label"] = _mode_label(ev)
            out.update(_evaluation_tables(stem, ev, syn))
        out.update(_pareto_tables(syn))
        return out


def _mode_label(df):
    """Estimator label with its certifier mode when it has one: quadratic[lipschitz]."""

    def one(r):
        p = r["estimator_params"]
        p = json.loads(p) if isinstance(p, str) and p else {}
        return f"{r['estimator']}[{p['certifier']}]" if "certifier" in p else r["estimator"]

    return df.apply(one, axis=1)


def _evaluation_tables(stem, ev, syn):
    out = {}
    cols = [
        "benchmark",
        "label",
        "estimator",
        "gain_id",
        "gain_source",
        "status",
        "certified",
        "count",
        "count_sampling",
        "undecided",
        "tightness",
        "coverage",
        "outside",
        "fraction",
        "J",
        "n_points",
        "estimate_time_s",
    ]
    out[f"{stem}_tightness.csv"] = ev[cols].rename(columns={"label": "estimator_mode"}).reset_index(drop=True)
    rank = []
    # A gain whose reference simulation leaves more than 1 % of the grid undecided
    # (slow closed loops) has no trustworthy "true" size: left out of the summary.
    ev["decided"] = ev["undecided"].fillna(0) <= 0.01 * ev["n_points"]
    for (b, lab), d in ev.groupby(["benchmark", "label"], sort=False):
        ok = d[d["status"].isin(_USABLE + (Status.UNSTABLE,)) & d["decided"]]
        r = ranking_agreement(ok["count"].to_numpy(float), ok["count_sampling"].to_numpy(float))
        cert = ok[ok["certified"] == True]  # noqa: E712
        rank.append(
            dict(
                benchmark=b,
                estimator_mode=lab,
                **r,
                n_gains_undecided=int((~d["decided"]).sum()),
                tightness_median=ok["tightness"].median(),
                tightness_max=ok["tightness"].max(),
                coverage_median=ok["coverage"].median(),
                max_outside=ok["outside"].max() if len(ok) else np.nan,
                n_certified=len(cert),
                estimate_time_median_s=ok["estimate_time_s"].median(),
            )
        )
    out[f"{stem}_ranking.csv"] = pd.DataFrame(rank)
    cross = []
    for _, r in ev[ev["gain_source"].str.contains(r"\[", regex=True)].iterrows():
        obj, by = r["gain_source"].split("[", 1)
        by = by.rstrip("]")
        base = ev[(ev["benchmark"] == r["benchmark"]) & (ev["gain_id"] == "K_LQR") & (ev["label"] == r["label"])]
        c0 = base["count"].iloc[0] if len(base) else np.nan
        s = syn[(syn["benchmark"] == r["benchmark"]) & (syn["estimator"] == by) & (syn["objective"] == obj)]
        cross.append(
            dict(
                benchmark=r["benchmark"],
                objective=obj,
                synthesized_by=by,
                scored_by=r["label"],
                count=r["count"],
                count_K_LQR=c0,
                pct_roa_vs_K_LQR=100.0 * (r["count"] / c0 - 1.0) if c0 else np.nan,
                count_sampling=r["count_sampling"],
                J=r["J"],
                status=r["status"],
                synthesis_time_s=s["wall_time_s"].iloc[0] if len(s) else np.nan,
            )
        )
    out[f"{stem}_cross.csv"] = pd.DataFrame(cross)
    aud = ev[ev["certified"] == True]  # noqa: E712
    out["audit.csv"] = (
        aud[
            [
                "benchmark",
                "label",
                "gain_id",
                "count",
                "audit_n",
                "audit_failed",
                "audit_left_domain",
                "audit_left_set",
                "audit_undecided",
                "audit_worst",
            ]
        ]
        .rename(
            columns={
                "label": "estimator_mode",
                "audit_n": "n_sampled",
                "audit_failed": "n_failed",
                "audit_left_domain": "n_left_domain",
                "audit_left_set": "n_left_set",
                "audit_undecided": "n_undecided",
                "audit_worst": "failing_state",
            }
        )
        .reset_index(drop=True)
    )
    return out


def _pareto_tables(syn):
    out = {}
    for est, d in syn.groupby("estimator"):
        # a visited front point is [J, count, K] with K as the runs' (m, n) JSON
        pts = [
            dict(benchmark=r["benchmark"], J=p[0], count=p[1], K=json.dumps(p[2]))
            for _, r in d.iterrows()
            if isinstance(r["front"], str) and r["front"]
            for p in json.loads(r["front"])
        ]
        rows_out = []
        P = pd.DataFrame(pts)
        for b, dd in P.groupby("benchmark", sort=False) if len(P) else []:
            for i in pareto_front(dd["J"].to_numpy(), dd["count"].to_numpy()):
                rows_out.append(
                    dict(
                        benchmark=b,
                        source="visited",
                        w1=np.nan,
                        w2=np.nan,
                        J=dd["J"].iloc[i],
                        count=int(dd["count"].iloc[i]),
                        K=dd["K"].iloc[i],
                    )
                )
        for _, r in _usable(d).iterrows():
            rows_out.append(
                dict(
                    benchmark=r["benchmark"],
                    source="weights",
                    w1=r["w1"],
                    w2=r["w2"],
                    J=r["J"],
                    count=int(r["count"]),
                    K=r["K"],
                )
            )
        out[f"pareto_{est}.csv"] = pd.DataFrame(
            rows_out, columns=["benchmark", "source", "w1", "w2", "J", "count", "K"]
        )
    return out


#: The experiment kinds by name.
KINDS: dict[str, ExperimentKind] = {
    k.name: k for k in (SynthesisKind(), GridSweepKind(), TrajectoriesKind(), ComparisonKind())
}
