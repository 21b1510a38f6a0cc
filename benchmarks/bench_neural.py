"""Speed and size benchmark of the ``neural`` estimator (issues 5 and 11); not a timed test.

    python benchmarks/bench_neural.py [--repeats 3] [--out results] [--skip-sizes]
                                      [--synthesis | --only-synthesis | --only-sizes] [--max-iter N] [--patience N]
                                      [--threads T] [--points P] [--synthesis-repeats N]
                                      [--warm-patience N|none] [--seeds 0,1,...] [--report P]
                                      [--variants NAME,...] [--params KEY=VALUE,...]
                                      [--synthesis-params KEY=VALUE,...]

Writes ``<out>/bench_neural.csv``, long form, one measurement per row:

speed (pendulum_a, 251 points per axis, K_LQR and gains around it)
    ``cold`` a fresh instance in a process with nothing kept (target 2 s);
    ``cold_pretrained`` a fresh instance once the process has pre-trained the (gain-
    independent) network, as every cold estimate of a synthesis or comparison but the
    first; ``cache_hit`` the same gain again;
    ``warm`` a gain 3-5 % away from a cached one (target 2 s); ``cold_float32``
    (``dtype="float32"``: float32 training, float64 certificate) and ``warm_float64``
    (``warm_dtype="float64"``, the warm start trained as the cold one);
    ``batch20_cold`` 20 gains within 10 % of K_LQR on a fresh instance and
    ``batch20_warm`` the same 20 particles moved by up to 3 % (the next PSO iteration,
    target 4 s), both with ratios to one cold estimate and, for the warm batch, to one
    warm estimate; then ``batch20_cold`` and ``batch20_warm`` on a 41-point search grid
    (target 2 s).
sizes (every benchmark at K_LQR, its default grid, grid mode)
    fraction of the grid inside ``neural`` and its time (defaults; ``pretrain_target="lqr"``,
    the LQR-cost pre-training target; ``dtype="float32"``; ``boundary_outside=True``;
    ``horizon=1000``), ``quadratic`` and ``sampling``, the share of the sampled ROA
    neural covers, and the number of neural grid points the simulation rejects (must be
    0). Each ``neural`` variant at each of ``--seeds`` (the ``seed`` column), and with more
    than one seed its median over them (``<variant>_median``; ``min``/``max``: the
    seeds' extremes), since one seed's fraction is one draw of the training's spread.
    (As everywhere in the CSV, ``min``/``max`` are those of the row's ``value``; a size
    row's time is in its note.) ``--variants`` picks some of the variants, ``--params
    KEY=VALUE,...`` adds one of your own (``neural(KEY=VALUE,...)``): what a set of
    hyperparameters certifies, over seeds, against the default's.

synthesis (``--synthesis``)
    K_O syntheses on pendulum_a with 20 particles and the paper's stopping rule on a
    ``--points`` grid (default 251; target 150 s, 60 s at 41 points): the median wall
    time of ``--synthesis-repeats`` runs (default 1; they must agree exactly), with
    iterations, estimator calls and the time share; ``--warm-patience`` sets the
    estimator's ``warm_patience`` for them (``none``: every warm start runs all its
    ``warm_iters``, the behaviour before that option); ``--seeds`` runs one synthesis per
    seed, and ``--report P`` scores each found gain again on a P-point grid by fresh
    networks (the report-grid fitness, what a faster search costs in quality);
    ``--synthesis-params KEY=VALUE,...`` sets more of the synthesis estimator's
    hyperparameters (e.g. ``warm_iters=0``: what a search with untrained warm starts finds).

This machine is shared: medians of repeats, and ratios of medians from the same run.
"""

from __future__ import annotations

import argparse
import ast
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import roacompare as rc
from roacompare.bench import write_csv

FIELDS = [
    "case",
    "system",
    "points_per_dim",
    "variant",
    "seed",
    "value",
    "unit",
    "repeats",
    "min",
    "max",
    "target",
    "meets_target",
    "note",
]


def _timed(fn, repeats):
    out, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn()
        out.append(time.perf_counter() - t0)
    return out, res


