"""``python -m roacompare.tables``: the paper's tables and figures as CSV, for every estimator.

Runs the experiment specs (``experiments/*.toml``) on a profile, appending one row per
finished run to ``<out>/runs.csv`` (resumable), then pivots the rows into

* ``table1_<estimator>.csv``, ``table2_<estimator>.csv`` (the paper's Tables 1 and 2),
* ``fig1_trajectories.csv``, ``fig2_mass_<estimator>.csv``, ``fig3_grid_<estimator>.csv``,
* ``report.csv``: the reproducibility report (section, key, value).

Tables only pivot runs.csv: rerunning with the same options recomputes nothing.
"""

from __future__ import annotations

import argparse
import datetime as _dt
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

from . import ClosedLoop, benchmark, lqr_gain
from .registry import available_estimators, estimator_class, missing_modules
from .runner import (PROFILES, Runner, RunnerError, SpecError, available_experiments, code_version, expand,
                     expand_evaluations, load_spec)

__all__ = ["main", "write_tables"]


def _resolve_estimators(specs, requested, profile):
    installed = available_estimators(installed_only=True)
    if requested:
        for name in requested:
            estimator_class(name)  # unknown names raise with the list
            if name not in installed:
                raise RunnerError(f"estimator {name!r} is registered but needs modules "
                                  f"{missing_modules(estimator_class(name))}")
        return {s["name"]: list(requested) for s in specs}
    out = {}
    for s in specs:
        allowed = s.get("estimators")
        out[s["name"]] = [e for e in (allowed if allowed is not None else installed) if e in installed]
    return out


def _dependencies(names):
    """Add the experiments whose gains a requested one uses (fig1 uses table1's)."""
    names = list(dict.fromkeys(names))
    for n in list(names):
        raw = load_spec(n, "paper")
        dep = raw.get("gains_from")
        if dep and dep not in names:
            names.insert(names.index(n), dep)
    return names


# ----------------------------------------------------------------------------- pivots
def _ok(df):
    return df[df["status"].isin(["ok", "inaccurate"])]


def _table1(df):
    rows = []
    for obj in ("K_max", "K_O"):
        every = df[df["objective"] == obj]
        d = _ok(every)
        if d.empty:
            continue
        rows.append(dict(policy=obj, n_runs=len(d), n_failed=len(every) - len(d),
                         pct_cost=d["pct_cost"].mean(), pct_cost_std=d["pct_cost"].std(ddof=0),
                         pct_roa=d["pct_roa"].mean(), pct_roa_std=d["pct_roa"].std(ddof=0),
                         J_mean=d["J"].mean(), J_lqr=d["J_lqr"].iloc[0], count_mean=d["count"].mean(),
                         count_lqr=d["count_lqr"].iloc[0], n_points=d["n_points"].iloc[0],
                         time_median_s=d["wall_time_s"].median()))
    return pd.DataFrame(rows)


def _gain_range(name):
    lo, hi = benchmark(name).gain_range
    return " x ".join(f"[{a:g},{b:g}]" for a, b in zip(lo.ravel(), hi.ravel()))


def _table2(df):
    rows = []
    for (b, p), d in df.groupby(["benchmark", "particles"], sort=False):
        row = dict(benchmark=b, gain_range=_gain_range(b), particles=int(p))
        for obj in ("K_O", "K_max"):
            o = d[d["objective"] == obj]
            row[f"pct_cost_{obj}"] = o["pct_cost"].mean() if len(o) else np.nan
            row[f"pct_roa_{obj}"] = o["pct_roa"].mean() if len(o) else np.nan
            row[f"pct_cost_{obj}_std"] = o["pct_cost"].std(ddof=0) if len(o) else np.nan
            row[f"pct_roa_{obj}_std"] = o["pct_roa"].std(ddof=0) if len(o) else np.nan
            row[f"n_runs_{obj}"] = len(o)
        row.update(time_min_s=d["wall_time_s"].min(), time_median_s=d["wall_time_s"].median(),
                   time_max_s=d["wall_time_s"].max(), n_runs=int(min(row["n_runs_K_O"], row["n_runs_K_max"])),
                   n_points=int(d["n_points"].iloc[0]))
        rows.append(row)
    cols = ["benchmark", "gain_range", "particles", "pct_cost_K_O", "pct_cost_K_max", "pct_roa_K_O",
            "pct_roa_K_max", "time_min_s", "time_median_s", "time_max_s", "n_runs", "pct_cost_K_O_std",
            "pct_cost_K_max_std", "pct_roa_K_O_std", "pct_roa_K_max_std", "n_runs_K_O", "n_runs_K_max", "n_points"]
    return pd.DataFrame(rows, columns=cols)


