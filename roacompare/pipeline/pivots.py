"""Table layouts: the pivots of runs.csv rows into the paper's tables.

Each is a function of a DataFrame of rows (one estimator's, one spec's) returning a
table; they only pivot, nothing is computed again. ``policies_table`` is Table 1's layout,
``benchmarks_table`` Table 2's, ``sweep_table`` Fig. 2's; the comparison's and the Pareto
fronts' tables are here too, and :func:`with_gain_columns` adds a gain's entries as
numbers beside its JSON.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from ..compare import pareto_front, ranking_agreement
from ..estimator import Status
from ..registry import get_system
from .paper import paper_row

__all__ = [
    "policies_table",
    "benchmarks_table",
    "sweep_table",
    "with_gain_columns",
    "USABLE",
    "MIN_SEARCH_ITERATIONS",
    "search_budget",
    "searched",
]


#: Statuses of a run whose estimate is usable.
USABLE = (Status.OK, Status.INACCURATE)


def usable(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"].isin(USABLE)]


#: A synthesis whose PSO stopped before this many iterations is no search: its gain is
#: K_LQR or a neighbour of it, so its table row says nothing about the estimator and no
#: claim is drawn from it (``searched`` is False).
MIN_SEARCH_ITERATIONS = 10

#: The budget columns of a synthesis table (per policy in Table 2, with its suffix).
BUDGET_COLUMNS = [
    "particles",
    "search_points_per_dim",
    "iterations_min",
    "iterations_median",
    "iterations_max",
    "evaluations_median",
    "stop_reasons",
    "searched",
]


def search_budget(d: pd.DataFrame) -> dict:
    """The PSO budget that synthesis rows ``d`` ran under: swarm size, search grid,
    iterations run (min/median/max), evaluations (median), the stop reasons with their
    counts (``"patience x2; max_iter x1"``) and ``searched``: every run iterated at least
    :data:`MIN_SEARCH_ITERATIONS` times. Rows without iterations (K_LQR, a failed run)
    count as not searched."""
    it = pd.to_numeric(d["iterations"], errors="coerce") if "iterations" in d else pd.Series(dtype=float)
    ev = pd.to_numeric(d["evaluations"], errors="coerce") if "evaluations" in d else pd.Series(dtype=float)
    reasons = d["stop_reason"].dropna().astype(str) if "stop_reason" in d else pd.Series(dtype=str)
    reasons = reasons[reasons != ""]
    counts = reasons.value_counts(sort=False)
    column = "search_points_per_dim" if "search_points_per_dim" in d else "points_per_dim"
    grid = pd.to_numeric(d[column], errors="coerce") if column in d else pd.Series(dtype=float)
    particles = pd.to_numeric(d["particles"], errors="coerce") if "particles" in d else pd.Series(dtype=float)
    return dict(
        particles=_int_or_nan(particles.max()),
        search_points_per_dim=_int_or_nan(grid.max()),
        iterations_min=_int_or_nan(it.min()),
        iterations_median=float(it.median()) if it.notna().any() else np.nan,
        iterations_max=_int_or_nan(it.max()),
        evaluations_median=float(ev.median()) if ev.notna().any() else np.nan,
        stop_reasons="; ".join(f"{r} x{n}" for r, n in counts.items()),
        searched=bool(len(it) and it.notna().all() and it.min() >= MIN_SEARCH_ITERATIONS),
    )


def searched(value) -> bool:
    """Whether a table's ``searched`` cell (a bool, or its CSV text) says the runs searched."""
    return value in (True, "True")


def _int_or_nan(v):
    return int(v) if v is not None and np.isfinite(v) else np.nan


def mean_std(d, col):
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
    *BUDGET_COLUMNS,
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
        d = usable(every)
        if d.empty:
            continue
        row = dict(policy=obj, n_runs=len(d), n_failed=len(every) - len(d))
        for col in ("pct_cost", "pct_roa"):
            row[col], row[f"{col}_std"] = mean_std(d, col)
        row.update(
            J_mean=d["J"].mean(),
            J_lqr=d["J_lqr"].iloc[0],
            count_mean=d["count"].mean(),
            count_lqr=d["count_lqr"].iloc[0],
            n_points=d["n_points"].iloc[0],
            time_median_s=d["wall_time_s"].median(),
        )
        row["pct_true_roa"], row["pct_true_roa_std"] = mean_std(d, "pct_true_roa")
        row["pct_roa_search"], _ = mean_std(d, "pct_roa_search")
        paper = paper_row("table1", benchmark=b, particles=p, policy=obj) if b is not None and p is not None else {}
        row.update(paper_pct_cost=paper.get("pct_cost", np.nan), paper_pct_roa=paper.get("pct_roa", np.nan))
        row.update(search_budget(every))
        rows.append(row)
    return pd.DataFrame(rows, columns=_POLICIES_COLUMNS)