def _row(case, system, ppd, variant, value, unit, times=None, target=None, note="", seed=""):
    row = {
        "case": case,
        "system": system,
        "points_per_dim": ppd,
        "variant": variant,
        "seed": seed,
        "value": value,
        "unit": unit,
        "repeats": len(times) if times else "",
        "min": min(times) if times else "",
        "max": max(times) if times else "",
        "target": "" if target is None else target,
        "meets_target": "" if target is None else bool(value <= target),
        "note": note,
    }
    at = f"@{seed}" if seed != "" and case == "size" and not variant.endswith("_median") else ""
    print(f"{case:6s} {system:17s} {variant + at:28s} {value:10.4g} {unit:8s} {note}", flush=True)
    return row


def _fresh(**params):
    """A new neural estimator with nothing cached, not even the process-wide stores of cold
    trainings and pre-trained networks: its first estimate of a gain trains from scratch."""
    est = rc.get_estimator("neural", **params)
    est.clear_cache()
    return est


def speed(repeats):
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 251)
    K = rc.lqr_gain(system)
    rows = []
    rng = np.random.default_rng(0)

    cold_t, est = _timed(lambda: _fresh().estimate(system, K, grid), repeats)
    cold = statistics.median(cold_t)
    rows.append(_row("speed", system.name, 251, "cold", cold, "s", cold_t, 2.0, f"fraction {est.fraction:.4f}"))

    # the pre-training is gain-independent and kept per process: a fresh instance's cold
    # estimate once the process has pre-trained (every cold estimate of a synthesis but
    # its first, every scorer of a comparison but the first)
    pre_t, pre = _timed(lambda: rc.get_estimator("neural").estimate(system, K, grid), repeats)
    rows.append(
        _row(
            "speed",
            system.name,
            251,
            "cold_pretrained",
            statistics.median(pre_t),
            "s",
            pre_t,
            2.0,
            f"fraction {pre.fraction:.4f}",
        )
    )

    inst = _fresh()
    inst.estimate(system, K, grid)
    hit_t, _ = _timed(lambda: inst.estimate(system, K, grid), repeats)
    rows.append(_row("speed", system.name, 251, "cache_hit", statistics.median(hit_t), "s", hit_t))

    nearby = [K * (1 + rng.uniform(0.03, 0.05, (1, 2)) * rng.choice([-1, 1], (1, 2))) for _ in range(repeats)]
    it = iter(nearby)
    warm_t, west = _timed(lambda: inst.estimate(system, next(it), grid), repeats)
    warm = statistics.median(warm_t)
    rows.append(
        _row(
            "speed",
            system.name,
            251,
            "warm",
            warm,
            "s",
            warm_t,
            2.0,
            f"warm_started {west.diagnostics['warm_started']}, fraction {west.fraction:.4f}",
        )
    )

    f32_t, f32 = _timed(lambda: _fresh(dtype="float32").estimate(system, K, grid), repeats)
    rows.append(
        _row(
            "speed",
            system.name,
            251,
            "cold_float32",
            statistics.median(f32_t),
            "s",
            f32_t,
            note=f"fraction {f32.fraction:.4f} (float64: {est.fraction:.4f})",
        )
    )
    inst64 = _fresh(warm_dtype="float64")
    inst64.estimate(system, K, grid)
    it = iter(nearby)
    w64_t, w64 = _timed(lambda: inst64.estimate(system, next(it), grid), repeats)
    rows.append(
        _row(
            "speed",
            system.name,
            251,
            "warm_float64",
            statistics.median(w64_t),
            "s",
            w64_t,
            note=f"fraction {w64.fraction:.4f} (warm_dtype float32: {west.fraction:.4f})",
        )
    )

    Ks = K[None] * (1 + 0.1 * rng.uniform(-1, 1, (20, 1, 2)))
    Ks2 = Ks * (1 + 0.03 * rng.uniform(-1, 1, (20, 1, 2)))
    for ppd, target in ((251, 4.0), (41, 2.0)):
        g = grid if ppd == 251 else rc.StateGrid(system, ppd)
        swarm = _fresh()
        t0 = time.perf_counter()
        res = swarm.estimate_batch(system, Ks, g)
        tb = time.perf_counter() - t0
        rows.append(
            _row(
                "speed",
                system.name,
                ppd,
                "batch20_cold",
                tb,
                "s",
                [tb],
                None,
                f"{tb / cold:.2f}x one cold estimate at 251; "
                f"{tb / 20:.2f} s per gain; mean fraction {np.mean([r.fraction for r in res]):.4f}",
            )
        )
        t0 = time.perf_counter()
        res2 = swarm.estimate_batch(system, Ks2, g)
        tw = time.perf_counter() - t0
        n_warm = sum(r.diagnostics["warm_started"] for r in res2)
        rows.append(
            _row(
                "speed",
                system.name,
                ppd,
                "batch20_warm",
                tw,
                "s",
                [tw],
                target,
                f"{tw / cold:.2f}x one cold, {tw / warm:.2f}x one warm estimate at 251; "
                f"{n_warm}/20 warm-started; mean fraction {np.mean([r.fraction for r in res2]):.4f}",
            )
        )
    return rows


