"""What a person reads: the compact summary printed at the end of a run, the "Which
estimator should I trust?" table from the comparison, and ``report.md`` (the tables,
figures, the paper's claims checked and the provenance).
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from ..estimator import Status
from .claims import claims_table
from .kinds import KINDS
from .outputs import per_estimator_tables
from .pivots import searched
from .provenance import code_provenance, code_version

__all__ = ["summary_tables", "failed_tables", "format_summary", "trust_table", "write_markdown"]


def _num(v, digits=1):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-"
    return "-" if not np.isfinite(v) else f"{v:.{digits}f}"


def _triple(row, obj):
    return "/".join(_num(row.get(f"{q}_{obj}")) for q in ("pct_cost", "pct_roa", "pct_true_roa")) + _iterations(
        row, f"_{obj}"
    )


def _iterations(row, suffix=""):
    """`` [n it]`` after a synthesis cell: the PSO iterations its runs made (a range where
    they differ), ``: no search`` where one stopped before MIN_SEARCH_ITERATIONS."""
    lo, hi = row.get(f"iterations_min{suffix}"), row.get(f"iterations_max{suffix}")
    try:
        lo, hi = int(lo), int(hi)
    except (TypeError, ValueError):
        return ""
    note = "" if searched(row.get(f"searched{suffix}")) else ": no search"
    return f" [{lo if lo == hi else f'{lo}-{hi}'} it{note}]"


def _side_by_side(per, keys, names, what, cell, paper_key, paper_name, paper_cell) -> list[dict]:
    """Rows keyed by the columns ``keys`` (labelled ``names``), a column ``"<est> <what>"``
    per estimator (``cell`` of its matching row) and the paper's (``paper_cell``) where
    its ``paper_key`` has a value."""
    index = pd.concat([d[list(keys)] for d in per.values()]).drop_duplicates()
    rows = []
    for _, k in index.iterrows():
        row = {name: (int(k[key]) if key != "benchmark" else k[key]) for key, name in zip(keys, names)}
        paper = None
        for est, d in per.items():
            hit = d[np.logical_and.reduce([d[key] == k[key] for key in keys])]
            row[f"{est} {what}"] = cell(hit.iloc[0]) if len(hit) else "-"
            paper = hit.iloc[0] if len(hit) else paper
        if paper is not None and np.isfinite(paper.get(paper_key, np.nan)):
            row[paper_name] = paper_cell(paper)
        rows.append(row)
    return rows


def _has_rows(d: pd.DataFrame) -> bool:
    """Whether an estimator's table has a row of a run that did not fail (the synthesis
    tables keep only those; Fig. 3's keeps every run with its status)."""
    return bool(len(d)) and ("status" not in d or bool((d["status"] != Status.FAILED).any()))


def _no_rows(title: str, name: str, spec: dict, labels, runs: pd.DataFrame | None) -> tuple[str, pd.DataFrame]:
    """The summary entry of the estimators (labels: ``quadratic``, ``quadratic[grid]``)
    whose table of a spec has no successful row: each with its first failure message
    (from ``runs``, the rows of runs.csv, where given)."""
    first = []
    for label in labels:
        msg = "see the message column of runs.csv"
        if runs is not None and {"experiment", "spec_hash", "estimator", "status", "message"} <= set(runs.columns):
            d = runs[
                (runs["experiment"] == name)
                & (runs["spec_hash"] == spec["spec_hash"])
                & (runs["estimator"] == label.split("[")[0])
                & (runs["status"] == Status.FAILED)
            ]
            msgs = d["message"].dropna()
            msg = str(msgs.iloc[0]) if len(msgs) else "-"
        first.append(msg)
    return f"{title}: no successful rows", pd.DataFrame({"estimator": list(labels), "first failure": first})


