"""Tests of the ``neural`` estimator's caches: the network cache and warm starts from it,
the pre-training kept per process, and cold training shared between instances.
"""

import importlib.util
import json

import numpy as np
import pytest
from _neural_helpers import FAST

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402


def _patience_stop(counts, patience, iters):
    """The outer iterations a warm start with ``warm_patience`` runs, read off its history
    of certified counts: it stops after ``patience`` iterates in a row without a new best."""
    best, stale = counts[0], 0
    for k, c in enumerate(counts[1:], 1):
        best, stale = (c, 0) if c > best else (best, stale + 1)
        if stale >= patience:
            return k
    return iters


def test_network_cache_exact_nearest_and_lru():
    from roacompare.estimators.neural.cache import VALUES_KEPT, NetworkCache

    cache = NetworkCache(2)
    K1, K2, K3 = np.array([[1.0, 1.0]]), np.array([[1.1, 1.0]]), np.array([[3.0, 1.0]])
    cache.add("s", K1, ["w1"], (5, 5), "est1", np.ones(25))
    assert cache.estimate("s", (5, 5), K1) == "est1"
    assert cache.estimate("s", (7, 7), K1) is None and cache.estimate("t", (5, 5), K1) is None
    near = cache.nearest("s", K2, (5, 5), radius=0.25)
    assert near.weights == ["w1"] and near.distance == pytest.approx(0.1 / np.sqrt(2))
    assert np.array_equal(near.values, np.ones(25))
    assert cache.nearest("s", K2, (7, 7), radius=0.25).values is None  # V of another grid
    assert cache.nearest("s", K3, (5, 5), radius=0.25) is None
    assert cache.nearest("t", K2, (5, 5), radius=0.25) is None  # another system
    # A gain retrained on another grid keeps its estimate on the first one.
    cache.add("s", K1, ["w1b"], (7, 7), "est1b")
    assert cache.estimate("s", (5, 5), K1) == "est1" and cache.estimate("s", (7, 7), K1) == "est1b"
    cache.add("s", K2, ["w2"], (5, 5), "est2")
    # the nearest of several, whichever was cached first
    assert cache.nearest("s", np.array([[1.09, 1.0]]), (5, 5), radius=0.25).weights == ["w2"]
    assert cache.nearest("s", np.array([[1.01, 1.0]]), (5, 5), radius=0.25).weights == ["w1b"]
    cache.estimate("s", (5, 5), K1)  # K1 used last: K2 is the one dropped
    cache.add("s", K3, ["w3"], (5, 5), "est3")
    assert len(cache) == 2 and cache.estimate("s", (5, 5), K2) is None
    big = NetworkCache(VALUES_KEPT + 1)
    for i in range(VALUES_KEPT + 1):
        big.add("s", np.array([[1.0 + i, 0.0]]), [i], (5, 5), i, np.full(25, i))
    assert big.nearest("s", np.array([[1.0, 0.0]]), (5, 5), radius=0.0).values is None
    assert big.nearest("s", np.array([[2.0, 0.0]]), (5, 5), radius=0.0).values is not None
    empty = NetworkCache(0)
    empty.add("s", K1, ["w1"], (5, 5), "est1")
    assert len(empty) == 0


def test_batch_matches_single_and_warm_start():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    Ks = np.stack([K, K * [[1.3, 0.8]], [[-1.0, 0.0]]])  # the last one is not stabilizing
    est = rc.get_estimator("neural", **FAST)
    batch = est.estimate_batch(system, Ks, grid)
    assert [b.status for b in batch] == ["ok", "ok", "unstable"]
    for Kg, b in zip(Ks[:2], batch[:2]):
        single = rc.get_estimator("neural", **FAST).estimate(system, Kg, grid)
        assert np.array_equal(single.inside, b.inside) and single.level == b.level
        assert not b.diagnostics["warm_started"]
    # The same gain again: the cached estimate.
    again = est.estimate(system, K, grid)
    assert again.diagnostics.get("cached") and np.array_equal(again.inside, batch[0].inside)
    # A nearby gain starts from the cached network, without pre-training.
    near = est.estimate(system, K * [[1.04, 0.98]], grid)
    assert near.status == "ok" and near.diagnostics["warm_started"]
    run = near.diagnostics["outer_iters_run"]
    assert 1 <= run <= est.warm_iters and len(json.loads(near.diagnostics["counts"])) == run + 1
    assert run == _patience_stop(json.loads(near.diagnostics["counts"]), est.warm_patience, est.warm_iters)
    assert near.diagnostics["warm_distance"] < est.warm_radius
    # Without warm starts the same gain is estimated cold, as a fresh instance would.
    cold = rc.get_estimator("neural", warm_start=False, **FAST)
    cold.estimate(system, K, grid)
    c1 = cold.estimate(system, K * [[1.04, 0.98]], grid)
    c2 = rc.get_estimator("neural", warm_start=False, **FAST).estimate(system, K * [[1.04, 0.98]], grid)
    assert not c1.diagnostics["warm_started"] and np.array_equal(c1.inside, c2.inside)