VARIANTS = (
    ("neural", {}),
    ("neural_pretrain_lqr", {"pretrain_target": "lqr"}),
    ("neural_float32", {"dtype": "float32"}),
    ("neural_boundary_outside", {"boundary_outside": True}),
    ("neural_horizon1000", {"horizon": 1000}),
)


def sizes(seeds=(0,), variants=VARIANTS):
    """Every benchmark at K_LQR on its default grid: the fraction each ``neural`` variant
    certifies at each seed (its network's initialization and its draws), and, for more
    than one seed, the median over the seeds (``<variant>_median``, its ``min`` and
    ``max`` the seeds' smallest and largest fraction): how far one seed's fraction is
    from what the variant certifies typically."""
    rows = []
    for name in rc.available_systems():
        system = rc.get_system(name)
        grid = rc.StateGrid(system)
        ppd = grid.shape[0]
        K = rc.lqr_gain(system)
        samp = rc.get_estimator("sampling").estimate(system, K, grid)
        quad = rc.get_estimator("quadratic").estimate(system, K, grid)
        rows.append(_row("size", name, ppd, "sampling", samp.fraction, "fraction"))
        rows.append(
            _row(
                "size",
                name,
                ppd,
                "quadratic",
                quad.fraction,
                "fraction",
                note=f"covers {quad.count / max(samp.count, 1):.3f} of sampling",
            )
        )
        for variant, kw in variants:
            fractions, times = [], []
            for seed in seeds:
                t0 = time.perf_counter()
                est = _fresh(seed=seed, **kw).estimate(system, K, grid)
                dt = time.perf_counter() - t0
                bad = int((est.inside & ~samp.inside).sum())
                fractions.append(est.fraction)
                times.append(dt)
                rows.append(
                    _row(
                        "size",
                        name,
                        ppd,
                        variant,
                        est.fraction,
                        "fraction",
                        seed=seed,
                        note=f"covers {est.count / max(samp.count, 1):.3f} of sampling; "
                        f"{bad} points outside sampling; {dt:.1f} s; "
                        f"limited by {est.diagnostics.get('limited_by')}; grid mode",
                    )
                )
            if len(seeds) > 1:
                row = _row(
                    "size",
                    name,
                    ppd,
                    f"{variant}_median",
                    statistics.median(fractions),
                    "fraction",
                    seed=" ".join(map(str, seeds)),
                    note=f"median over {len(seeds)} seeds (min, max: their fractions); "
                    f"median time {statistics.median(times):.1f} s; grid mode",
                )
                row.update(repeats=len(seeds), min=min(fractions), max=max(fractions))
                rows.append(row)
    return rows