def _fig2(df):
    # Every run counts: a sweep value where no stabilizing gain was found in the gain
    # range (a heavy pendulum at the fixed torque limit) has ROA 0, not a missing point.
    rows = []
    for v, d in df.groupby("sweep_value"):
        ok = _ok(d)
        count = np.where(d["status"].isin(["ok", "inaccurate"]), d["count"], 0)
        rows.append(dict(parameter=d["sweep_parameter"].iloc[0], value=float(v), n_runs=len(d), n_stabilized=len(ok),
                         count=count.mean(), count_std=count.std(), fraction=count.mean() / d["n_points"].iloc[0],
                         count_lqr=d["count_lqr"].iloc[0], pct_roa=ok["pct_roa"].mean() if len(ok) else np.nan,
                         pct_cost=ok["pct_cost"].mean() if len(ok) else np.nan,
                         K_first_run=d.sort_values("run")["K"].iloc[0], n_points=int(d["n_points"].iloc[0])))
    return pd.DataFrame(rows)


def _fig3(df):
    cols = ["benchmark", "points_per_dim", "n_points", "count", "fraction", "status", "estimate_time_s"]
    return df[cols].sort_values(["benchmark", "points_per_dim"]).reset_index(drop=True)


def _fig1(spec, table1_rows):
    out = []
    for est, d in table1_rows.groupby("estimator"):
        b = spec["benchmarks"][0]
        system = benchmark(b)
        gains = {"K_LQR": lqr_gain(system)}
        for obj in ("K_O", "K_max"):
            o = _ok(d[d["objective"] == obj]).sort_values(["particles", "run"])
            if len(o):
                gains[obj] = np.array(json.loads(o["K"].iloc[0]))
        x0 = np.array(spec["initial_states"], float)
        for ctrl, K in gains.items():
            cl = ClosedLoop(system, K)
            traj = cl.simulate(x0, spec["steps"])
            for r in range(0, spec["steps"] + 1, spec["every"]):
                u = cl.control(traj[r])
                for i, label in enumerate(spec["labels"]):
                    row = dict(estimator=est, controller=ctrl, K=json.dumps(np.round(K, 6).ravel().tolist()),
                               initial=label, step=r, t=r * system.tau)
                    for j, name in enumerate(system.state_names):
                        row[f"x{j}"] = traj[r, i, j]
                    row["u"] = u[i, 0]
                    out.append(row)
    return pd.DataFrame(out)


def _label(df):
    """Estimator label with its certifier mode when it has one: quadratic[lipschitz]."""
    def one(r):
        p = json.loads(r["estimator_params"]) if isinstance(r["estimator_params"], str) and r["estimator_params"] else {}
        return f"{r['estimator']}[{p['certifier']}]" if "certifier" in p else r["estimator"]

    return df.apply(one, axis=1) if len(df) else pd.Series([], dtype=str)


