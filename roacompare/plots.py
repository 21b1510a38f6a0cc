"""``python -m roacompare.plots DIR``: the paper's figures and the comparison's, as PNG.

Reads the CSV files that ``python -m roacompare.tables`` wrote in DIR and writes, with
fixed names: ``fig1.png`` (trajectories; ``fig1_<benchmark>_<estimator>.png`` for further
systems and estimators), ``fig2_mass_<estimator>.png``, ``fig3_grid_<estimator>.png``,
``roa_<benchmark>.png`` (the simulated reference ROA of K_LQR and of a synthesized K_O,
with every certified estimator's set outlined; recomputed here, which takes seconds per
estimator), and ``pareto_<estimator>.png``. Needs matplotlib (the ``plots`` extra).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from .estimator import Status
from .grid import StateGrid
from .lqr import lqr_gain
from .reference import reference_roa
from .registry import available_estimators, estimator_class, get_estimator
from .systems import benchmark

__all__ = ["make_plots", "main"]


def _plt():
    try:
        import matplotlib
    except ImportError:
        raise ImportError("figures need matplotlib: pip install 'roacompare[plots]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, written: list) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)


def _grid(ax, xlabel, ylabel, title=None):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, ls="--", alpha=0.5)


def _fig1(out, plt):
    path = out / "fig1_trajectories.csv"
    if not path.exists():
        return []
    df = pd.read_csv(path)
    first_bench = df["benchmark"].iloc[0] if len(df) else None
    written = []
    for (bench, est), d in df.groupby(["benchmark", "estimator"], sort=False):
        system = benchmark(bench)
        labels = list(dict.fromkeys(d["initial"]))
        fig, axes = plt.subplots(1, len(labels), figsize=(4.2 * len(labels), 3.4), squeeze=False)
        for ax, lab in zip(axes[0], labels):
            for ctrl, color in (("K_LQR", "tab:blue"), ("K_O", "tab:red"), ("K_max", "tab:green")):
                c = d[(d["initial"] == lab) & (d["controller"] == ctrl)]
                if len(c):
                    ax.plot(c["t"], c["x0"], color=color, label=ctrl)
            _grid(ax, "time [s]", system.state_names[0], f"from {lab}")
        axes[0][0].legend()
        fig.suptitle(f"{system.name}: trajectories (K_O, K_max synthesized with {est})")
        first_est = sorted(df.loc[df["benchmark"] == bench, "estimator"].unique())[0]
        stem = "fig1" + ("" if bench == first_bench else f"_{bench}") + ("" if est == first_est else f"_{est}")
        _save(plt, fig, out / f"{stem}.png", written)
    return written


def _fig2(out, plt):
    written = []
    for path in sorted(out.glob("fig2_mass_*.csv")):
        est = path.stem[len("fig2_mass_"):]
        d = pd.read_csv(path)
        fig, ax = plt.subplots(figsize=(5, 3.6))
        ax.plot(d["value"], d["count"], "s-", label=f"K_O ({est})")
        ax.plot(d["value"], d["count_lqr"], "o--", label="K_LQR")
        param = d["parameter"].iloc[0] if len(d) else "parameter"
        _grid(ax, param, f"ROA [grid points of {int(d['n_points'].iloc[0])}]", f"ROA vs {param} ({est})")
        ax.legend()
        _save(plt, fig, out / f"fig2_mass_{est}.png", written)
    return written


def _fig3(out, plt):
    written = []
    for path in sorted(out.glob("fig3_grid_*.csv")):
        est = path.stem[len("fig3_grid_"):]
        d = pd.read_csv(path)
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
        for b, dd in d.groupby("benchmark"):
            a1.plot(dd["points_per_dim"], dd["estimate_time_s"], "s-", label=b)
            a2.plot(dd["points_per_dim"], dd["count"], "s-", label=b)
        _grid(a1, "points per dimension", "estimate time [s]")
        _grid(a2, "points per dimension", "ROA [grid points]")
        a1.legend()
        fig.suptitle(f"ROA estimate at K_LQR vs grid resolution ({est})")
        _save(plt, fig, out / f"fig3_grid_{est}.png", written)
    return written


def _synthesized_K_O(runs, bench, certified):
    """The K_O of the largest swarm's first run, preferring a certified estimator's
    (alphabetically first) over an uncertified one's."""
    d = runs[(runs["benchmark"] == bench) & (runs["objective"] == "K_O") & (runs["status"] == Status.OK)
             & (runs["kind"] == "synthesis")]
    if not len(d):
        return None, None
    d = d.assign(_uncertified=~d["estimator"].isin(certified))
    r = d.sort_values(["_uncertified", "estimator", "particles", "run"], ascending=[True, True, False, True]).iloc[0]
    return np.array(json.loads(r["K"]), float), r["estimator"]