def synthesis(
    max_iter, patience, threads="auto", points=251, repeats=1, warm_patience=1, seeds=(0,), report=None, params=None
):
    """K_O syntheses on pendulum_a, 20 particles, neural estimator (target 150 s at 251
    points per axis, 60 s at 41), one per seed: the median wall time of ``repeats`` runs,
    each with a fresh estimator and the process-wide stores cleared (nothing carried over);
    the runs of a seed must agree (same synthesis: iterations, estimator calls and gain).
    With ``report`` (points per axis) the found gain is also scored there by fresh networks
    (cold, default hyperparameters), as is K_LQR: the report-grid fitness
    ``w1 J/J_LQR - w2 |R|/|R_LQR|`` says what a faster search costs in result quality.
    ``params``: more hyperparameters of the synthesis' estimator (``--synthesis-params``,
    a ``(label, keywords)`` pair of :func:`_params`)."""
    label, extra = params if params is not None else ("", {})
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, points)
    if threads == "auto":
        from roacompare.estimators.neural.network import auto_threads

        threads_text = f"auto ({auto_threads()})"
    else:
        threads_text = str(threads)
    target = 150.0 if points >= 251 else 60.0 if points <= 41 else None
    rows, count0 = [], None
    rep = rc.StateGrid(s, report) if report else None
    for seed in seeds:
        walls, results = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            est = _fresh(threads=threads, warm_patience=warm_patience, **extra)
            results.append(
                rc.synthesize(
                    s, est, objective="K_O", particles=20, seed=seed, grid=g, max_iter=max_iter, patience=patience
                )
            )
            walls.append(time.perf_counter() - t0)
        r = results[0]
        for other in results[1:]:
            if (other.iterations, other.estimates) != (r.iterations, r.estimates) or not np.array_equal(
                np.asarray(other.K), np.asarray(r.K)
            ):
                raise SystemExit("two syntheses with the same seed differ: the estimator is not deterministic")
        wall = statistics.median(walls)
        note = (
            f"seed {seed}, max_iter {max_iter}, patience {patience}, warm_patience {warm_patience}"
            + (f", {label}" if label else "")
            + ": "
            f"{r.iterations} iterations, {r.evaluations} evaluations, "
            f"{r.estimates} estimates, stop {r.stop_reason}; estimator {100 * r.estimate_time / walls[0]:.0f} % of "
            f"the time; pct_cost {r.pct_cost:.2f}, pct_roa {r.pct_roa:.2f}; K {np.asarray(r.K).ravel().tolist()}"
        )
        rows.append(
            _row(
                "synth",
                s.name,
                points,
                f"K_O 20 particles, {threads_text} thread(s)" + (f", {label}" if label else ""),
                wall,
                "s",
                walls,
                target=target,
                note=note,
                seed=seed,
            )
        )
        rows.append(
            _row(
                "synth",
                s.name,
                points,
                "fitness_search",
                r.fitness,
                "fitness",
                seed=seed,
                note=f"seed {seed}, warm_patience {warm_patience}" + (f", {label}" if label else "") + "; grid mode",
            )
        )
        if rep is not None:
            if count0 is None:
                count0 = _fresh().estimate(s, rc.lqr_gain(s), rep).count
            own = _fresh().estimate(s, r.K, rep).count
            w1, w2 = r.weights
            fit = w1 * r.J / r.J_lqr - w2 * own / count0 if count0 else float("nan")
            rows.append(
                _row(
                    "synth",
                    s.name,
                    report,
                    "fitness_report",
                    fit,
                    "fitness",
                    seed=seed,
                    note=f"seed {seed}, warm_patience {warm_patience}"
                    + (f", {label}" if label else "")
                    + f", searched at {points}: {own} points "
                    f"against {count0} at K_LQR, fresh cold networks; grid mode",
                )
            )
    return rows


def _threads(text):
    return text if text == "auto" else _positive(text)


def _patience(text):
    return None if text == "none" else _positive(text)


def _seeds(text):
    try:
        seeds = [int(t) for t in text.split(",")]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"must be seeds >= 0 separated by commas, got {text!r}")
    return seeds


def _variant_names(text):
    names = [t for t in text.split(",") if t]
    known = [v for v, _ in VARIANTS]
    unknown = [n for n in names if n not in known]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown variant(s) {unknown or text!r}; use some of {known}")
    return names


def _synthesis_params(text):
    label, kw = _params(text)
    for key, flag in (("threads", "--threads"), ("warm_patience", "--warm-patience")):
        if key in kw:
            raise argparse.ArgumentTypeError(f"the synthesis' {key} comes from {flag}, not from --synthesis-params")
    return label, kw


