"""Outputs of a run: each spec's tables (pivoted by its kind), the reproducibility report
``report.csv`` (versions, machine, command, spec hashes, every cell's seed), the compact
summary printed at the end of a run, and ``report.md``: the same tables for a person, the
figures, the "Which estimator should I trust?" table generated from the comparison, the
paper's claims checked, and the provenance."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pandas as pd

from ._version import __version__
from .estimator import Status
from .kinds import KINDS
from .runner import Runner, code_version, plan
from .systems import benchmark

__all__ = [
    "run_experiment",
    "load_results",
    "execute",
    "pivot_tables",
    "write_tables",
    "write_report",
    "with_gain_columns",
    "code_provenance",
    "summary_tables",
    "failed_tables",
    "format_summary",
    "write_markdown",
    "trust_table",
    "claims_table",
]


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


def code_provenance() -> dict[str, str]:
    """The installed version of roacompare (package metadata) and, when it runs from a
    git checkout of roacompare itself, that checkout's commit: never the commit of some
    other repository that happens to contain site-packages."""
    out = {"version": "", "git_commit": "", "source": "installed"}
    try:
        out["version"] = metadata.version("roacompare")
    except metadata.PackageNotFoundError:
        out["version"] = __version__
    root = Path(__file__).resolve().parents[1]
    project = root / "pyproject.toml"
    try:
        if project.is_file() and 'name = "roacompare"' in project.read_text():
            top = subprocess.run(
                ["git", "-C", str(root), "rev-parse", "--show-toplevel"], capture_output=True, text=True, timeout=5
            )
            if top.returncode == 0 and Path(top.stdout.strip()).resolve() == root:
                r = subprocess.run(
                    ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
                )
                dirty = subprocess.run(
                    ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                    capture_output=True,
                    text=True,
                    timeout=5,
                )
                out["git_commit"] = r.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
                out["source"] = f"checkout {root}"
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def _cpuinfo() -> tuple[str, set[str]]:
    """The CPU's model name and feature flags (Linux's /proc/cpuinfo, :func:`_parse_cpuinfo`;
    elsewhere the platform's processor name and no flags)."""
    try:
        model, flags = _parse_cpuinfo(Path("/proc/cpuinfo").read_text())
    except OSError:
        model, flags = "", set()
    return model or platform.processor() or platform.machine(), flags


def _parse_cpuinfo(text: str) -> tuple[str, set[str]]:
    """The first processor's model name, with its x86 family and model numbers where
    /proc/cpuinfo gives them ("AMD EPYC (family 25, model 1)": a virtual machine's
    generic name is the same for CPU generations whose speed and rounding differ), and
    its feature flags."""
    info = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep:
            continue
        if key == "processor" and info:
            break  # the first processor's block only
        info.setdefault(key, value.strip())
    model = info.get("model name", "")
    family, number = info.get("cpu family", ""), info.get("model", "")
    if model and family.isdigit() and number.isdigit():
        model = f"{model} (family {family}, model {number})"
    return model, set(info.get("flags", "").split())


def _widest(flags) -> str:
    """The widest x86 vector extension among the CPU's ``flags`` ("avx512f", "avx2",
    "sse4_2"), or "" where unknown: numpy's and BLAS's kernels, and with them a result's
    last bits and most timings, depend on it."""
    return next((f for f in ("avx512f", "avx2", "sse4_2") if f in flags), "")


def machine_description() -> str:
    """One line naming the machine a figure was measured on: CPU model, CPU count and
    vector extension (e.g. "AMD EPYC (family 25, model 1), 2 CPUs, avx2")."""
    model, flags = _cpuinfo()
    simd = _widest(flags)
    return f"{model}, {os.cpu_count()} CPUs" + (f", {simd}" if simd else "")