def test_batch_followers_warm_start_from_leaders_like_sequential_calls():
    # Within a batch, gains near an earlier cold-started ("leader") gain start from its
    # network: the batch gives exactly what one-after-another estimates give.
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    Ks = np.stack([K, K * [[1.04, 0.98]], K * [[1.5, 0.6]], K * [[1.52, 0.61]]])
    batch = rc.get_estimator("neural", **FAST).estimate_batch(system, Ks, grid)
    assert [b.diagnostics["warm_started"] for b in batch] == [False, True, False, True]
    seq = rc.get_estimator("neural", **FAST)
    # the sequential order: leaders first (they are trained before their followers)
    single = {i: seq.estimate(system, Ks[i], grid) for i in (0, 2, 1, 3)}
    for i, b in enumerate(batch):
        assert np.array_equal(single[i].inside, b.inside) and single[i].level == b.level, i
    # without warm starts every gain is trained cold
    cold = rc.get_estimator("neural", warm_start=False, **FAST).estimate_batch(system, Ks[:2], grid)
    assert not any(b.diagnostics["warm_started"] for b in cold)


def test_a_warm_start_kept_at_its_start_reuses_the_float64_grid_values(monkeypatch):
    # A float32 warm start whose kept iterate is its first (the start's network, as in most
    # warm starts inside a synthesis) certifies it in float64 with the cached float64 V on
    # the grid instead of evaluating it again; a kept later iterate is evaluated. Either
    # way the same estimates as with the cached float64 values dropped.
    import dataclasses

    import torch

    from roacompare.estimators.neural import cache, network

    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    # cold; warm from float64 weights (no float64 values reusable); warm kept at 1; warm kept at 0
    chain = [K * f for f in ([1.0, 1.0], [1.01, 0.995], [1.03, 0.98], [1.04, 0.97])]
    half = (grid.n_points + 1) // 2
    evals = []
    real_call, real_nearest = network.NetworkFunction.__call__, cache.NetworkCache.nearest

    def counting(self, x):
        evals[-1] += len(x) == half and self.weights[0].dtype == torch.float64
        return real_call(self, x)

    def dropping(self, *args):
        hit = real_nearest(self, *args)
        return None if hit is None else dataclasses.replace(hit, exact_values=None)

    monkeypatch.setattr(network.NetworkFunction, "__call__", counting)
    runs = []
    for drop in (False, True):
        if drop:
            monkeypatch.setattr(cache.NetworkCache, "nearest", dropping)
        est = rc.get_estimator("neural", **FAST)
        runs.append([])
        for Kc in chain:
            evals.append(0)
            runs[-1].append(est.estimate(system, Kc, grid))
    kept = [r.diagnostics["kept_iter"] for r in runs[0][1:]]
    assert [r.diagnostics["warm_started"] for r in runs[0]] == [False, True, True, True]
    assert kept[1] > 0 and kept[2] == 0, kept  # the chain covers both cases
    assert evals[:4] == [*evals[4:7], evals[7] - 1]  # one float64 evaluation fewer, the last
    for a, b in zip(*runs):
        assert a.level == b.level and np.array_equal(a.inside, b.inside)
        assert all(np.array_equal(u, v) for u, v in zip(a.lyapunov.kernels, b.lyapunov.kernels))


