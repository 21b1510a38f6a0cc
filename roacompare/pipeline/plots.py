"""``python -m roacompare.pipeline.plots DIR``: the paper's figures and the comparison's, as PNG.

Reads the CSV files that ``python -m roacompare.tables`` wrote in DIR and writes, with
fixed names: ``fig1_<estimator>.png`` (trajectories of the gains synthesized with it;
``fig1_<benchmark>_<estimator>.png`` for a system other than the paper's pendulum_a),
``fig2_mass_<estimator>.png``, ``fig3_grid_<estimator>.png``,
``roa_<benchmark>.png`` (the simulated reference ROA of K_LQR and of a synthesized K_O,
with every certified estimator's set outlined; recomputed here, which takes seconds per
estimator), and ``pareto_<estimator>.png``. Needs matplotlib (the ``plots`` extra).

The figures are built with matplotlib's object-oriented API (``matplotlib.figure.Figure``,
no pyplot state and no backend switch, so a notebook's backend is left alone). Each
``plot_*`` function draws into the Axes it is given (or a new Figure) and returns the
Figure, for use from Python.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from ..estimator import Status
from ..grid import StateGrid
from ..lqr import lqr_gain
from ..reference import reference_roa
from ..registry import available_estimators, estimator_class, get_estimator, get_system
from .executors import process_pool
from .outputs import read_table


def _mpl():
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("figures need matplotlib: pip install 'roacompare[plots]'") from None
    return Figure


def _axes(ax, n=1, figsize=(5, 3.6)):
    """The Figure and n Axes to draw into: the given Axes (a sequence of n, or one), or a
    new Figure's."""
    if ax is None:
        fig = _mpl()(figsize=figsize)
        return fig, list(np.atleast_1d(fig.subplots(1, n, squeeze=False)[0]))
    axes = list(np.atleast_1d(ax))
    if len(axes) != n:
        raise ValueError(f"this figure needs {n} Axes, got {len(axes)}")
    return axes[0].figure, axes


def _save(fig, path: Path, written: list) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    written.append(path)


def _grid(ax, xlabel, ylabel, title=None):
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, ls="--", alpha=0.5)


def plot_trajectories(d: pd.DataFrame, system, ax=None):
    """Fig. 1: the first state against time under K_LQR, K_O and K_max, one panel per
    initial state (rows of ``fig1_trajectories.csv`` of one system and estimator)."""
    labels = list(dict.fromkeys(d["initial"]))
    fig, axes = _axes(ax, len(labels), (4.2 * len(labels), 3.4))
    for a, lab in zip(axes, labels):
        for ctrl, color in (("K_LQR", "tab:blue"), ("K_O", "tab:red"), ("K_max", "tab:green")):
            c = d[(d["initial"] == lab) & (d["controller"] == ctrl)]
            if len(c):
                a.plot(c["t"], c["x0"], color=color, label=ctrl)
        _grid(a, "time [s]", system.state_names[0], f"from {lab}")
    axes[0].legend()
    return fig


def plot_sweep(d: pd.DataFrame, estimator: str, ax=None):
    """Fig. 2: ROA of K_O (own, with error bars over runs where there is more than one,
    and the simulated reference's) and of K_LQR against the swept parameter."""
    fig, (a,) = _axes(ax)
    multi = "n_runs" in d and (d["n_runs"] > 1).any()
    a.errorbar(
        d["value"], d["count"], yerr=d["count_std"] if multi else None, fmt="s-", capsize=3, label=f"K_O ({estimator})"
    )
    a.plot(d["value"], d["count_lqr"], "o--", label="K_LQR")
    if "count_true" in d and d["count_true"].notna().any():
        a.plot(d["value"], d["count_true"], "^:", label="K_O, simulated ROA")
    param = d["parameter"].iloc[0] if len(d) else "parameter"
    _grid(a, param, f"ROA [grid points of {int(d['n_points'].iloc[0])}]", f"ROA vs {param} ({estimator})")
    a.legend()
    return fig


