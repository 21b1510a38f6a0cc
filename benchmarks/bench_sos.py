"""Benchmark of the SDP/SOS estimators; writes ``results/bench_sos.csv`` (long form).

Four kinds of rows (column ``kind``):

``per_gain``
    pendulum_a, grid 251: wall time of one estimate per gain after the first solve
    (programs compiled), for gains around K_LQR. Targets: quadratic_sdp <= 0.5 s,
    sos degree 4 <= 1.5 s. Also sos degree 4 with ``symmetry="none"`` (the full
    programs), for the speed-up of the symmetry reduction.
``fraction``
    every benchmark at K_LQR (grid 251 per axis, 41 for the 3-state aircraft):
    fraction of the grid for sampling, quadratic, quadratic_sdp, sos degree 2/4/6, with
    the time of the first and of a repeated estimate.
``monotone``
    every benchmark (grid 251 per axis, 41 for the aircraft) at K_LQR and at 4 seeded
    stabilizing gains of its gain range: counts of quadratic, quadratic_sdp and sos
    degree 2/4/6, and (``note``) whether the orderings hold that the estimators
    guarantee: quadratic_sdp >= quadratic, sos 2 >= quadratic_sdp, 4 >= 2, 6 >= 4.
``drake``
    the same continuous-time polynomial level problem (fixed V, maximize rho with
    ``dV/dt < 0`` on ``{V < rho}``) solved by ``roacompare.estimators.sos.polynomial_level`` and
    by Drake's ``RegionOfAttraction`` (if pydrake is importable): time and level
    ratios. Problems: van_der_pol at K = 0 (exact) and pendulum_a's linear-region
    Taylor model at K_LQR, V the quadratic of quadratic_sdp, domain-scaled coordinates.

Run: ``python benchmarks/bench_sos.py [--quick] [--out PATH] [--only KIND ...]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
import zlib

import numpy as np

import roacompare as rc
from roacompare.bench import write_csv
from roacompare.estimators._poly import Poly
from roacompare.estimators.sos import closed_loop_model, polynomial_level

FIELDS = [
    "kind",
    "system",
    "estimator",
    "degree",
    "gain",
    "points_per_dim",
    "fraction",
    "count",
    "status",
    "level",
    "time_first",
    "time",
    "time_drake",
    "level_drake",
    "time_ratio",
    "level_ratio",
    "note",
]


REPEAT = 5


def _row(**kw):
    return {k: kw.get(k, "") for k in FIELDS}


def _estimators(full=False):
    yield "quadratic", None, rc.get_estimator("quadratic")
    yield "quadratic_sdp", None, rc.get_estimator("quadratic_sdp")
    for d in (2, 4, 6):
        yield "sos", d, rc.get_estimator("sos", degree=d)
    if full:  # the programs without the symmetry reduction, for the before/after ratio
        yield "sos(symmetry=none)", 4, rc.get_estimator("sos", degree=4, symmetry="none")


def per_gain(rows, quick):
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 101 if quick else 251)
    K0 = rc.lqr_gain(system)
    factors = (0.8, 0.9, 1.1, 1.25) if not quick else (0.9, 1.1)
    for name, degree, est in _estimators(full=True):
        if name == "quadratic":
            continue
        est.estimate(system, K0, grid)  # first solve: builds and compiles the programs
        for fac in factors:
            K = K0 * np.array([[fac, 2.0 - fac]])
            t0 = time.perf_counter()
            e = est.estimate(system, K, grid)
            dt = time.perf_counter() - t0
            rows.append(
                _row(
                    kind="per_gain",
                    system=system.name,
                    estimator=name,
                    degree=degree or "",
                    gain=repr(np.round(K, 4).tolist()),
                    points_per_dim=grid.shape[0],
                    fraction=e.fraction,
                    count=e.count,
                    status=e.status,
                    level=e.level,
                    time=dt,
                )
            )
            print(
                f"per_gain {name}{degree or ''} K={np.round(K, 3).tolist()} {dt:.2f}s {e.fraction:.4f} {e.status}",
                flush=True,
            )


def fractions(rows, quick):
    for sname in rc.available_systems():
        system = rc.get_system(sname)
        N = _grid_points(system, quick)
        grid = rc.StateGrid(system, N)
        K = rc.lqr_gain(system)
        t0 = time.perf_counter()
        samp = rc.get_estimator("sampling").estimate(system, K, grid)
        rows.append(
            _row(
                kind="fraction",
                system=sname,
                estimator="sampling",
                points_per_dim=N,
                gain=repr(np.round(K, 4).tolist()),
                fraction=samp.fraction,
                count=samp.count,
                status=samp.status,
                time=time.perf_counter() - t0,
            )
        )
        print(f"{sname} sampling {samp.fraction:.4f}", flush=True)
        for name, degree, est in _estimators():
            t0 = time.perf_counter()
            est.estimate(system, K, grid)
            t1 = time.perf_counter() - t0
            t0 = time.perf_counter()
            e = est.estimate(system, K, grid)
            t2 = time.perf_counter() - t0
            outside = int(np.count_nonzero(e.inside & ~samp.inside))
            rows.append(
                _row(
                    kind="fraction",
                    system=sname,
                    estimator=name,
                    degree=degree or "",
                    gain=repr(np.round(K, 4).tolist()),
                    points_per_dim=N,
                    fraction=e.fraction,
                    count=e.count,
                    status=e.status,
                    level=e.level,
                    time_first=t1,
                    time=t2,
                    note=f"outside sampling: {outside}; " + e.message[:80],
                )
            )
            print(
                f"{sname} {name}{degree or ''} {e.fraction:.4f} {e.status} first {t1:.2f}s "
                f"again {t2:.2f}s outside-sampling {outside}",
                flush=True,
            )


#: (larger, smaller): the count of the first must be at least the second's
ORDERINGS = (("quadratic_sdp", "quadratic"), ("sos2", "quadratic_sdp"), ("sos4", "sos2"), ("sos6", "sos4"))
N_SAMPLES = 4


def _grid_points(system, quick):
    return (21 if quick else 41) if system.n_states == 3 else (101 if quick else 251)


def sample_gains(system, k=N_SAMPLES):
    """K_LQR and k stabilizing gains drawn uniformly from the gain range (seeded by name)."""
    rng = np.random.default_rng(zlib.crc32(system.name.encode()))
    lo, hi = system.gain_range
    gains = [("K_LQR", rc.lqr_gain(system))]
    for _ in range(200 * k):
        if len(gains) > k:
            break
        K = lo + (hi - lo) * rng.random(lo.shape)
        if rc.ClosedLoop(system, K).is_stable:
            gains.append((f"sample{len(gains) - 1}", K))
    return gains


def monotone(rows, quick):
    bad = []
    for sname in rc.available_systems():
        system = rc.get_system(sname)
        N = _grid_points(system, quick)
        grid = rc.StateGrid(system, N)
        ests = list(_estimators())
        for label, K in sample_gains(system, 2 if quick else N_SAMPLES):
            counts, out = {}, []
            for name, degree, est in ests:
                key = f"{name}{degree or ''}"
                t0 = time.perf_counter()
                e = est.estimate(system, K, grid)
                dt = time.perf_counter() - t0
                counts[key] = e.count
                out.append(
                    _row(
                        kind="monotone",
                        system=sname,
                        estimator=name,
                        degree=degree or "",
                        gain=label,
                        points_per_dim=N,
                        fraction=e.fraction,
                        count=e.count,
                        status=e.status,
                        level=e.level,
                        time=dt,
                    )
                )
            broken = [f"{a} {counts[a]} < {b} {counts[b]}" for a, b in ORDERINGS if counts[a] < counts[b]]
            for r in out:
                r["note"] = "; ".join(broken) or "orderings hold"
            rows.extend(out)
            bad += [f"{sname} {label}: {b}" for b in broken]
            print(
                f"monotone {sname} {label} "
                + " ".join(f"{k}={v}" for k, v in counts.items())
                + (f"  VIOLATED: {'; '.join(broken)}" if broken else ""),
                flush=True,
            )
    print("monotone: " + ("all orderings hold" if not bad else f"{len(bad)} violations: " + " | ".join(bad)))


def _to_drake(p: Poly, xs):
    expr = 0.0
    for e, c in zip(p.exps, p.coefs):
        term = float(c)
        for xi, k in zip(xs, e):
            if k:
                term = term * xi ** int(k)
        expr = expr + term
    return expr


def drake(rows):
    have = importlib.util.find_spec("pydrake") is not None
    problems = []
    vdp = rc.get_system("van_der_pol")
    pen = rc.get_system("pendulum_a")
    for system, K, label in (
        (vdp, np.zeros((1, 2)), "K=0, exact cubic model"),
        (pen, rc.lqr_gain(pen), "K_LQR, linear region, Taylor order 5"),
    ):
        f = closed_loop_model(system, K, ("lin",), 5)
        sdp = rc.get_estimator("quadratic_sdp").estimate(system, K, rc.StateGrid(system, 101))
        S = np.diag(system.scale)
        Py = S @ sdp.lyapunov.P @ S
        y = Poly.variables(system.n_states)
        V = sum(
            (float(Py[i, j]) * y[i] * y[j] for i in range(system.n_states) for j in range(system.n_states)),
            Poly.constant(0.0, system.n_states),
        )
        problems.append((system, label, f, V))
    for system, label, f, V in problems:
        polynomial_level(f, V)  # import / first-call overhead out of the timing
        t_ours = np.inf
        for _ in range(REPEAT):  # best of REPEAT: the machine is shared
            t0 = time.perf_counter()
            rho = polynomial_level(f, V)
            t_ours = min(t_ours, time.perf_counter() - t0)
        row = dict(
            kind="drake",
            system=system.name,
            estimator="sos.polynomial_level",
            degree=2,
            level=rho,
            time=t_ours,
            note=label,
        )
        if have:
            from pydrake.all import (
                ClarabelSolver,
                RegionOfAttraction,
                RegionOfAttractionOptions,
                SymbolicVectorSystem,
                Variable,
            )

            xs = [Variable(f"x{i}") for i in range(system.n_states)]
            dyn = [_to_drake(p, xs) for p in f]
            Vd = _to_drake(V, xs)

            def run(xs=xs, dyn=dyn, Vd=Vd, n=system.n_states):
                sys_ = SymbolicVectorSystem(state=xs, dynamics=dyn)
                ctx = sys_.CreateDefaultContext()
                ctx.SetContinuousState(np.zeros(n))
                opt = RegionOfAttractionOptions()
                opt.lyapunov_candidate = Vd
                opt.state_variables = np.array(xs)
                opt.solver_id = ClarabelSolver().solver_id()
                return RegionOfAttraction(sys_, ctx, opt)

            run()
            t_drake = np.inf
            for _ in range(REPEAT):
                t0 = time.perf_counter()
                Vout = run()
                t_drake = min(t_drake, time.perf_counter() - t0)
            env = {xs[i]: 0.3 + 0.1 * i for i in range(system.n_states)}
            level_drake = Vd.Evaluate(env) / Vout.Evaluate(env)  # Drake returns V / rho
            row.update(
                time_drake=t_drake, level_drake=level_drake, time_ratio=t_ours / t_drake, level_ratio=rho / level_drake
            )
            print(
                f"drake {system.name}: ours rho={rho:.6g} {t_ours:.3f}s, drake rho={level_drake:.6g} {t_drake:.3f}s",
                flush=True,
            )
        else:
            row.update(note=label + "; pydrake not installed")
            print(f"drake {system.name}: pydrake not installed; ours rho={rho:.6g} {t_ours:.3f}s")
        rows.append(_row(**row))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small grids, fewer gains")
    ap.add_argument("--out", default=os.path.join("results", "bench_sos.csv"))
    ap.add_argument("--only", choices=("per_gain", "fraction", "monotone", "drake"), action="append")
    args = ap.parse_args()
    rows = []
    parts = args.only or ["drake", "per_gain", "fraction", "monotone"]
    for part in parts:
        {"per_gain": per_gain, "fraction": fractions, "monotone": monotone, "drake": lambda r, q: drake(r)}[part](
            rows, args.quick
        )
    write_csv(args.out, FIELDS, rows)


if __name__ == "__main__":
    main()