@pytest.mark.parametrize("warm_dtype", ["float64", "float32"])
def test_warm_start_reuses_the_cached_networks_grid_values(monkeypatch, warm_dtype):
    # A warm start takes the cached network's V on the grid instead of evaluating it
    # again: the same numbers, so the same estimate as with the values dropped. With
    # float32 warm starts the cached values are reusable when the cached network is a
    # float32 one (an earlier warm start), and the kept iterate is certified in float64.
    from roacompare.estimators.neural import network

    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    near = K * [[1.03, 0.98]]
    chain = [K] if warm_dtype == "float64" else [K, K * [[1.01, 0.995]]]
    half = (grid.n_points + 1) // 2
    grid_evals = []
    real = network.NetworkFunction.__call__

    def counting(self, x):
        grid_evals[-1] += len(x) == half
        return real(self, x)

    monkeypatch.setattr(network.NetworkFunction, "__call__", counting)
    runs = []
    for drop in (False, True):
        est = rc.get_estimator("neural", warm_dtype=warm_dtype, **FAST)
        grid_evals.append(0)
        for Kc in chain:
            est.estimate(system, Kc, grid)
        entry = list(est._cache._entries.values())[-1]
        assert entry.values is not None and entry.values[0] == grid.shape
        if drop:
            entry.values = None
        grid_evals.append(0)
        runs.append(est.estimate(system, near, grid))
    # warm estimates: one grid evaluation per growth iteration, plus the start's unless
    # reused, plus the float64 certificate of the kept float32 iterate
    extra = warm_dtype == "float32"
    a, b = runs
    n = a.diagnostics["outer_iters_run"]
    assert grid_evals[1::2] == [n + extra, n + 1 + extra]
    assert a.diagnostics["warm_started"] and b.diagnostics["warm_started"]
    assert np.array_equal(a.inside, b.inside) and a.level == b.level
    assert a.diagnostics["counts"] == b.diagnostics["counts"]


def test_warm_dtype():
    # warm_dtype changes only the warm starts: the cold estimate is the same, and a warm
    # start in float64 trains as the cold start does (and reuses the cached V values).
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    near = K * [[1.04, 0.98]]
    a, b = rc.get_estimator("neural", **FAST), rc.get_estimator("neural", warm_dtype="float64", **FAST)
    ca, cb = a.estimate(system, K, grid), b.estimate(system, K, grid)
    assert np.array_equal(ca.inside, cb.inside) and ca.level == cb.level
    wa, wb = a.estimate(system, near, grid), b.estimate(system, near, grid)
    assert wa.diagnostics["warm_started"] and wb.diagnostics["warm_started"]
    assert "proxy_count" in wa.diagnostics and "proxy_count" not in wb.diagnostics
    assert wa.status == wb.status == "ok"
    # A second warm start from the float32 network (history: K, near): deterministic.
    c = rc.get_estimator("neural", **FAST)
    c.estimate(system, K, grid)
    c.estimate(system, near, grid)
    a2, c2 = a.estimate(system, near * 1.02, grid), c.estimate(system, near * 1.02, grid)
    assert np.array_equal(a2.inside, c2.inside) and a2.level == c2.level


def test_cold_training_is_shared_by_grid_and_verified_instances(monkeypatch):
    # The trainer ranks iterates in grid mode for "verified" too: a verified scorer after
    # a grid-mode one on the same gain (the comparison's order) reuses its training, and
    # the result is what training again gives.
    from roacompare.estimators.neural import estimator as module
    from roacompare.estimators.neural.trainer import Trainer
    from roacompare.plugin import ModeHandoff

    calls = []
    run = Trainer.run
    monkeypatch.setattr(Trainer, "run", lambda self, *a, **k: calls.append(1) or run(self, *a, **k))
    monkeypatch.setattr(module, "_COLD", ModeHandoff())
    s = rc.get_system("pendulum_a")
    grid = rc.StateGrid(s, 21)
    K = rc.lqr_gain(s)
    a = rc.get_estimator("neural", **FAST).estimate(s, K, grid)
    b = rc.get_estimator("neural", certifier="verified", **FAST).estimate(s, K, grid)
    assert len(calls) == 1 and b.diagnostics["grid_level"] == a.level
    # the same mode again trains again (so repeated-estimate checks stay checks)
    again = rc.get_estimator("neural", **FAST).estimate(s, K, grid)
    assert len(calls) == 2 and again.level == a.level and np.array_equal(again.inside, a.inside)
    rc.get_estimator("neural", **{**FAST, "seed": 1}).estimate(s, K, grid)  # another training
    assert len(calls) == 3
    fresh = rc.get_estimator("neural", certifier="verified", **FAST)
    fresh.clear_cache()  # also forgets the process-wide memo: the verified estimate trains
    fresh.estimate(s, K, grid)
    assert len(calls) == 4