def write_report(out: Path, specs, estimators, command: str, started, ended, computed, skipped) -> Path:
    """Write ``out/report.csv`` (section, key, value); returns its path."""
    out = Path(out)
    rows = []

    def add(section, key, value):
        rows.append(dict(section=section, key=key, value=value))

    for pkg in (
        "roacompare",
        "numpy",
        "scipy",
        "pandas",
        "cvxpy",
        "clarabel",
        "scs",
        "torch",
        "matplotlib",
        "distributed",
        "control",
        "tqdm",
    ):
        try:
            add("version", pkg, metadata.version(pkg))
        except metadata.PackageNotFoundError:
            pass
    add("version", "code_version", code_version())
    add("version", "python", sys.version.split()[0])
    add("machine", "platform", platform.platform())
    model, flags = _cpuinfo()
    add("machine", "cpu", model)
    add("machine", "cpu_count", os.cpu_count())
    add("machine", "simd", _widest(flags))
    prov = code_provenance()
    add("run", "git_commit", prov["git_commit"])
    add("run", "code_source", prov["source"])
    add("run", "command", command)
    add("run", "start", started)
    add("run", "end", ended)
    add("run", "cells_computed", computed)
    add("run", "cells_from_disk", skipped)
    for name, spec in specs.items():
        add("spec", name, f"{spec['spec_hash']} ({spec['source']})")
        add("estimators", name, " ".join(estimators.get(name, [])))
    runs = pd.read_csv(out / "runs.csv")
    add("run", "profile", runs["profile"].iloc[0] if len(runs) else "")
    for _, r in runs.iterrows():
        add("cell", r["cell_id"], f"seed={r['seed']} status={r['status']} wall_time_s={r['wall_time_s']:.3f}")
    path = out / "report.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path


# ----------------------------------------------------------------------------- for a person
def _num(v, digits=1):
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "-"
    return "-" if not np.isfinite(v) else f"{v:.{digits}f}"


def _per_estimator(tables: dict, stem: str, specs: dict) -> dict[str, pd.DataFrame]:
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


