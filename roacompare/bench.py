"""``python -m roacompare.bench``: speed benchmarks, written to CSV (never timed tests).

Each case runs a few repeats and reports min/median/max wall time; comparisons are run
side by side, interleaved, in the same process, and reported as ratios of medians
(this machine is shared and noisy). Results: ``<out>/bench.csv`` (one row per case),
appended to when ``--append`` is given, else rewritten. Every benchmark CSV, this one's
and the ``benchmarks/`` scripts', ends with the :data:`PROVENANCE` columns: the machine,
the code (git commit) and the time of its rows.

Cases:

``quadratic``      one quadratic estimate on pendulum_a at 251 points per axis (target 20 ms)
``quadratic_batch`` a batch of 30 gains (target 0.3 s)
``sampling``       the sampling estimator against a straightforward numpy RK4 loop over the
                   whole grid for the same horizon (target: at least 4x faster)
``reference``      the report's true ROA of a synthesized vehicle gain at 251 points per axis
                   (one of table2's report scores, the doubled horizon), from a cold cache;
                   the point-steps simulated per second
``synthesis``      one K_O synthesis on pendulum_a, 30 particles, quadratic estimator, the
                   paper's stopping rule (target < 60 s); evaluations/s and time split

Other modules may add cases with :func:`register_case`.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import ClosedLoop, StateGrid, get_estimator, get_system, lqr_gain, reference, synthesize
from .pipeline.provenance import code_provenance, machine_description

__all__ = ["PROVENANCE", "check_appendable", "provenance", "register_case", "time_it", "write_csv", "main"]

_CASES: dict[str, Callable[[int], list[dict]]] = {}

FIELDS = [
    "case",
    "variant",
    "system",
    "points_per_dim",
    "repeats",
    "median_s",
    "min_s",
    "max_s",
    "target",
    "ratio",
    "meets_target",
    "note",
]


def register_case(name: str):
    """Decorator: ``fn(repeats) -> list of row dicts`` (keys from :data:`FIELDS`)."""

    def deco(fn):
        _CASES[name] = fn
        return fn

    return deco


#: Columns every benchmark CSV ends with: where, from which code and when its rows were
#: measured (a figure means little without its machine).
PROVENANCE = ["machine", "code", "measured_at"]


def provenance() -> dict[str, str]:
    """This process's :data:`PROVENANCE` values: the machine (CPU model, CPU count, vector
    extension), the code (git commit of roacompare's own checkout, ``-dirty`` with
    uncommitted changes, else the installed version) and the time (UTC)."""
    code = code_provenance()
    return {
        "machine": machine_description(),
        "code": code["git_commit"] or code["version"],
        "measured_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _columns(fields) -> list[str]:
    return list(fields) + [c for c in PROVENANCE if c not in fields]


def check_appendable(path, fields) -> bool:
    """Whether ``path`` holds rows to append to (False: no file, or an empty one); a
    file with other columns than ``fields`` and :data:`PROVENANCE` raises ValueError,
    naming both. Call it before measuring, so a refused append loses no measurement."""
    path = Path(path)
    if not path.is_file() or not path.stat().st_size:
        return False
    with path.open(newline="") as fh:
        header = next(csv.reader(fh), [])
    if header != _columns(fields):
        raise ValueError(
            f"{path} has the columns {header}, not this benchmark's {_columns(fields)}: "
            "write to another --out, or without --append"
        )
    return True


def write_csv(path, fields, rows, *, append: bool = False) -> Path:
    """Write benchmark rows (dicts keyed by ``fields``) as CSV, creating the folder, with
    the :data:`PROVENANCE` columns after ``fields``; with ``append`` add to an existing
    file of the same columns without a second header (another file's columns are refused
    by name, nothing written). Prints and returns the path."""
    path = Path(path)
    columns = _columns(fields)
    mode = "a" if append and check_appendable(path, fields) else "w"
    path.parent.mkdir(parents=True, exist_ok=True)
    prov = provenance()
    with path.open(mode, newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        if mode == "w":
            w.writeheader()
        w.writerows({**prov, **row} for row in rows)
    print(f"wrote {len(rows)} rows to {path}")
    return path


def time_it(fn: Callable[[], object], repeats: int) -> list[float]:
    """Wall times of ``repeats`` calls of ``fn`` (after one untimed warm-up call)."""
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _row(case, variant, system, ppd, times, target="", ratio="", meets="", note=""):
    return dict(
        case=case,
        variant=variant,
        system=system,
        points_per_dim=ppd,
        repeats=len(times),
        median_s=statistics.median(times),
        min_s=min(times),
        max_s=max(times),
        target=target,
        ratio=ratio,
        meets_target=meets,
        note=note,
    )


def _setup(estimator):
    """pendulum_a at 251 points per axis, K_LQR and the estimator."""
    s = get_system("pendulum_a")
    return s, StateGrid(s, 251), lqr_gain(s), get_estimator(estimator)


@register_case("quadratic")
def _quadratic(repeats):
    s, g, K, est = _setup("quadratic")
    _ = g.points, g.boundary  # build the grid outside the timing
    t = time_it(lambda: est.estimate(s, K, g), repeats)
    med = statistics.median(t)
    return [_row("quadratic", "single gain", s.name, 251, t, "<= 0.020 s", "", med <= 0.020)]


@register_case("quadratic_batch")
def _quadratic_batch(repeats):
    s = get_system("pendulum_a")
    g = StateGrid(s, 251)
    rng = np.random.default_rng(0)
    K0 = lqr_gain(s)
    Ks = K0 * (1 + 0.3 * rng.uniform(-1, 1, (30,) + K0.shape))  # stabilizing, near K_LQR
    est = get_estimator("quadratic")
    t = time_it(lambda: est.estimate_batch(s, Ks, g), repeats)
    med = statistics.median(t)
    return [_row("quadratic_batch", "30 gains", s.name, 251, t, "<= 0.3 s", "", med <= 0.3)]


def _plain_rk4(system, K, points, horizon):
    cl = ClosedLoop(system, K)
    x = points.copy()
    ok = system.in_domain(x)
    for _ in range(horizon):
        x = cl.step(x)
        ok &= system.in_domain(x)
    return ok & (np.linalg.norm(x / system.scale, axis=1) <= system.hint("converge_radius"))


@register_case("sampling")
def _sampling(repeats):
    s, g, K, est = _setup("sampling")
    t_s, t_p = [], []
    est.estimate(s, K, g)
    for _ in range(repeats):  # interleaved, so load changes hit both alike
        t0 = time.perf_counter()
        est.estimate(s, K, g)
        t_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _plain_rk4(s, K, g.points, s.hint("horizon"))
        t_p.append(time.perf_counter() - t0)
    ratio = statistics.median(t_p) / statistics.median(t_s)
    return [
        _row("sampling", "plain numpy RK4 loop", s.name, 251, t_p, note=f"horizon {s.hint('horizon')}"),
        _row(
            "sampling",
            "sampling estimator",
            s.name,
            251,
            t_s,
            ">= 4x faster than plain",
            ratio,
            ratio >= 4.0,
            f"horizon {s.hint('horizon')}",
        ),
    ]


#: table2's quick-profile vehicle K_max synthesized with sampling (its report score is
#: 20-35 s of a default run's cell on a 2 GHz AVX2 core)
_VEHICLE_K = [[1.244754321089, 7.370038784601]]


@register_case("reference")
def _reference(repeats):
    s = get_system("vehicle_steering")
    g = StateGrid(s, 251)
    _ = g.points  # built outside the timing
    horizon = int(s.hint("horizon"))
    out = []

    def run():
        reference._PHASES.clear()  # no continuation from an earlier call's simulation
        out.append(reference.reference_roa(s, _VEHICLE_K, g, max_horizon=2 * horizon))

    t = time_it(run, repeats)
    r = out[-1]
    rate = r.steps / statistics.median(t)
    return [
        _row(
            "reference",
            "report true ROA",
            s.name,
            251,
            t,
            note=f"K {_VEHICLE_K[0]}, horizon {horizon} doubled once; {r.count} inside, {r.n_undecided} "
            f"undecided; {r.steps} point-steps, {rate / 1e6:.2f} M/s",
        )
    ]


@register_case("synthesis")
def _synthesis(repeats):
    s = get_system("pendulum_a")
    g = StateGrid(s, 251)
    rows = []
    times, split = [], []
    for seed in range(repeats):  # one synthesis per seed: the PSO parameter set varies too
        r = synthesize(s, "quadratic", objective="K_O", particles=30, seed=seed, grid=g, max_iter=15000, patience=100)
        times.append(r.wall_time)
        split.append(
            (r.evaluations / r.wall_time, r.estimate_time / r.wall_time, r.cost_time / r.wall_time, r.iterations)
        )
    med = statistics.median(times)
    ev, est, cost, it = (statistics.median(x) for x in zip(*split))
    rows.append(
        _row(
            "synthesis",
            "K_O quadratic 30 particles",
            s.name,
            251,
            times,
            "< 60 s",
            "",
            med < 60.0,
            f"paper stopping rule; median {ev:.0f} evaluations/s, {it:.0f} iterations; time in "
            f"estimator {100 * est:.0f} %, LQR costs {100 * cost:.0f} %, PSO {100 * (1 - est - cost):.0f} %",
        )
    )
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roacompare.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--case", action="append", help=f"case(s) to run; default all of {sorted(_CASES)}")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="results")
    parser.add_argument("--append", action="store_true")
    args = parser.parse_args(argv)
    cases = args.case or list(_CASES)
    unknown = [c for c in cases if c not in _CASES]
    if unknown:
        parser.error(f"unknown case(s) {unknown}; available: {sorted(_CASES)}")
    out = Path(args.out)
    path = out / "bench.csv"
    if args.append:
        try:
            check_appendable(path, FIELDS)
        except ValueError as e:
            parser.error(str(e))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for c in cases:
        for row in _CASES[c](args.repeats):
            rows.append(row)
            print(
                f"{row['case']:18s} {row['variant']:24s} median {row['median_s']:.4f}s "
                f"(min {row['min_s']:.4f}, max {row['max_s']:.4f})"
                + (f" ratio {row['ratio']:.2f}" if row["ratio"] != "" else "")
                + (f" target {row['target']}: {'met' if row['meets_target'] else 'MISSED'}" if row["target"] else "")
                + (f"\n    {row['note']}" if row.get("note") else "")
            )
    write_csv(path, FIELDS, rows, append=args.append)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