def _comparison(rows):
    from .compare import ranking_agreement

    ev = rows[rows["kind"] == "evaluation"].copy()
    syn = rows[rows["kind"] == "synthesis"].copy()
    out = {}
    if len(ev):
        ev["label"] = _label(ev)
        cols = ["benchmark", "label", "estimator", "gain_id", "gain_source", "status", "certified", "count",
                "count_sampling", "undecided", "tightness", "coverage", "outside", "fraction", "J", "n_points",
                "estimate_time_s"]
        out["comparison_tightness.csv"] = ev[cols].rename(columns={"label": "estimator_mode"}).reset_index(drop=True)
        rank = []
        # A gain whose reference simulation leaves more than 1 % of the grid undecided
        # (slow closed loops) has no trustworthy "true" size: left out of the summary.
        ev["decided"] = ev["undecided"].fillna(0) <= 0.01 * ev["n_points"]
        for (b, lab), d in ev.groupby(["benchmark", "label"], sort=False):
            n_undecided_gains = int((~d["decided"]).sum())
            ok = d[d["status"].isin(["ok", "inaccurate", "unstable"]) & d["decided"]]
            r = ranking_agreement(ok["count"].to_numpy(float), ok["count_sampling"].to_numpy(float))
            cert = ok[ok["certified"] == True]  # noqa: E712
            rank.append(dict(benchmark=b, estimator_mode=lab, **r, n_gains_undecided=n_undecided_gains,
                             tightness_median=ok["tightness"].median(), tightness_max=ok["tightness"].max(),
                             coverage_median=ok["coverage"].median(),
                             max_outside=ok["outside"].max() if len(ok) else np.nan,
                             n_certified=len(cert), estimate_time_median_s=ok["estimate_time_s"].median()))
        out["comparison_ranking.csv"] = pd.DataFrame(rank)
        cross = []
        synth = ev[ev["gain_source"].str.contains(r"\[", regex=True)]
        for _, r in synth.iterrows():
            obj, by = r["gain_source"].split("[", 1)
            by = by.rstrip("]")
            base_rows = ev[(ev["benchmark"] == r["benchmark"]) & (ev["gain_id"] == "K_LQR") & (ev["label"] == r["label"])]
            c0 = base_rows["count"].iloc[0] if len(base_rows) else np.nan
            s = syn[(syn["benchmark"] == r["benchmark"]) & (syn["estimator"] == by) & (syn["objective"] == obj)]
            cross.append(dict(benchmark=r["benchmark"], objective=obj, synthesized_by=by, scored_by=r["label"],
                              count=r["count"], count_K_LQR=c0,
                              pct_roa_vs_K_LQR=100.0 * (r["count"] / c0 - 1.0) if c0 else np.nan,
                              count_sampling=r["count_sampling"], J=r["J"], status=r["status"],
                              synthesis_time_s=s["wall_time_s"].iloc[0] if len(s) else np.nan))
        out["comparison_cross.csv"] = pd.DataFrame(cross)
        aud = ev[ev["certified"] == True]  # noqa: E712
        out["audit.csv"] = aud[["benchmark", "label", "gain_id", "count", "audit_n", "audit_failed",
                                "audit_left_domain", "audit_left_set", "audit_undecided", "audit_worst"]].rename(
            columns={"label": "estimator_mode", "audit_n": "n_sampled", "audit_failed": "n_failed",
                     "audit_left_domain": "n_left_domain", "audit_left_set": "n_left_set",
                     "audit_undecided": "n_undecided", "audit_worst": "failing_state"}).reset_index(drop=True)
    from .compare import pareto_front

    for est, d in syn.groupby("estimator"):
        pts = []
        for _, r in d.iterrows():
            if isinstance(r["front"], str) and r["front"]:
                for p in json.loads(r["front"]):
                    pts.append(dict(benchmark=r["benchmark"], J=p[0], count=p[1], K=json.dumps(p[2:])))
        rows_out = []
        P = pd.DataFrame(pts)
        for b, dd in (P.groupby("benchmark", sort=False) if len(P) else []):
            idx = pareto_front(dd["J"].to_numpy(), dd["count"].to_numpy())
            for i in idx:
                rows_out.append(dict(benchmark=b, source="visited", w1=np.nan, w2=np.nan, J=dd["J"].iloc[i],
                                     count=int(dd["count"].iloc[i]), K=dd["K"].iloc[i]))
        for _, r in _ok(d).iterrows():
            rows_out.append(dict(benchmark=r["benchmark"], source="weights", w1=r["w1"], w2=r["w2"], J=r["J"],
                                 count=int(r["count"]), K=r["K"]))
        out[f"pareto_{est}.csv"] = pd.DataFrame(rows_out, columns=["benchmark", "source", "w1", "w2", "J", "count", "K"])
    return out


def write_tables(out: Path, specs: dict[str, dict]) -> list[Path]:
    """Pivot ``out/runs.csv`` into the table and figure CSVs; returns the paths written."""
    runs = pd.read_csv(out / "runs.csv")
    written = []

    def save(df, name):
        path = out / name
        df.to_csv(path, index=False)
        written.append(path)

    for name, spec in specs.items():
        rows = runs[(runs["experiment"] == name) & (runs["spec_hash"] == spec["spec_hash"])]
        if spec["kind"] == "trajectories":
            src = specs.get(spec["gains_from"])
            if src is None:
                continue
            dep = runs[(runs["experiment"] == spec["gains_from"]) & (runs["spec_hash"] == src["spec_hash"])]
            save(_fig1(spec, dep), "fig1_trajectories.csv")
            continue
        if spec["kind"] == "comparison":
            for fname, df in _comparison(rows).items():
                save(df, fname)
            continue
        for est, d in rows.groupby("estimator"):
            ok = _ok(d)
            if name == "table1":
                save(_table1(d), f"table1_{est}.csv")
            elif name == "table2":
                save(_table2(ok), f"table2_{est}.csv")
            elif name == "fig2":
                save(_fig2(d[d["status"] != "failed"]), f"fig2_mass_{est}.csv")
            elif name == "fig3":
                save(_fig3(d), f"fig3_grid_{est}.csv")
            elif spec["kind"] == "synthesis":
                save(_table2(ok), f"{name}_{est}.csv")
    return written