def _triple(row, obj):
    return "/".join(_num(row.get(f"{q}_{obj}")) for q in ("pct_cost", "pct_roa", "pct_true_roa"))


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
    estimator's own ROA (report grid) and of the simulated reference ROA w.r.t. K_LQR.
    Estimators whose table has no successful row (every run failed) are left out of it
    and listed in an entry "<title>: no successful rows", with their first failure
    message where ``runs`` (the rows of runs.csv) is given.
    """
    out = []
    for name, spec in specs.items():
        kind = KINDS[spec["kind"]]
        stem = kind.output(spec)
        per = _per_estimator(tables, stem, specs)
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
                        )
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
                            f"{_num(hit['count'].iloc[0], 0)}/{_num(hit['count_true'].iloc[0], 0)}" if len(hit) else "-"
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


# ----------------------------------------------------------------------------- the paper's claims
HOLDS, FAILS, CANNOT = "holds", "does not hold", "cannot hold for this model"


def _pendulum_facts():
    """The arithmetic behind the claims that cannot hold for pendulum_a (from its own
    parameters, so it follows the model)."""
    s = benchmark("pendulum_a")
    p = s.params
    m, g, l, u_max = p["mass"], p["gravity"], p["length"], p["u_max"]
    torque = m * g * l * np.sin(5 * np.pi / 12)
    k1_max = float(s.gain_range[1][0, 0])
    # upright linearization in normalized coordinates: u_max K1 / pi must exceed m g l
    per_kg = np.pi * g * l / u_max
    return dict(
        torque=torque,
        u_max=u_max,
        m=m,
        g=g,
        l=l,
        per_kg=per_kg,
        k1_max=k1_max,
        m_limit=k1_max / per_kg,
        theta_limit=float(np.degrees(np.arcsin(min(u_max / (m * g * l), 1.0)))),
    )


def _find(specs, tables, pred):
    for spec in specs.values():
        if pred(spec):
            kind = KINDS[spec["kind"]]
            stem = kind.output(spec)
            return spec, (
                _per_estimator(tables, stem, specs) if spec["kind"] != "trajectories" else tables.get(f"{stem}.csv")
            )
    return None, None


def claims_table(tables: dict[str, pd.DataFrame], specs: dict[str, dict]) -> pd.DataFrame:
    """The paper's claims, per estimator: "holds", "does not hold" or "cannot hold for
    this model", with the measured numbers and a one-line reason (Tables 1-2, Figs. 1-3,
    and the neural certificate against the LQR quadratic)."""
    rows = []

    def add(claim, est, verdict, numbers, reason):
        rows.append(dict(claim=claim, estimator=est, verdict=verdict, measured=numbers, reason=reason))

    synth = KINDS["synthesis"]
    facts = _pendulum_facts()
    _, t1 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "policies")
    for est, d in (t1 or {}).items():
        if "policy" not in d:  # no columns: a table written before 0.2 without rows
            continue
        r = d.set_index("policy")
        if not {"K_O", "K_max"} <= set(r.index):
            continue
        co, cm = r.loc["K_O", "pct_cost"], r.loc["K_max", "pct_cost"]
        ro, rm = r.loc["K_O", "pct_roa"], r.loc["K_max", "pct_roa"]
        close = abs(ro - rm) <= 0.25 * max(abs(rm), 1.0)
        ok = co < cm and close
        add(
            "(a) K_O's ROA close to K_max's at a lower LQR cost",
            est,
            HOLDS if ok else FAILS,
            f"dJ K_O {co:.1f} % vs K_max {cm:.1f} %; dR K_O {ro:.1f} % vs K_max {rm:.1f} %",
            "close: within 25 % of K_max's increase"
            + (
                ""
                if ok
                else "; " + ("K_O does not cost less than K_max" if co >= cm else "K_O's ROA is not close to K_max's")
            ),
        )
    _, t2 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "benchmarks")
    for est, d in (t2 or {}).items():
        if d["particles"].nunique() < 2:
            continue
        grows, parts = [], []
        for b, dd in d.groupby("benchmark", sort=False):
            dd = dd.sort_values("particles")
            lo, hi = dd.iloc[0], dd.iloc[-1]
            grows.append(hi["pct_roa_K_max"] >= lo["pct_roa_K_max"])
            parts.append(f"{b} {lo['pct_roa_K_max']:.1f}->{hi['pct_roa_K_max']:.1f} %")
        add(
            "(b) ROA grows with swarm size",
            est,
            HOLDS if all(grows) else FAILS,
            "dR K_max, smallest -> largest swarm: " + "; ".join(parts),
            f"on {sum(grows)} of {len(grows)} benchmarks; the PSO starts from K_LQR and keeps its best, so a larger "
            f"swarm can only help through more evaluations",
        )
    s2, f2 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "sweep")
    for est, d in (f2 or {}).items():
        if "value" not in d:  # no columns: a table written before 0.2 without rows
            continue
        d = d.sort_values("value")
        if len(d) < 2 or d["parameter"].iloc[0] != "mass":
            continue
        counts = d["count"].to_numpy(float)
        falls = bool(np.all(np.diff(counts) <= 0))
        heavy = d[d["value"] >= facts["m_limit"]]
        reason = (
            f"stabilizing the linearization needs K1 > {facts['per_kg']:.1f} m, so no gain of the range "
            f"(K1 <= {facts['k1_max']:g}) stabilizes a mass above {facts['m_limit']:.3f} kg: its ROA is 0, "
            f"not the paper's ~16000 points"
        )
        add(
            "(c) ROA falls as the pendulum's mass grows",
            est,
            HOLDS if falls else FAILS,
            "count: " + ", ".join(f"{v:g} kg {c:.0f}" for v, c in zip(d["value"], counts)),
            reason,
        )
        if len(heavy):
            add(
                "(c') the paper's nonzero ROA at the heaviest masses",
                est,
                CANNOT,
                ", ".join(
                    f"{v:g} kg: {int(n)} of {int(t)} runs stabilized"
                    for v, n, t in zip(heavy["value"], heavy["n_stabilized"], heavy["n_runs"])
                ),
                reason,
            )
    _, f3 = _find(specs, tables, lambda s: s["kind"] == "grid_sweep")
    for est, d in (f3 or {}).items():
        d = d[d["status"] != Status.FAILED]  # a failed estimate has no count to compare
        parts, grows, slower, flat = [], [], [], []
        for b, dd in d.groupby("benchmark", sort=False):
            dd = dd.sort_values("points_per_dim")
            if len(dd) < 2:
                continue
            lo, hi = dd.iloc[0], dd.iloc[-1]
            grows.append(hi["count"] >= lo["count"])
            slower.append(hi["estimate_time_s"] >= lo["estimate_time_s"])
            flat.append(abs(hi["fraction"] - lo["fraction"]) <= 0.05 * max(lo["fraction"], 1e-9) + 0.005)
            parts.append(
                f"{b}: count {lo['count']:.0f}->{hi['count']:.0f}, fraction {lo['fraction']:.3f}->"
                f"{hi['fraction']:.3f}, time {lo['estimate_time_s']:.2f}->{hi['estimate_time_s']:.2f} s"
            )
        if grows:
            add(
                "(d) a finer grid gives a larger ROA and takes longer",
                est,
                HOLDS if all(grows) and all(slower) else FAILS,
                "; ".join(parts),
                "the count grows by construction (more grid points in the same set); the meaningful number, the "
                f"fraction of the domain, {'stays' if all(flat) else 'does not stay'} within 5 % ({sum(flat)} of "
                f"{len(flat)} benchmarks)",
            )
    s1, f1 = _find(specs, tables, lambda s: s["kind"] == "trajectories")
    if f1 is not None and len(f1):
        for est, d in f1[f1["benchmark"] == "pendulum_a"].groupby("estimator"):
            last = d.sort_values("step").groupby(["controller", "initial"]).last()
            recovered = {k: bool(np.hypot(r["x0"], r["x1"]) < 0.02) for k, r in last.iterrows()}
            at = {c: recovered.get((c, "5pi/12")) for c in ("K_LQR", "K_O", "K_max")}
            add(
                "(e) K_LQR fails from 5pi/12 while K_O and K_max succeed",
                est,
                CANNOT if not (at["K_O"] or at["K_max"]) else (HOLDS if not at["K_LQR"] else FAILS),
                "from 5pi/12: "
                + ", ".join(f"{c} {'recovers' if v else 'falls'}" for c, v in at.items() if v is not None),
                f"gravity torque m g l sin(5pi/12) = {facts['torque']:.4f} N m exceeds "
                f"u_max = {facts['u_max']:.4f} N m, "
                f"so from rest at 5pi/12 no gain recovers",
            )
            extra = [lab for lab in dict.fromkeys(d["initial"]) if lab not in ("pi/6", "5pi/12", "pi/2")]
            for lab in extra:
                v = {c: recovered.get((c, lab)) for c in ("K_LQR", "K_O", "K_max")}
                ok = (v["K_O"] or v["K_max"]) and not v["K_LQR"]
                add(
                    f"(e') the same claim from {lab}, the largest theta0 some gain of the range recovers from",
                    est,
                    HOLDS if ok else FAILS,
                    ", ".join(f"{c} {'recovers' if x else 'falls'}" for c, x in v.items() if x is not None),
                    f"below {facts['theta_limit']:.2f} deg the torque limit exceeds gravity from rest",
                )
    rank = next((v for k, v in tables.items() if k.endswith("_ranking.csv")), None)
    if rank is not None and len(rank):
        cov = rank.set_index(["benchmark", "estimator_mode"])["coverage_median"]
        parts, more = [], []
        for b in dict.fromkeys(rank["benchmark"]):
            n = next((cov[(b, m)] for m in ("neural[grid]", "neural") if (b, m) in cov), None)
            q = next((cov[(b, m)] for m in ("quadratic[grid]", "quadratic") if (b, m) in cov), None)
            if n is None or q is None or not (np.isfinite(n) and np.isfinite(q)):
                continue
            more.append(n >= 1.5 * q)
            parts.append(f"{b} {n:.2f} vs {q:.2f}")
        if more:
            add(
                "(f) the neural certificate covers far more of the true ROA than the LQR quadratic",
                "neural",
                HOLDS if all(more) else FAILS,
                "median coverage neural vs quadratic (grid mode): " + "; ".join(parts),
                f"far more: at least 1.5x; on {sum(more)} of {len(more)} benchmarks",
            )
    return pd.DataFrame(rows, columns=["claim", "estimator", "verdict", "measured", "reason"])


# ----------------------------------------------------------------------------- from Python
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
    earlier_tables = _listed_tables(out, [n for n in runner.manifest["files"] if n not in mine])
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
            from .plots import make_plots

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


def read_table(path: Path) -> pd.DataFrame:
    """A table written by :func:`write_tables` (a table without rows keeps its columns;
    one written before 0.2 without rows is an empty file: an empty DataFrame)."""
    try:
        return pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame()


def _listed_tables(out: Path, names) -> dict[str, pd.DataFrame]:
    """The tables among ``names`` (files a manifest lists) that exist in ``out``, read back
    with their gain columns (not runs.csv or report.csv)."""
    return {
        n: with_gain_columns(read_table(out / n))
        for n in names
        if n.endswith(".csv") and n not in ("runs.csv", "report.csv") and (out / n).exists()
    }


def load_results(out="results") -> dict[str, pd.DataFrame]:
    """Read a results directory written by roacompare back into the objects
    :func:`run_experiment` returns (tables by name and ``"runs"``)."""
    out = Path(out)
    manifest = out / "manifest.json"
    if not manifest.exists():
        raise FileNotFoundError(f"{out} is not a results directory of roacompare (no manifest.json)")
    tables = _listed_tables(out, json.loads(manifest.read_text()).get("files", []))
    return _frames(tables, pd.read_csv(out / "runs.csv"))