def test_pretraining_is_kept_per_process(monkeypatch):
    # The reference pre-training does not depend on the gain or the instance: a fresh
    # instance's cold estimate reuses the process's pre-trained network (no pre-training
    # step) and gets exactly what pre-training itself gives; clear_cache forgets it.
    from roacompare.estimators.neural import trainer as module

    steps = []
    sgd = module._sgd_step
    monkeypatch.setattr(module, "_sgd_step", lambda *a, **k: steps.append(1) or sgd(*a, **k))
    s = rc.get_system("pendulum_a")
    grid = rc.StateGrid(s, 21)
    K = rc.lqr_gain(s)
    first = rc.get_estimator("neural", **FAST)
    first.clear_cache()
    a = first.estimate(s, K, grid)
    trained = len(steps)
    b = rc.get_estimator("neural", **FAST).estimate(s, 1.05 * K, grid)
    assert len(steps) - trained == trained - FAST["pretrain_steps"]  # only the gain's own training
    fresh = rc.get_estimator("neural", **FAST)
    fresh.clear_cache()
    c = fresh.estimate(s, 1.05 * K, grid)
    assert len(steps) - trained == 2 * trained - FAST["pretrain_steps"]  # pre-trained again
    assert b.level == c.level and np.array_equal(b.inside, c.inside)
    assert b.diagnostics["pretrain_loss"] == c.diagnostics["pretrain_loss"] == a.diagnostics["pretrain_loss"]


def test_warm_patience_stops_a_gain_and_leaves_the_others_as_they_were():
    # Two warm starts in one stack, 4 warm iterations: a converged network far from its
    # gain, whose iterates certify less than its start, and an early one that grows once
    # and then does not. Patience 2 stops the first after 2 iterates and the second after
    # 3 (the count of iterates since the largest count restarts at an improvement); the
    # first leaves the stack while the second trains on, bit for bit as with no patience
    # (the same history as far as it goes) and as each alone.
    from roacompare.estimators.neural.config import NeuralConfig
    from roacompare.estimators.neural.network import resolve_device
    from roacompare.estimators.neural.trainer import Trainer

    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    # gains far apart: their successors differ where the decrease term is active
    loops = [rc.ClosedLoop(system, K * [[2.0, 0.6]]), rc.ClosedLoop(system, K * [[1.1, 0.9]])]
    cpu = resolve_device("cpu")
    params = rc.get_estimator("neural", **FAST).get_params()
    iters = 4

    def cold(outer_iters):
        cfg = NeuralConfig(**{**params, "outer_iters": outer_iters})
        return Trainer(cfg, system, [rc.ClosedLoop(system, K)], grid, cpu).run()[0].weights

    starts = [cold(12), cold(3)]

    def warm(patience, idx):
        cfg = NeuralConfig(**{**params, "dtype": "float32", "warm_patience": patience, "warm_iters": iters})
        return Trainer(cfg, system, [loops[i] for i in idx], grid, cpu).run([starts[i] for i in idx])

    def runs(rs):
        return [r.diagnostics["outer_iters_run"] for r in rs]

    def history(r):
        return json.loads(r.diagnostics["counts"])

    none, two = warm(None, [0, 1]), warm(2, [0, 1])
    alone = warm(2, [0]) + warm(2, [1])
    c0, c1 = counts = [history(r) for r in none]
    assert max(c0[1:]) < c0[0] and c1[0] < c1[1] >= max(c1[2:]), counts  # the two cases
    assert runs(none) == [iters] * 2 and runs(two) == [2, 3]
    assert [_patience_stop(c, 2, iters) for c in counts] == [2, 3]
    assert [history(r) for r in two] == [c0[:3], c1[:4]]

    def same(a, b, diagnostics=True):
        return (
            a.level == b.level
            and np.array_equal(a.inside, b.inside)
            and (not diagnostics or repr(a.diagnostics) == repr(b.diagnostics))
            and all(np.array_equal(u, v) for u, v in zip(a.kernels, b.kernels))
        )

    # the second gain kept its first iterate either way: the same network and set
    assert none[1].diagnostics["kept_iter"] == two[1].diagnostics["kept_iter"] == 1
    assert same(two[1], none[1], diagnostics=False)
    assert all(same(a, b) for a, b in zip(two, alone))
    one = warm(1, [0, 1])
    assert runs(one) == [1, 2] and [history(r) for r in one] == [c0[:2], c1[:3]]