# ----------------------------------------------------------------------------- report
def _git_commit():
    try:
        root = Path(__file__).resolve().parents[1]
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def _cpu():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def write_report(out: Path, specs, estimators, args, started, ended, computed, skipped) -> Path:
    rows = []

    def add(section, key, value):
        rows.append(dict(section=section, key=key, value=value))

    for pkg in ("roacompare", "numpy", "scipy", "pandas", "cvxpy", "clarabel", "scs", "torch", "matplotlib",
                "distributed"):
        try:
            add("version", pkg, metadata.version(pkg))
        except metadata.PackageNotFoundError:
            pass
    add("version", "code_version", code_version())
    add("version", "python", sys.version.split()[0])
    add("machine", "platform", platform.platform())
    add("machine", "cpu", _cpu())
    add("machine", "cpu_count", os.cpu_count())
    add("run", "git_commit", _git_commit())
    add("run", "command", " ".join(["python -m roacompare.tables"] + list(args)))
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


# ----------------------------------------------------------------------------- CLI
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.tables", description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", action="append", metavar="NAME",
                        help=f"experiment(s) to run (repeatable); default: all of {available_experiments()}")
    parser.add_argument("--estimator", action="append", metavar="NAME",
                        help="estimator(s) (repeatable); default: the installed ones each profile lists")
    parser.add_argument("--profile", default="quick", help=f"one of {', '.join(PROFILES)} (default quick)")
    parser.add_argument("--out", default="results", help="output directory (default results/)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel workers (processes or dask)")
    parser.add_argument("--executor", default=None, choices=["inprocess", "processes", "dask"],
                        help="default: inprocess, or processes when --jobs > 1")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a local cluster)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fresh", action="store_true", help="discard results already in --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--plots", action="store_true", help="also write the figures (PNG; needs matplotlib)")
    args = parser.parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    executor = args.executor or ("processes" if args.jobs > 1 else "inprocess")
    if args.scheduler and executor != "dask":
        parser.error("--scheduler needs --executor dask")
    started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    try:
        names = _dependencies(args.experiment or available_experiments())
        specs = {n: load_spec(n, args.profile) for n in names}
        estimators = _resolve_estimators(list(specs.values()), args.estimator, args.profile)
        runner = Runner(args.out, profile=args.profile, seed=args.seed, fresh=args.fresh)
        cells = []
        for spec in specs.values():
            runner.register(spec)
            cells += expand(spec, estimators[spec["name"]], args.seed)
        t0 = time.perf_counter()
        try:
            computed, skipped = runner.run(cells, executor=executor, jobs=args.jobs, scheduler=args.scheduler,
                                           progress=not args.quiet)
            # Comparisons score the gains that stage 1 synthesized: their cells exist only now.
            stage2 = []
            done_rows = list(runner.done_rows())
            for spec in specs.values():
                if spec["kind"] == "comparison":
                    stage2 += expand_evaluations(spec, estimators[spec["name"]], args.seed, done_rows)
            if stage2:
                c2, s2 = runner.run(stage2, executor=executor, jobs=args.jobs, scheduler=args.scheduler,
                                    progress=not args.quiet)
                computed, skipped = computed + c2, skipped + s2
        except KeyboardInterrupt:
            done = len(runner.done())
            print(f"\ninterrupted: {done} finished rows kept in {runner.runs_path}; rerun the same command "
                  f"to resume", file=sys.stderr)
            return 130
        out = Path(args.out)
        written = write_tables(out, specs)
        ended = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        written.append(write_report(out, specs, estimators, argv_list, started, ended, computed, skipped))
        if args.plots:
            from .plots import make_plots

            written += make_plots(out)
    except (SpecError, RunnerError, ValueError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    failed = pd.read_csv(out / "runs.csv")
    n_failed = int((failed["status"] == "failed").sum())
    print(f"{computed} cells computed, {skipped} read back from {out / 'runs.csv'} "
          f"in {time.perf_counter() - t0:.1f}s" + (f"; {n_failed} failed (see the message column)" if n_failed else ""))
    for p in written:
        print(f"  {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