def failed_tables(summary: list[tuple[str, pd.DataFrame]]) -> list[str]:
    """The entries "<experiment> (<estimators>)" of a summary (:func:`summary_tables`, given
    runs.csv's rows) whose estimators have no successful row because their runs failed;
    not a comparison mode without rows because the reference decided none of its gains
    (its runs ok: no failure message, "-")."""
    out = []
    for title, df in summary:
        if not title.endswith(": no successful rows") or "first failure" not in df:
            continue
        failed = [str(e) for e, m in zip(df["estimator"], df["first failure"]) if m != "-"]
        if failed:
            out.append(f"{title.split(':')[0]} ({', '.join(failed)})")
    return out


def summary_tables(
    tables: dict[str, pd.DataFrame], specs: dict[str, dict], runs: pd.DataFrame | None = None
) -> list[tuple[str, pd.DataFrame]]:
    """Compact tables of a run, every estimator side by side, rounded: one per spec
    (Table 1, Table 2, Fig. 2 and Fig. 3 series, the comparison's ranking).

    Cells of synthesis tables read ``dJ/dR/dR_true``: % change of the LQR cost, of the
    estimator's own ROA (report grid) and of the simulated reference ROA w.r.t. K_LQR,
    followed by ``[n it]``, the PSO iterations the runs made (``: no search`` where one
    stopped before :data:`~roacompare.pipeline.pivots.MIN_SEARCH_ITERATIONS`).
    Estimators whose table has no successful row (every run failed) are left out of it
    and listed in an entry "<title>: no successful rows", with their first failure
    message where ``runs`` (the rows of runs.csv) is given.
    """
    out = []
    for name, spec in specs.items():
        kind = KINDS[spec["kind"]]
        stem = kind.output(spec)
        per = per_estimator_tables(tables, stem, specs)
        title = f"{name}: {spec.get('description', '')}".rstrip(": ")
        empty = (
            [est for est, d in per.items() if not _has_rows(d)] if spec["kind"] in ("synthesis", "grid_sweep") else []
        )
        per = {est: d for est, d in per.items() if est not in empty}
        if spec["kind"] == "synthesis" and per:
            layout = kind.table(spec)
            if layout == "policies":
                rows = []
                for est, d in per.items():
                    row = {"estimator": est}
                    for _, r in d.iterrows():
                        row[f"{r['policy']} dJ/dR/dR_true %"] = "/".join(
                            _num(r.get(q)) for q in ("pct_cost", "pct_roa", "pct_true_roa")
                        ) + _iterations(r)
                    rows.append(row)
                    paper = d.set_index("policy")
                if len(rows) and "paper_pct_cost" in paper and paper["paper_pct_cost"].notna().any():
                    rows.append(
                        {
                            "estimator": "paper (neural)",
                            **{
                                f"{pol} dJ/dR/dR_true %": f"{_num(r['paper_pct_cost'])}/{_num(r['paper_pct_roa'])}/-"
                                for pol, r in paper.iterrows()
                            },
                        }
                    )
                out.append((title, pd.DataFrame(rows)))
            elif layout == "benchmarks":
                rows = _side_by_side(
                    per,
                    ("benchmark", "particles"),
                    ("benchmark", "particles"),
                    "K_O",
                    lambda r: _triple(r, "K_O"),
                    "paper_pct_roa_K_O",
                    "paper K_O",
                    lambda r: f"{_num(r['paper_pct_cost_K_O'])}/{_num(r['paper_pct_roa_K_O'])}/-",
                )
                out.append((title + " (K_O: dJ/dR/dR_true %)", pd.DataFrame(rows)))
            else:
                values = sorted(set().union(*[set(d["value"]) for d in per.values()]))
                rows = []
                for v in values:
                    row = {spec.get("sweep", {}).get("parameter", "value"): v}
                    paper = np.nan
                    for est, d in per.items():
                        hit = d[d["value"] == v]
                        row[f"{est} count/true"] = (
                            f"{_num(hit['count'].iloc[0], 0)}/{_num(hit['count_true'].iloc[0], 0)}"
                            + _iterations(hit.iloc[0])
                            if len(hit)
                            else "-"
                        )
                        paper = hit["paper_count"].iloc[0] if len(hit) else paper
                    row["paper count (251^2)"] = _num(paper, 0)
                    rows.append(row)
                out.append((title, pd.DataFrame(rows)))
        elif spec["kind"] == "grid_sweep" and per:
            rows = _side_by_side(
                per,
                ("benchmark", "points_per_dim"),
                ("benchmark", "points"),
                "count (s)",
                lambda r: f"{_num(r['count'], 0)} ({_num(r['estimate_time_s'], 2)})",
                "paper_count",
                "paper count (s)",
                lambda r: f"{_num(r['paper_count'], 0)} ({_num(r['paper_estimate_time_s'], 0)})",
            )
            out.append((title + " (ROA count and estimate time at K_LQR)", pd.DataFrame(rows)))
        elif spec["kind"] == "comparison" and f"{stem}_ranking.csv" in tables:
            r = tables[f"{stem}_ranking.csv"]
            if len(r):  # a mode that ranked no gain anywhere: all its evaluations failed
                scored = set(r.loc[r["n_gains"] > 0, "estimator_mode"])
                empty = [m for m in dict.fromkeys(r["estimator_mode"]) if m not in scored]
                r = r[r["estimator_mode"].isin(scored)]
            if len(r):
                t = r.pivot_table(
                    index="benchmark",
                    columns="estimator_mode",
                    sort=False,
                    aggfunc="first",
                    values=["coverage_median", "kendall_tau"],
                    dropna=False,
                )
                rows = []
                for b in dict.fromkeys(r["benchmark"]):
                    row = {"benchmark": b}
                    for mode in dict.fromkeys(r["estimator_mode"]):
                        row[mode] = (
                            f"{_num(t.loc[b, ('coverage_median', mode)], 2)}/{_num(t.loc[b, ('kendall_tau', mode)], 2)}"
                        )
                    rows.append(row)
                out.append((title + " (median coverage of the true ROA / Kendall tau)", pd.DataFrame(rows)))
        if empty:
            out.append(_no_rows(title, name, spec, empty, runs))
    return out


