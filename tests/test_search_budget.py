"""Honest synthesis tables: every row carries the PSO budget it ran under, and a run that
stopped before MIN_SEARCH_ITERATIONS iterations is marked as no search, from which the
summary and the claims table draw no verdict."""

import numpy as np
import pandas as pd

from roacompare.pipeline.calibration import plan
from roacompare.pipeline.claims import NO_SEARCH, claims_table
from roacompare.pipeline.pivots import (
    BUDGET_COLUMNS,
    MIN_SEARCH_ITERATIONS,
    benchmarks_table,
    policies_table,
    search_budget,
)
from roacompare.pipeline.report import summary_tables


def _rows(iterations, objective="K_O", particles=25, benchmark="pendulum_a", stop=None):
    n = len(iterations)
    return pd.DataFrame(
        dict(
            benchmark=benchmark,
            objective=objective,
            particles=particles,
            run=range(n),
            status="ok",
            pct_cost=np.linspace(1.0, 2.0, n),
            pct_roa=np.linspace(10.0, 20.0, n),
            pct_true_roa=np.linspace(5.0, 6.0, n),
            J=1.0,
            J_lqr=1.0,
            count=100,
            count_lqr=90,
            n_points=51**2,
            wall_time_s=1.0,
            iterations=iterations,
            evaluations=[particles * (i + 1) for i in iterations],
            stop_reason=stop or ["patience"] * n,
            search_points_per_dim=51,
            points_per_dim=101,
        )
    )


def test_search_budget_counts_iterations_and_stop_reasons():
    b = search_budget(_rows([2, 12, 50], stop=["patience", "patience", "max_iter"]))
    assert (b["iterations_min"], b["iterations_median"], b["iterations_max"]) == (2, 12.0, 50)
    assert b["evaluations_median"] == 25 * 13 and b["particles"] == 25 and b["search_points_per_dim"] == 51
    assert b["stop_reasons"] == "patience x2; max_iter x1"
    assert b["searched"] is False  # one run stopped at 2
    assert search_budget(_rows([MIN_SEARCH_ITERATIONS, 40]))["searched"] is True
    assert search_budget(_rows([MIN_SEARCH_ITERATIONS - 1, 40]))["searched"] is False
    # no iterations at all (a failed run, K_LQR): not a search
    assert search_budget(_rows([np.nan, 40]))["searched"] is False


def test_tables_carry_the_budget():
    df = pd.concat([_rows([3, 4], "K_O"), _rows([30, 41], "K_max")])
    t1 = policies_table(df).set_index("policy")
    assert set(BUDGET_COLUMNS) <= set(t1.columns)
    assert t1.loc["K_O", "iterations_min"] == 3 and not t1.loc["K_O", "searched"]
    assert t1.loc["K_max", "iterations_max"] == 41 and t1.loc["K_max", "searched"]
    t2 = benchmarks_table(df).iloc[0]
    assert t2["iterations_min_K_O"] == 3 and not t2["searched_K_O"] and t2["searched_K_max"]
    assert t2["stop_reasons_K_max"] == "patience x2"


def _table1(iterations_o, iterations_max):
    specs, _ = plan(["table1"], "smoke", estimators=["quadratic"])
    df = pd.concat([_rows(iterations_o, "K_O"), _rows(iterations_max, "K_max")])
    # K_O: a lower cost and an ROA close to K_max's, so the claim holds where it is judged
    df.loc[df["objective"] == "K_max", "pct_cost"] = 50.0
    return specs, {"table1_quadratic.csv": policies_table(df)}


def test_claims_draw_no_verdict_from_a_run_that_did_not_search():
    specs, tables = _table1([2, 3], [30, 40])
    row = claims_table(tables, specs).set_index("claim").filter(like="(a)", axis=0).iloc[0]
    assert row["verdict"] == NO_SEARCH and "before 10 iterations" in row["reason"] and "K_O" in row["reason"]
    specs, tables = _table1([20, 30], [30, 40])
    row = claims_table(tables, specs).set_index("claim").filter(like="(a)", axis=0).iloc[0]
    assert row["verdict"] == "holds"


def test_summary_shows_the_iterations_and_no_search():
    specs, tables = _table1([2, 3], [30, 30])
    [(_, t)] = summary_tables(tables, specs)
    cells = t.iloc[0].to_dict()
    assert cells["K_O dJ/dR/dR_true %"].endswith("[2-3 it: no search]")
    assert cells["K_max dJ/dR/dR_true %"].endswith("[30 it]")