def _roa_pictures(out, plt, points=None):
    path = out / "runs.csv"
    if not path.exists():
        return []
    runs = pd.read_csv(path)
    used = [e for e in dict.fromkeys(runs["estimator"].dropna()) if e in available_estimators(installed_only=True)]
    certified = [e for e in used if estimator_class(e).certified]
    written = []
    colors = ["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    for bench in dict.fromkeys(runs["benchmark"].dropna()):
        system = benchmark(bench)
        if system.n_states != 2:
            continue
        grid = StateGrid(system, points or min(system.default_points_per_dim, 151))
        gains = [("K_LQR", lqr_gain(system))]
        K_O, by = _synthesized_K_O(runs, bench, certified)
        if K_O is not None:
            gains.append((f"K_O ({by})", K_O))
        fig, axes = plt.subplots(1, len(gains), figsize=(5.2 * len(gains), 4.4), squeeze=False)
        X = grid.points[:, 0].reshape(grid.shape)
        Y = grid.points[:, 1].reshape(grid.shape)
        for ax, (title, K) in zip(axes[0], gains):
            ref = reference_roa(system, K, grid)
            ax.contourf(X, Y, grid.reshape(ref.inside.astype(float)), levels=[0.5, 1.5], colors=["#9ecae1"])
            handles = [plt.Rectangle((0, 0), 1, 1, color="#9ecae1", label=f"simulated ({ref.fraction:.0%})")]
            for c, name in zip(colors, certified):
                e = get_estimator(name).estimate(system, K, grid)
                if e.count:
                    ax.contour(X, Y, grid.reshape(e.inside.astype(float)), levels=[0.5], colors=[c], linewidths=1.5)
                handles.append(plt.Line2D([], [], color=c, label=f"{name} ({e.fraction:.0%})"))
            ax.set_xlabel(system.state_names[0])
            ax.set_ylabel(system.state_names[1])
            ax.set_title(f"{bench}: {title}")
            ax.legend(handles=handles, loc="upper right", fontsize=8)
        _save(plt, fig, out / f"roa_{bench}.png", written)
    return written


def _pareto(out, plt):
    written = []
    for path in sorted(out.glob("pareto_*.csv")):
        est = path.stem[len("pareto_"):]
        d = pd.read_csv(path)
        if not len(d):
            continue
        benches = list(dict.fromkeys(d["benchmark"]))
        fig, axes = plt.subplots(1, len(benches), figsize=(4.2 * len(benches), 3.6), squeeze=False)
        for ax, b in zip(axes[0], benches):
            v = d[(d["benchmark"] == b) & (d["source"] == "visited")].sort_values("J")
            w = d[(d["benchmark"] == b) & (d["source"] == "weights")]
            ax.step(v["J"], v["count"], where="post", label="front of visited gains")
            ax.plot(w["J"], w["count"], "o", label="weight sweep")
            _grid(ax, "LQR cost J(K) = lambda_max(P)", "ROA [grid points]", b)
        axes[0][0].legend(fontsize=8)
        fig.suptitle(f"Pareto front of (J, ROA) with {est}")
        _save(plt, fig, out / f"pareto_{est}.png", written)
    return written


def make_plots(out, *, points: int | None = None) -> list[Path]:
    """Write every figure for the results in ``out``; returns the paths written."""
    out = Path(out)
    if not out.is_dir():
        raise FileNotFoundError(f"no results directory {out}")
    plt = _plt()
    written = []
    for fn in (_fig1, _fig2, _fig3, _pareto):
        written += fn(out, plt)
    written += _roa_pictures(out, plt, points)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.plots", description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default="results", help="results directory (default results/)")
    parser.add_argument("--points", type=int, default=None, help="grid points per axis of the ROA pictures")
    args = parser.parse_args(argv)
    try:
        for p in make_plots(args.out, points=args.points):
            print(f"  {p}")
    except (FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