def format_summary(summary: list[tuple[str, pd.DataFrame]]) -> str:
    """The summary as plain text for a terminal (a table without rows as "(no rows)", as
    in report.md)."""
    return "\n\n".join(f"{title}\n{df.to_string(index=False) if len(df) else '(no rows)'}" for title, df in summary)


def trust_table(tables: dict[str, pd.DataFrame]) -> tuple[pd.DataFrame, list[str]]:
    """ "Which estimator should I trust?", generated from a comparison's tables: per
    benchmark and estimator (certifier mode), median coverage of the true ROA / Kendall
    tau against the true ranking / fraction of gain pairs ordered wrongly; and one line
    of reading per finding."""
    rank = next((v for k, v in tables.items() if k.endswith("_ranking.csv")), None)
    if rank is None or not len(rank):
        return pd.DataFrame(), []
    modes = list(dict.fromkeys(rank["estimator_mode"]))
    rows = []
    for b, d in rank.groupby("benchmark", sort=False):
        row = {"benchmark": b}
        for _, r in d.iterrows():
            row[r["estimator_mode"]] = (
                f"{_num(r['coverage_median'], 2)} / {_num(r['kendall_tau'], 2)} / {_num(r['wrong_fraction'], 2)}"
            )
        rows.append(row)
    table = pd.DataFrame(rows, columns=["benchmark"] + modes)
    lines = []
    cert = rank[rank["n_certified"] > 0]
    if len(cert):
        cov = cert.groupby("estimator_mode")["coverage_median"].median().sort_values(ascending=False)
        lines.append(
            f"Coverage: the certified estimate closest to the true ROA is {cov.index[0]} (median coverage "
            f"{cov.iloc[0]:.2f} over the benchmarks); the loosest is {cov.index[-1]} ({cov.iloc[-1]:.2f})."
        )
        tau = cert.groupby("estimator_mode")["kendall_tau"].median().sort_values(ascending=False)
        lines.append(
            f"Ranking: {tau.index[0]} orders the gains most like the true ROA (median Kendall tau "
            f"{tau.iloc[0]:+.2f}); {tau.index[-1]} least ({tau.iloc[-1]:+.2f}). A wrong order means "
            f"synthesizing with it can pick a gain whose true ROA is smaller."
        )
        worst = cert.loc[cert["kendall_tau"].idxmin()] if cert["kendall_tau"].notna().any() else None
        if worst is not None and worst["kendall_tau"] < 0:
            lines.append(
                f"Wrong direction: on {worst['benchmark']} {worst['estimator_mode']} ranks the gains against "
                f"the true ROA (tau {worst['kendall_tau']:+.2f}, {worst['wrong_fraction']:.0%} of the pairs)."
            )
    audit = tables.get("audit.csv")
    if audit is not None and len(audit):
        a = audit.groupby("estimator_mode")[["n_sampled", "n_failed"]].sum()
        bad = a[a["n_failed"] > 0]
        good = a[a["n_failed"] == 0]
        if len(bad):
            lines.append(
                "Soundness: states sampled inside the certified sets and simulated finely left the sets of "
                + ", ".join(f"{m} ({int(r['n_failed'])} of {int(r['n_sampled'])})" for m, r in bad.iterrows())
                + "; grid-mode sets are certified on grid points only."
            )
        if len(good):
            lines.append("No violation in the audit for " + ", ".join(good.index) + ".")
    return table, lines