def _params(text):
    """``KEY=VALUE,...`` -> (variant name, keyword arguments of the neural estimator);
    a value is a Python literal (``batch_size=500``, ``dtype='float32'``) or else the
    word itself (``dtype=float32``). The estimator validates the keywords here, while the
    arguments are parsed, so a bad one is named before anything is measured."""
    kw = {}
    for item in text.split(","):
        key, eq, value = item.partition("=")
        if not eq or not key.strip().isidentifier():
            raise argparse.ArgumentTypeError(f"must be KEY=VALUE pairs separated by commas, got {text!r}")
        try:
            kw[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            kw[key.strip()] = value.strip()
    if "seed" in kw:
        raise argparse.ArgumentTypeError("the seeds come from --seeds, not from --params")
    try:
        rc.get_estimator("neural", **kw)  # a bad keyword fails here, before anything runs
    except (TypeError, ValueError) as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return "neural(" + ",".join(f"{k}={v}" for k, v in kw.items()) + ")", kw


def _positive(text):
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text!r}")
    return n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=_positive, default=3)
    ap.add_argument("--out", default="results")
    ap.add_argument("--skip-sizes", action="store_true")
    ap.add_argument("--synthesis", action="store_true", help="also time one K_O synthesis (minutes)")
    ap.add_argument("--max-iter", type=int, default=15000)
    ap.add_argument("--patience", type=int, default=100)
    ap.add_argument("--only-synthesis", action="store_true")
    ap.add_argument("--only-sizes", action="store_true")
    ap.add_argument(
        "--threads",
        type=_threads,
        default="auto",
        help="the synthesis' estimator's threads: a count or 'auto' (the default: the process's CPUs)",
    )
    ap.add_argument("--points", type=int, default=251, help="points per axis of the synthesis' search grid")
    ap.add_argument(
        "--synthesis-repeats",
        type=_positive,
        default=1,
        help="syntheses timed (their median is the figure; each takes minutes)",
    )
    ap.add_argument(
        "--warm-patience",
        type=_patience,
        default=1,
        help="the synthesis' estimator's warm_patience: a count or 'none' (default 1, the estimator's)",
    )
    ap.add_argument(
        "--seeds",
        type=_seeds,
        default=[0],
        help="seeds, separated by commas (default 0): one synthesis each, and each size "
        "measured at each (with the median over them)",
    )
    ap.add_argument(
        "--variants",
        type=_variant_names,
        default=None,
        help="the built-in neural variants the sizes measure, separated by commas (default all: "
        + ", ".join(v for v, _ in VARIANTS)
        + ")",
    )
    ap.add_argument(
        "--params",
        type=_params,
        action="append",
        default=[],
        help="one more neural variant for the sizes: its hyperparameters as KEY=VALUE,... "
        "(e.g. dtype=float32,batch_size=500; repeatable)",
    )
    ap.add_argument(
        "--synthesis-params",
        type=_synthesis_params,
        default=None,
        help="more hyperparameters of the synthesis' estimator as KEY=VALUE,... (e.g. warm_iters=0)",
    )
    ap.add_argument(
        "--report",
        type=_positive,
        default=None,
        help="also score each synthesized gain on a grid of this many points per axis "
        "(fresh networks; the report-grid fitness)",
    )
    args = ap.parse_args(argv)
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"cuda available: {torch.cuda.is_available()}"
    )
    rows = [] if args.only_synthesis or args.only_sizes else speed(args.repeats)
    if not (args.skip_sizes or args.only_synthesis):
        chosen = [(v, kw) for v, kw in VARIANTS if args.variants is None or v in args.variants]
        rows += sizes(args.seeds, chosen + args.params)
    if args.synthesis or args.only_synthesis:
        rows += synthesis(
            args.max_iter,
            args.patience,
            args.threads,
            args.points,
            args.synthesis_repeats,
            args.warm_patience,
            args.seeds,
            args.report,
            args.synthesis_params,
        )
    write_csv(Path(args.out) / "bench_neural.csv", FIELDS, rows)


if __name__ == "__main__":
    main()