def plot_grid_sweep(d: pd.DataFrame, estimator: str, ax=None):
    """Fig. 3: estimate time and ROA at K_LQR against points per dimension."""
    fig, (a1, a2) = _axes(ax, 2, (9, 3.6))
    for b, dd in d.groupby("benchmark"):
        a1.plot(dd["points_per_dim"], dd["estimate_time_s"], "s-", label=b)
        a2.plot(dd["points_per_dim"], dd["count"], "s-", label=b)
    _grid(a1, "points per dimension", "estimate time [s]")
    _grid(a2, "points per dimension", "ROA [grid points]")
    a1.legend()
    fig.suptitle(f"ROA estimate at K_LQR vs grid resolution ({estimator})")
    return fig


def roa_sets(system, K, grid, estimators=()):
    """What :func:`plot_roa` draws: ``(reference, [(name, inside, fraction), ...])``, the
    simulated reference ROA of K and each estimator's set on ``grid`` (names or
    instances)."""
    ref = reference_roa(system, K, grid)
    sets = []
    for est in estimators:
        e = get_estimator(est).estimate(system, K, grid)
        sets.append((e.estimator, e.inside, e.fraction))
    return ref, sets


def plot_roa(system, K, grid, estimators=(), ax=None, title=None, sets=None):
    """The simulated reference ROA of K (filled) with each estimator's set outlined
    (names or instances); 2-state systems. ``sets``: :func:`roa_sets`' result when
    computed already (``estimators`` is then not used)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    fig, (a,) = _axes(ax, 1, (5.2, 4.4))
    X = grid.points[:, 0].reshape(grid.shape)
    Y = grid.points[:, 1].reshape(grid.shape)
    ref, outlined = roa_sets(system, K, grid, estimators) if sets is None else sets
    a.contourf(X, Y, grid.reshape(ref.inside.astype(float)), levels=[0.5, 1.5], colors=["#9ecae1"])
    handles = [Patch(color="#9ecae1", label=f"simulated ({ref.fraction:.0%})")]
    colors = ["tab:red", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive"]
    for c, (name, inside, fraction) in zip(colors, outlined):
        if inside.any():
            a.contour(X, Y, grid.reshape(inside.astype(float)), levels=[0.5], colors=[c], linewidths=1.5)
        handles.append(Line2D([], [], color=c, label=f"{name} ({fraction:.0%})"))
    a.set_xlabel(system.state_names[0])
    a.set_ylabel(system.state_names[1])
    a.set_title(title or system.name)
    a.legend(handles=handles, loc="upper right", fontsize=8)
    return fig


def plot_pareto(d: pd.DataFrame, benchmark_name: str, ax=None):
    """The (J, ROA) front of the visited gains and the weight sweep of one benchmark."""
    fig, (a,) = _axes(ax, 1, (4.2, 3.6))
    v = d[(d["benchmark"] == benchmark_name) & (d["source"] == "visited")].sort_values("J")
    w = d[(d["benchmark"] == benchmark_name) & (d["source"] == "weights")]
    a.step(v["J"], v["count"], where="post", label="front of visited gains")
    a.plot(w["J"], w["count"], "o", label="weight sweep")
    _grid(a, "LQR cost J(K) = lambda_max(P)", "ROA [grid points]", benchmark_name)
    return fig


def _fig1(out):
    path = out / "fig1_trajectories.csv"
    if not path.exists():
        return []
    df = read_table(path)
    if not len(df):
        return []
    written = []
    for (bench, est), d in df.groupby(["benchmark", "estimator"], sort=False):
        system = get_system(bench)
        fig = plot_trajectories(d, system)
        fig.suptitle(f"{system.name}: trajectories (K_O, K_max synthesized with {est})")
        # named per estimator, as fig2 and fig3 are (the paper's figure is pendulum_a's)
        stem = "fig1" + ("" if bench == "pendulum_a" else f"_{bench}") + f"_{est}"
        _save(fig, out / f"{stem}.png", written)
    return written


def _per_estimator_figures(out, prefix, draw):
    written = []
    for path in sorted(out.glob(f"{prefix}_*.csv")):
        est = path.stem[len(prefix) + 1 :]
        d = read_table(path)
        if len(d):
            _save(draw(d, est), out / f"{prefix}_{est}.png", written)
    return written


def _synthesized_K_O(runs, bench, certified):
    """The K_O of the largest swarm's first run, preferring a certified estimator's
    (alphabetically first) over an uncertified one's."""
    d = runs[
        (runs["benchmark"] == bench)
        & (runs["objective"] == "K_O")
        & (runs["status"] == Status.OK)
        & (runs["kind"] == "synthesis")
    ]
    if not len(d):
        return None, None
    d = d.assign(_uncertified=~d["estimator"].isin(certified))
    r = d.sort_values(["_uncertified", "estimator", "particles", "run"], ascending=[True, True, False, True]).iloc[0]
    return np.array(json.loads(r["K"]), float), r["estimator"]