def _gain_range(name):
    lo, hi = get_system(name).gain_range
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
    *[f"{c}_{obj}" for obj in ("K_O", "K_max") for c in BUDGET_COLUMNS if c != "particles"],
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
                row[f"{col}_{obj}"], row[f"{col}_{obj}_std"] = mean_std(o, col)
            row[f"n_runs_{obj}"] = len(o)
            budget = search_budget(o)
            row.update({f"{c}_{obj}": budget[c] for c in BUDGET_COLUMNS if c != "particles"})
        row.update(
            time_min_s=d["wall_time_s"].min(),
            time_median_s=d["wall_time_s"].median(),
            time_max_s=d["wall_time_s"].max(),
            n_runs=int(min(row["n_runs_K_O"], row["n_runs_K_max"])),
            n_points=int(d["n_points"].iloc[0]),
        )
        row.update({f"paper_{k}": v for k, v in paper_row("table2", benchmark=b, particles=p).items()})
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
    *BUDGET_COLUMNS,
]


def sweep_table(df: pd.DataFrame) -> pd.DataFrame:
    """Fig. 2's layout: one row per value of the swept parameter (own and reference ROA
    of K_O, the paper's count where it has one)."""
    # Every run counts: a sweep value where no stabilizing gain was found in the gain
    # range (a heavy pendulum at the fixed torque limit) has ROA 0, not a missing point.
    rows = []
    for v, d in df.groupby("sweep_value"):
        ok = usable(d)
        is_usable = d["status"].isin(USABLE)
        count = np.where(is_usable, d["count"], 0)
        true = (
            np.where(is_usable, pd.to_numeric(d.get("count_true"), errors="coerce"), 0)
            if "count_true" in d
            else np.full(len(d), np.nan)
        )
        b, par = d["benchmark"].iloc[0], d["sweep_parameter"].iloc[0]
        paper = paper_row("fig2", benchmark=b, parameter=par, parameter_value=v)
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
                pct_true_roa=mean_std(ok, "pct_true_roa")[0],
                paper_count=paper.get("count", np.nan),
                paper_fraction=paper.get("count", np.nan) / 251**2,
                **search_budget(d),
            )
        )
    return pd.DataFrame(rows, columns=_SWEEP_COLUMNS)


def mode_label(df):
    """Estimator label with its certifier mode when it has one: quadratic[lipschitz]."""

    def one(r):
        p = r["estimator_params"]
        p = json.loads(p) if isinstance(p, str) and p else {}
        return f"{r['estimator']}[{p['certifier']}]" if "certifier" in p else r["estimator"]

    return df.apply(one, axis=1)


def evaluation_tables(stem, ev, syn):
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
        ok = d[d["status"].isin(USABLE + (Status.UNSTABLE,)) & d["decided"]]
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


def pareto_tables(syn):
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
        for _, r in usable(d).iterrows():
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


def with_gain_columns(df: pd.DataFrame) -> pd.DataFrame:
    """The gain columns (``K``, ``K_first_run``: JSON) also as numbers: ``K_0_0``, ``K_0_1``,
    ... (entry (i, j) of the gain), beside the JSON column."""
    for col in [c for c in ("K", "K_first_run") if c in df.columns]:
        parsed = [np.atleast_2d(json.loads(v)) if isinstance(v, str) and v.startswith("[") else None for v in df[col]]
        shapes = {p.shape for p in parsed if p is not None}
        if len(shapes) != 1:
            continue
        m, n = shapes.pop()
        stem = "K" if col == "K" else f"{col}_K"
        at = list(df.columns).index(col) + 1
        for i in range(m):
            for j in range(n):
                if f"{stem}_{i}_{j}" not in df.columns:
                    df.insert(at, f"{stem}_{i}_{j}", [np.nan if p is None else p[i, j] for p in parsed])
                    at += 1
    return df