def _md(df: pd.DataFrame) -> str:
    return df.to_markdown(index=False) if len(df) else "(no rows)"


def write_markdown(
    out: Path,
    specs: dict[str, dict],
    tables: dict[str, pd.DataFrame],
    figures: list[Path],
    command: str,
    seed: int,
    notes: list[str] = (),
) -> Path:
    """Write ``out/report.md``: the summary tables, every full table, the figures, the
    trust table with its reading, the paper's claims checked, and the provenance."""
    out = Path(out)
    prov = code_provenance()
    lines = [
        "# roacompare report",
        "",
        f"Command: `{command}`  ",
        f"Seed: {seed}  ",
        f"roacompare {prov['version']} ({prov['source']}"
        f"{', commit ' + prov['git_commit'] if prov['git_commit'] else ''}), "
        f"code version {code_version()}  ",
        f"Python {sys.version.split()[0]}, {platform.platform()}, {os.cpu_count()} CPUs",
        "",
    ]
    runs = pd.read_csv(out / "runs.csv") if (out / "runs.csv").exists() else None
    summary = summary_tables(tables, specs, runs)
    if summary:
        lines += [
            "## Summary",
            "",
            "Synthesis cells read `dJ/dR/dR_true`: % change of the LQR cost, of the synthesizing estimator's "
            "own ROA (on the report grid) and of the simulated reference ROA, each w.r.t. K_LQR; `paper` is "
            "Chakraborty & Saha's number (their estimator: neural).",
            "",
        ]
        for title, df in summary:
            lines += [f"### {title}", "", _md(df), ""]
    trust, reading = trust_table(tables)
    if len(trust):
        lines += [
            "## Which estimator should I trust?",
            "",
            "Median coverage of the true (simulated) ROA / Kendall tau of the estimator's ranking of the gains "
            "against the true ranking / fraction of gain pairs ordered wrongly.",
            "",
            _md(trust),
            "",
        ]
        lines += [f"- {r}" for r in reading] + [""]
    claims = claims_table(tables, specs)
    if len(claims):
        lines += ["## The paper's claims, checked", "", _md(claims), ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    if figures:
        lines += ["## Figures", ""] + [f"![{p.stem}]({p.name})" for p in figures] + [""]
    lines += ["## Tables", ""]
    for fname, df in tables.items():
        if len(df) <= 60:
            lines += [f"### {fname}", "", _md(df.round(4)), ""]
        else:
            lines += [f"### {fname}", "", f"{len(df)} rows: see [{fname}]({fname}).", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