def _roa_task(bench, K, points, estimators):
    """One ROA picture's sets (a worker's task: by benchmark name, so it pickles)."""
    system = get_system(bench)
    return roa_sets(system, K, StateGrid(system, points), estimators)


def _roa_pictures(out, points=None, jobs=1):
    path = out / "runs.csv"
    if not path.exists():
        return []
    runs = pd.read_csv(path)
    used = [e for e in dict.fromkeys(runs["estimator"].dropna()) if e in available_estimators(installed_only=True)]
    certified = [e for e in used if estimator_class(e).certified]
    pictures = []
    for bench in dict.fromkeys(runs["benchmark"].dropna()):
        system = get_system(bench)
        if system.n_states != 2:
            continue
        ppd = points or min(system.default_points_per_dim, 151)
        gains = [("K_LQR", lqr_gain(system))]
        K_O, by = _synthesized_K_O(runs, bench, certified)
        if K_O is not None:
            gains.append((f"K_O ({by})", K_O))
        pictures.append((bench, ppd, gains))
    tasks = [(bench, K, ppd, certified) for bench, ppd, gains in pictures for _, K in gains]
    if jobs > 1 and len(tasks) > 1:
        # the estimates are most of the figures' time: in worker processes, as the cells
        with process_pool(min(jobs, len(tasks))) as pool:
            results = list(pool.map(_roa_task, *zip(*tasks)))
    else:
        results = [_roa_task(*t) for t in tasks]
    results = iter(results)
    written = []
    for bench, ppd, gains in pictures:
        system = get_system(bench)
        grid = StateGrid(system, ppd)
        fig, axes = _axes(None, len(gains), (5.2 * len(gains), 4.4))
        for a, (title, K) in zip(axes, gains):
            plot_roa(system, K, grid, ax=a, title=f"{bench}: {title}", sets=next(results))
        _save(fig, out / f"roa_{bench}.png", written)
    return written


def _pareto(d, est):
    benches = list(dict.fromkeys(d["benchmark"]))
    fig, axes = _axes(None, len(benches), (4.2 * len(benches), 3.6))
    for a, b in zip(axes, benches):
        plot_pareto(d, b, ax=a)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Pareto front of (J, ROA) with {est}")
    return fig


def make_plots(out, *, points: int | None = None, jobs: int = 1) -> list[Path]:
    """Write every figure for the results in ``out``; returns the paths written. ``jobs``
    worker processes compute the ROA pictures' estimates (1: in this process)."""
    out = Path(out)
    if not out.is_dir():
        raise FileNotFoundError(f"no results directory {out}")
    _mpl()
    written = _fig1(out)
    written += _per_estimator_figures(out, "fig2_mass", plot_sweep)
    written += _per_estimator_figures(out, "fig3_grid", plot_grid_sweep)
    written += _per_estimator_figures(out, "pareto", _pareto)
    written += _roa_pictures(out, points, jobs)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.plots", description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default="results", help="results directory (default results/)")
    parser.add_argument("--points", type=int, default=None, help="grid points per axis of the ROA pictures")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes for the ROA pictures' estimates")
    args = parser.parse_args(argv)
    try:
        for p in make_plots(args.out, points=args.points, jobs=args.jobs):
            print(f"  {p}")
    except (FileNotFoundError, ImportError) as exc:
        print(f"error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
