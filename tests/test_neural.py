"""Tests of the ``neural`` estimator (Lyapunov neural network, Richards et al. 2018).

Small grids and shortened training keep this file fast; the 251-point figures come from
``benchmarks/bench_neural.py``.
"""

import dataclasses
import importlib.util
import json
import pickle
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402

# Shortened training for the tests that check mechanics rather than quality.
FAST = dict(pretrain_steps=60, outer_iters=4, inner_steps=5, batch_size=300, pretrain_batch=300)
FAST_WARM_ITERS = 3  # the default warm_iters


def _patience_stop(counts, patience, iters):
    """The outer iterations a warm start with ``warm_patience`` runs, read off its history
    of certified counts: it stops after ``patience`` iterates in a row without a new best."""
    best, stale = counts[0], 0
    for k, c in enumerate(counts[1:], 1):
        best, stale = (c, 0) if c > best else (best, stale + 1)
        if stale >= patience:
            return k
    return iters


@pytest.fixture(scope="module")
def pendulum():
    system = rc.benchmark("pendulum_a")
    return system, rc.StateGrid(system, 61), rc.lqr_gain(system)


@pytest.fixture(scope="module")
def reference_estimates(pendulum):
    """Default (faithful) hyperparameters at K_LQR, next to quadratic and sampling."""
    system, grid, K = pendulum
    est = rc.get_estimator("neural").estimate(system, K, grid)
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    samp = rc.get_estimator("sampling").estimate(system, K, grid)
    return est, quad, samp


def test_registered_with_capabilities():
    cls = rc.estimator_class("neural")
    assert cls.__name__ == "NeuralEstimator"
    assert cls.certified and cls.supports_batch and cls.supports_device and cls.stochastic
    assert cls.required_modules == ("torch",)
    assert "seed" in cls.param_names() and "device" in cls.param_names()


def test_faithful_defaults():
    p = rc.get_estimator("neural").get_params()
    assert tuple(p["layers"]) == (64, 64, 64) and p["activation"] == "tanh" and p["eps"] == 1e-8
    assert p["dtype"] == "float64" and p["initial_radius"] == 0.1
    assert (p["pretrain_steps"], p["pretrain_lr"], p["pretrain_batch"]) == (300, 0.1, 1000)
    assert (p["outer_iters"], p["inner_steps"], p["lr"], p["batch_size"]) == (20, 10, 5e-3, 1000)
    # the gap horizon comes from the system's neural_horizon hint (the reference's 100
    # unless the system says otherwise)
    assert (p["level_multiplier"], p["horizon"], p["decrease_weight"]) == (1.3, None, 1000.0)
    assert p["classifier_level"] == 1.0 and p["pretrain_target"] == "reference"
    # Warm starts (the in-loop cost of a swarm) train in float32, certified in float64.
    assert p["warm_dtype"] == "float32" and p["warm_iters"] == 3
    # and stop after an iterate that does not enlarge the set
    assert p["warm_patience"] == 1


def _pretrain_mae(system, grid, K, **kw):
    """Mean absolute error of the pre-trained V against the reference target 0.1 |z|^2
    on the grid points of the initial safe set, and the estimate's diagnostics."""
    est = rc.get_estimator("neural", outer_iters=0, **kw).estimate(system, K, grid)
    z = grid.points * (1.0 / system.scale)  # the estimator's own scaling, bit for bit
    ball = np.linalg.norm(z, axis=1) <= 0.1
    return float(np.mean(np.abs(est.lyapunov(grid.points[ball]) - 0.1 * np.sum(z[ball] ** 2, axis=1)))), est


def test_reference_pretraining_fits_its_target():
    s = rc.benchmark("pendulum_b")  # physical units: the target lives in z = x / scale
    grid = rc.StateGrid(s, 41)
    K = rc.lqr_gain(s)
    before, _ = _pretrain_mae(s, grid, K, pretrain_steps=0)
    after, est = _pretrain_mae(s, grid, K)
    lqr, est_lqr = _pretrain_mae(s, grid, K, pretrain_target="lqr")
    assert after < 0.2 * before and after < lqr
    d = est.diagnostics
    assert d["pretrain_points"] == int(np.sum(np.linalg.norm(grid.points * (1.0 / s.scale), axis=1) <= 0.1)) > 1
    assert abs(d["pretrain_loss"] - after) < 0.5 * after + 1e-6  # the loss is this MAE (on batches)
    assert "pretrain_points" not in est_lqr.diagnostics
    # the reference target does not depend on the gain: another gain, the same network
    _, other = _pretrain_mae(s, grid, 1.1 * K)
    x = grid.points[::7]
    assert np.array_equal(other.lyapunov(x), est.lyapunov(x))


def test_gap_horizon_from_the_system_hint():
    for name, horizon in (("pendulum_a", 100), ("aircraft_pitch", 1000)):
        s = rc.benchmark(name)
        assert s.hint("neural_horizon") == horizon
        grid = rc.StateGrid(s, 9 if s.n_states == 3 else 21)
        kw = dict(outer_iters=1, pretrain_steps=5, layers=(8, 8))
        est = rc.get_estimator("neural", **kw).estimate(s, rc.lqr_gain(s), grid)
        assert est.diagnostics["horizon"] == horizon
        est = rc.get_estimator("neural", horizon=7, **kw).estimate(s, rc.lqr_gain(s), grid)
        assert est.diagnostics["horizon"] == 7


def test_package_and_estimator_do_not_import_torch():
    # The registry lists and constructs estimators on machines without torch; only an
    # estimate imports the network and the trainer.
    code = (
        "import sys, roacompare as rc; from roacompare.estimators.neural import NeuralEstimator; "
        "NeuralEstimator(layers=[8, 8]); rc.estimator_class('neural'); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


def test_config_is_frozen_and_normalized():
    from roacompare.estimators.neural.config import NeuralConfig

    est = rc.get_estimator("neural", layers=[8, 16])
    assert est.layers == [8, 16]  # the hyperparameter is stored unchanged
    cfg = NeuralConfig(**est.get_params())
    assert cfg.layers == (8, 16) and cfg.certifier == "grid"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0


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


def test_larger_than_quadratic_and_inside_sampling(pendulum, reference_estimates):
    est, quad, samp = reference_estimates
    assert est.status == rc.Status.OK and est.certified, est.message
    # The reference's point: far more of the ROA than the LQR quadratic (measured about
    # 3x on this grid).
    assert est.count >= 2 * quad.count, (est.count, quad.count)
    extra = est.inside & ~samp.inside
    assert not extra.any(), f"{int(extra.sum())} certified grid points fail in simulation"
    assert est.count >= 0.4 * samp.count, (est.count, samp.count)


def test_states_inside_converge(pendulum, reference_estimates):
    system, grid, K = pendulum
    est = reference_estimates[0]
    rng = np.random.default_rng(3)
    lo, hi = system.domain
    x = lo + (hi - lo) * rng.random((20000, 2))
    x0 = x[est.contains(x)][:300]
    assert len(x0) >= 100
    traj = rc.ClosedLoop(system, K).simulate(x0, 1500)
    assert np.all(system.in_domain(traj)), "a state inside the certified set leaves the domain"
    final = np.linalg.norm(traj[-1] / system.scale, axis=1)
    assert final.max() < 0.02, final.max()
    # V decreases along the simulated trajectories (the certificate's content).
    V = est.lyapunov(traj[:50])
    assert np.all(np.diff(V, axis=0) < 0)


def test_contains_and_lyapunov(pendulum, reference_estimates):
    system, grid, K = pendulum
    est = reference_estimates[0]
    assert np.array_equal(est.contains(grid.points), est.inside)
    assert est.contains(np.zeros(2))[0]
    assert not est.contains(np.array([[1.5, 0.0], [0.0, -1.2]])).any()  # outside the domain
    V = est.lyapunov(grid.points)
    assert V[grid.origin_index] == 0.0 and np.all(V[np.arange(len(V)) != grid.origin_index] > 0)
    assert np.array_equal(est.inside, V < est.level)
    # The certificate is the shared certifier's, recomputed from the returned V.
    Vn = est.lyapunov(rc.rk4_step(system, grid.points, K))
    assert rc.certify(V, Vn, grid).level == est.level


def test_growth_objective_by_hand():
    import torch

    from roacompare.estimators.neural.trainer import _balanced_weights, _growth_objective

    y = np.array([[True, True, True, False]])
    w = _balanced_weights(y)
    assert np.allclose(w, [[4 / 3, 4 / 3, 4 / 3, 4.0]])  # each class weighs the same in total
    V = torch.tensor([[0.5, 2.0, 0.8, 0.25]], dtype=torch.float64, requires_grad=True)
    Vn = torch.tensor([[0.4, 2.2, 0.7, 1.0]], dtype=torch.float64)
    obj = _growth_objective(
        V,
        Vn,
        torch.tensor(y, dtype=torch.float64),
        torch.tensor(w),
        1.0,
        10.0,
        1e-8,
        torch.ones(1, 4, dtype=torch.float64),
        4,
    )
    # hinge: inside 0.5 and 0.8 below c fine, inside 2.0 above c by 1, outside 0.25
    # below c by 0.75; decrease: inside 2.0 -> 2.2 grows by 0.2 (relative 0.1).
    expected = (4 / 3 * 1.0 + 4.0 * 0.75 + 10.0 * 0.2 / (2.0 + 1e-8)) / 4
    assert np.isclose(obj.item(), expected)
    (g,) = torch.autograd.grad(obj.sum(), V)
    # d/dV: inside above c pushed down (+w/4), outside below c pushed up (-w/4); the
    # decrease term's denominator is not differentiated: -lambda / (V + eps) / 4.
    assert np.allclose(g.numpy(), [[0.0, (4 / 3 - 10.0 / 2.0) / 4, 0.0, -1.0]])


def test_sgd_step_equals_the_mean_over_the_draws():
    # The trainer evaluates a step's draws at their distinct points weighted by their
    # draws; one step must move every gain's network as plain SGD on the mean over the B
    # draws does (the reference's step), gains of different padded lengths included.
    import dataclasses

    import torch

    from roacompare.estimators.neural.config import NeuralConfig
    from roacompare.estimators.neural.trainer import Trainer, _balanced_weights, _pad

    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    loops = [rc.ClosedLoop(system, K * f) for f in (1.0, 1.2, 0.9)]
    est = rc.get_estimator("neural", **FAST)
    cfg = dataclasses.replace(
        NeuralConfig(**est.get_params()), inner_steps=1, batch_size=400, classifier_level="current"
    )  # the levels below are used
    tr = Trainer(cfg, system, loops, grid, torch.device("cpu"))
    params = tr.net.initial(3, 0)
    with torch.no_grad():  # distinct networks per gain
        for j, p in enumerate(params):
            p += 0.05 * torch.as_tensor(np.random.default_rng(j).standard_normal(p.shape))
    start = [p.detach().clone() for p in params]
    rng = np.random.default_rng(5)
    N = grid.n_points
    sets = [np.sort(rng.choice(N, m, replace=False)) for m in (30, 150, 600)]  # 64, 192, 400 padded
    labels = [rng.random(len(t)) < 0.6 for t in sets]
    c = np.array([0.05, 0.2, 0.5])
    state = tr.rng.bit_generator.state
    tr._sgd(params, sets, labels, c)
    # the reference: mean over the draws, every term differentiated
    tr.rng.bit_generator.state = state
    B = cfg.batch_size
    u = tr.rng.random(B)
    naive = [q.clone().requires_grad_(True) for q in start]
    Ws = tr.net.kernels(naive)
    total = 0
    for g, (t, lab) in enumerate(zip(sets, labels)):
        pick = np.minimum((u * len(t)).astype(np.int64), len(t) - 1)
        x = torch.as_tensor(tr.X[t[pick]])
        xn = torch.as_tensor(tr.Xn[g][t[pick]])
        yb = lab[pick]
        Wg = [W[g : g + 1] for W in Ws]
        V, Vn = tr.net.forward(Wg, x[None])[0], tr.net.forward(Wg, xn[None])[0]
        yt = torch.as_tensor(yb, dtype=torch.float64)
        hinge = torch.clamp(-(2 * yt - 1) * (c[g] - V), min=0.0)
        dec = yt * torch.clamp(Vn - V, min=0.0) / (V.detach() + cfg.eps)
        total = total + (torch.as_tensor(_balanced_weights(yb[None])[0]) * hinge + cfg.decrease_weight * dec).mean()
    grads = torch.autograd.grad(total, naive)
    for p, q, gr in zip(params, start, grads):
        assert torch.allclose(p.detach(), q - cfg.lr * gr, rtol=1e-10, atol=1e-13)
    assert not all(torch.equal(p.detach(), q) for p, q in zip(params, start))  # it moved
    # and bit for bit what each gain's step alone gives (its arithmetic is its own)
    for g in range(3):
        alone = Trainer(cfg, system, loops[g : g + 1], grid, torch.device("cpu"))
        alone.rng.bit_generator.state = state
        mine = [q[g : g + 1].clone() for q in start]
        alone._sgd(mine, sets[g : g + 1], labels[g : g + 1], c[g : g + 1])
        assert all(torch.equal(p[g : g + 1].detach(), q.detach()) for p, q in zip(params, mine)), g
    # padding: the first entry repeated with no draws, to a multiple of 64 within B
    pts, cnt = _pad(np.array([4, 7, 9]), np.array([2, 1, 5]), batch=100)
    assert len(pts) == 64 and pts[3:].tolist() == [4] * 61 and cnt.sum() == 8 and not cnt[3:].any()
    assert len(_pad(np.arange(100), np.ones(100, int), batch=100)[0]) == 100


def test_same_seed_same_network_and_estimate():
    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    a = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    b = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    c = rc.get_estimator("neural", seed=1, **FAST).estimate(system, K, grid)
    assert all(np.array_equal(u, v) for u, v in zip(a.lyapunov.kernels, b.lyapunov.kernels))
    assert np.array_equal(a.inside, b.inside) and a.level == b.level
    assert not np.array_equal(a.lyapunov.kernels[-1], c.lyapunov.kernels[-1])


def test_batch_matches_single_and_warm_start():
    system = rc.benchmark("pendulum_a")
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


@pytest.mark.parametrize("part_min, numpy_tanh", [(None, True), (64, False)])
def test_threads_change_nothing_bit_for_bit(monkeypatch, part_min, numpy_tanh):
    # An estimate's threads (torch's, and the row-parallel V on the grid and gap
    # rollouts) change no result: a grid whose half has more than 2 x ROW_PART_MIN points,
    # so the certificate's V is split, and batches whose tensors exceed torch's grain
    # size, so its kernels run on 2 threads; with parts of 64 rows the gap rollouts (a
    # few hundred states here) and the lazy successors are split too; at 2 threads each
    # batch's two gains are trained one per thread (each_on_a_thread), cold and warm.
    # With numpy's tanh and with torch's, whichever this machine uses.
    from roacompare.estimators.neural import network

    monkeypatch.setattr(network, "NUMPY_TANH", {"float64": numpy_tanh, "float32": numpy_tanh})

    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 141)
    assert (grid.n_points + 1) // 2 >= 2 * network.ROW_PART_MIN
    if part_min is not None:
        monkeypatch.setattr(network, "ROW_PART_MIN", part_min)
    K = rc.lqr_gain(system)
    Ks = np.stack([K, K * [[1.6, 0.6]]])  # farther apart than warm_radius: two leaders
    cfg = dict(FAST, batch_size=1000, pretrain_batch=1000)
    runs = []
    for threads in (1, 2):
        est = rc.get_estimator("neural", threads=threads, **cfg)
        cold = est.estimate_batch(system, Ks, grid)
        warm = est.estimate_batch(system, Ks * [[1.03, 0.98]], grid)
        assert not any(c.diagnostics["warm_started"] for c in cold)
        assert all(w.diagnostics["warm_started"] for w in warm)
        runs.append(cold + warm)
    for a, b in zip(*runs):
        assert a.level == b.level and np.array_equal(a.inside, b.inside)
        assert all(np.array_equal(u, v) for u, v in zip(a.lyapunov.kernels, b.lyapunov.kernels))


@pytest.mark.parametrize("numpy_tanh", [True, False])
def test_tanh_is_numpys_or_torchs_as_chosen(monkeypatch, numpy_tanh):
    # NUMPY_TANH picks, per dtype, whose tanh V and the training's forward use (numpy's
    # where its loops are the faster, torch's on AVX2): the values are that library's,
    # bit for bit, across torch's blocks and for an input that is not contiguous.
    import torch

    from roacompare.estimators.neural import network

    monkeypatch.setattr(network, "NUMPY_TANH", {"float64": numpy_tanh, "float32": numpy_tanh})
    rng = np.random.default_rng(0)
    act = network._NP_ACTIVATIONS[torch.tanh]
    for dtype in (np.float64, np.float32):
        z = (3 * rng.standard_normal((3 * network._TORCH_TANH_BLOCK // 64 + 5, 64))).astype(dtype)
        by_numpy, by_torch = np.tanh(z), torch.tanh(torch.from_numpy(z)).numpy()
        assert not np.array_equal(by_numpy, by_torch)  # else this test could not tell
        want = by_numpy if numpy_tanh else by_torch
        out = z.copy()
        assert act(out, out) is out and np.array_equal(out, want)
        if not numpy_tanh:
            res = np.empty((len(z), 32), dtype)
            act(z[:, ::2], res)
            assert np.array_equal(res, want[:, ::2])
    x = torch.as_tensor(rng.uniform(-1, 1, (2, 300, 2)))
    Ws = [torch.as_tensor(rng.standard_normal((64, 2))), torch.as_tensor(rng.standard_normal((64, 64)) / 8)]
    ref = x
    for W in Ws:
        h = ref @ W.transpose(-1, -2)
        ref = torch.from_numpy(np.tanh(h.numpy())) if numpy_tanh else torch.tanh(h)
    assert torch.equal(network._phi_sq(x, Ws, torch.tanh), (ref * ref).sum(-1))


def test_row_parallel_splits_rows_and_restores_threads():
    import torch
    from threadpoolctl import threadpool_info

    from roacompare.estimators.neural import network

    def blas():
        return sorted(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")

    n = 2 * network.ROW_PART_MIN + 3
    before, torch_before = blas(), torch.get_num_threads()
    seen = []
    with network.cpu_threads(2):
        assert torch.get_num_threads() == 2
        assert set(blas()) == {1}  # BLAS on one thread while the estimate runs
        network.row_parallel(lambda a, b: seen.append((a, b)), n)
        network.row_parallel(lambda a, b: seen.append((a, b)), n - 10)  # too few for two parts
    edge = n // 2 // network.ROW_ALIGN * network.ROW_ALIGN  # parts start aligned
    assert sorted(seen) == sorted([(0, n - 10), (0, edge), (edge, n)]) and edge != n // 2
    assert blas() == before and torch.get_num_threads() == torch_before
    # V by rows on two threads is V on one, bit for bit
    system = rc.benchmark("pendulum_a")
    V = rc.get_estimator("neural", **FAST).estimate(system, rc.lqr_gain(system), rc.StateGrid(system, 31)).lyapunov
    x = np.random.default_rng(0).uniform(-1, 1, (n, 2))
    one = V(x)
    with network.cpu_threads(2):
        two = V(x)
    with network.cpu_threads(1):
        single = V(x)
    assert np.array_equal(one, two) and np.array_equal(one, single)
    with network.cpu_threads("auto"):
        assert torch.get_num_threads() == max(1, max(before))


def test_v_by_numpy_runs_on_one_blas_thread_whoever_calls_it(monkeypatch):
    # A threaded BLAS product splits its rows where it likes, and a row's kernel (so its
    # rounding) may depend on where it sits in a call: V by numpy always runs with BLAS on
    # one thread, so a user's V(x) is the certificate's V at the same state.
    from threadpoolctl import threadpool_limits

    from roacompare.estimators.neural import network

    system = rc.benchmark("pendulum_a")
    V = rc.get_estimator("neural", **FAST).estimate(system, rc.lqr_gain(system), rc.StateGrid(system, 21)).lyapunov

    def numpy_blas():
        # the BLAS libraries loaded with numpy (the module's controller; scipy may load
        # another one later, which V does not use)
        return sorted(i["num_threads"] for i in network._blas_pools().info())

    seen = []
    real = network.row_parallel

    def spy(fn, n):
        seen.append(numpy_blas())
        return real(fn, n)

    monkeypatch.setattr(network, "row_parallel", spy)
    x = np.zeros((5, 2))
    with threadpool_limits(2, user_api="blas"):
        before = numpy_blas()  # 2 where a library can have 2
        V(x)
        with network.cpu_threads(2):
            V(x)
        after = numpy_blas()
    assert 2 in before and seen == [[1] * len(before)] * 2 and after == before


def test_each_on_a_thread_shares_items_between_the_threads_where_rows_would_be_split():
    # The gains' certificates of a batch run one per thread where V on the grid would be
    # split between the threads anyway; inside an item row_parallel stays on its thread;
    # results come back in item order and the first failing item's exception is raised.
    import threading

    from roacompare.estimators.neural import network

    big = 2 * network.ROW_PART_MIN

    def item(i):
        rows = []
        network.row_parallel(lambda a, b: rows.append((a, b)), big)
        return i, threading.current_thread().name, rows

    with network.cpu_threads(2):
        shared = network.each_on_a_thread(item, range(4), rows=big)
        small = network.each_on_a_thread(item, range(3), rows=big - 1)
    assert [r[0] for r in shared] == [0, 1, 2, 3]
    assert all(name.startswith("roacompare-rows") and rows == [(0, big)] for _, name, rows in shared)
    main = threading.current_thread().name
    assert [r[0] for r in small] == [0, 1, 2] and all(name == main for _, name, _ in small)
    assert all(len(rows) == 2 for _, _, rows in small)  # split as without items
    one = network.each_on_a_thread(item, range(2), rows=big)  # one worker: in order, here
    assert all(name == main for _, name, _ in one)

    ran = []

    def failing(i):
        ran.append(i)
        if i in (1, 2):
            raise ValueError(f"item {i}")
        return i

    with network.cpu_threads(2), pytest.raises(ValueError, match="item 1"):
        network.each_on_a_thread(failing, range(4), rows=big)
    assert sorted(ran) == [0, 1, 2, 3]  # every call ended first

    # torch on one thread inside the items, restored afterwards
    import torch

    with network.cpu_threads(2):
        assert network.worker_threads() == 2
        inside = network.each_on_a_thread(
            lambda i: (torch.get_num_threads(), network.worker_threads()), range(2), rows=big
        )
        assert torch.get_num_threads() == 2
    assert inside == [(1, 1), (1, 1)] and network.worker_threads() == 1

    # a single item where rows are split: on this thread, its rows still split between
    # the threads, torch on one thread meanwhile (restored); below the split size torch
    # keeps its threads
    with network.cpu_threads(2):
        (single,) = network.each_on_a_thread(lambda i: (torch.get_num_threads(), item(i)), [0], rows=big)
        (unsplit,) = network.each_on_a_thread(lambda i: torch.get_num_threads(), [0], rows=big - 1)
        assert torch.get_num_threads() == 2
    threads, (_, name, rows) = single
    assert threads == 1 and name == main and len(rows) == 2 and unsplit == 2


def _rows_in_a_child(n):
    from roacompare.estimators.neural import network

    inherited = network._ROW_POOL is not None
    seen = []
    with network.cpu_threads(2):
        network.row_parallel(lambda a, b: seen.append((a, b)), n)
    return inherited, sorted(seen)


def test_row_parallel_in_a_forked_worker():
    # a runner's worker forked after the parent used the row threads gets threads of its
    # own (the parent's pool object has none in the child: work sent to it can hang)
    import multiprocessing

    from roacompare.estimators.neural import network

    n = 2 * network.ROW_PART_MIN
    halves = [(0, n // 2), (n // 2, n)]
    assert _rows_in_a_child(n)[1] == halves and network._ROW_POOL is not None
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_rows_in_a_child, (n,)).get(timeout=60) == (False, halves)


def test_batch_followers_warm_start_from_leaders_like_sequential_calls():
    # Within a batch, gains near an earlier cold-started ("leader") gain start from its
    # network: the batch gives exactly what one-after-another estimates give.
    system = rc.benchmark("pendulum_a")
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

    system = rc.benchmark("pendulum_a")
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

    system = rc.benchmark("pendulum_a")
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


def test_certifier_front_end_changes_nothing(monkeypatch):
    # V is even (tanh, no biases) and the pendulum's closed loop odd: the certifier front
    # end evaluates V and V(Phi) on half the grid, successors only up to the first failing
    # level, and repairs near-threshold points. The estimate must be the one of the plain
    # full evaluation.
    from roacompare.estimators.neural import trainer

    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    calls = []
    front_end = trainer.certify_lyapunov

    def spy(V, step, grid, **kw):
        calls.append(kw)
        return front_end(V, step, grid, **kw)

    monkeypatch.setattr(trainer, "certify_lyapunov", spy)
    fast = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    assert calls and all(kw["even"] and kw["mode"] == "grid" and kw["successors"] is not None for kw in calls)
    calls.clear()
    rc.get_estimator("neural", activation="leaky_relu", **FAST).estimate(system, K, grid)
    assert calls and not any(kw["even"] for kw in calls)  # leaky ReLU is not odd: V is not even

    def plain(V, step, grid, *, mode, successors, values=None, **kw):
        Vx, Vn = V(grid.points), V(successors)
        return dataclasses.replace(rc.certify(Vx, Vn, grid, mode=mode), values=Vx, next_values=Vn)

    monkeypatch.setattr(trainer, "certify_lyapunov", plain)
    plain_est = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    assert np.array_equal(fast.inside, plain_est.inside)
    assert fast.level == pytest.approx(plain_est.level, rel=1e-12)
    assert fast.diagnostics["counts"] == plain_est.diagnostics["counts"]


def _network_gradients(kernels, x, scale):
    """grad V at x by autograd through the stored layer weights (independent of the
    estimator's own evaluation code)."""
    import torch

    xt = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    z = xt / torch.tensor(scale)
    for W in kernels:
        z = torch.tanh(z @ torch.tensor(W).T)
    (g,) = torch.autograd.grad((z * z).sum(), xt)
    return g.numpy()


def test_lipschitz_certifier_uses_network_gradients():
    import inspect

    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    est = rc.get_estimator("neural", certifier="lipschitz", **FAST).estimate(system, K, grid)
    assert est.status == "ok", est.message
    X = grid.points
    Xn = rc.rk4_step(system, X, K)
    V, Vn = est.lyapunov(X), est.lyapunov(Xn)
    grads = _network_gradients(est.lyapunov.kernels, X, system.scale)
    # The autograd gradients are those of the returned V (central differences).
    h = 1e-6
    fd = np.stack([(est.lyapunov(X + h * e) - est.lyapunov(X - h * e)) / (2 * h) for e in np.eye(2)], -1)
    assert np.allclose(grads, fd, rtol=1e-5, atol=1e-8)
    # The reported level is the shared certifier's lipschitz level with those gradients.
    kw = {"next_states": Xn} if "next_states" in inspect.signature(rc.certify).parameters else {}
    ref = rc.certify(V, Vn, grid, mode="lipschitz", gradients=grads, **kw)
    assert np.isclose(ref.level, est.level, rtol=1e-9, atol=1e-15)
    assert np.isclose(ref.lipschitz_v, est.diagnostics["lipschitz_v"], rtol=1e-9)
    # Margins only shrink the set: the plain grid check of the same V certifies more.
    assert rc.certify(V, Vn, grid, mode="grid").level >= est.level
    samp = rc.get_estimator("sampling").estimate(system, K, grid)
    assert not (est.inside & ~samp.inside).any()


def test_classifier_level_option_changes_training():
    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    a = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    b = rc.get_estimator("neural", classifier_level="current", **FAST).estimate(system, K, grid)
    assert b.status == "ok" and b.count > 1
    assert not np.array_equal(a.lyapunov.kernels[-1], b.lyapunov.kernels[-1])


def test_three_states_and_float32():
    system = rc.benchmark("aircraft_pitch")
    grid = rc.StateGrid(system, 11)
    est = rc.get_estimator("neural", dtype="float32", **FAST).estimate(system, rc.lqr_gain(system), grid)
    assert est.status == "ok" and est.inside[grid.origin_index]
    assert np.array_equal(est.contains(grid.points), est.inside)


def test_float32_training_is_certified_in_float64():
    # A network trained in float32 is ranked by its float32 levels, and the kept iterate is
    # certified again in float64: the estimate is the float64 network's certificate.
    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    est = rc.get_estimator("neural", dtype="float32", **FAST).estimate(system, K, grid)
    assert est.status == "ok" and est.diagnostics["proxy_count"] > 1
    assert all(k.dtype == np.float64 for k in est.lyapunov.kernels)
    V = est.lyapunov(grid.points)
    assert V.dtype == np.float64 and np.array_equal(est.inside, V < est.level)
    Vn = est.lyapunov(rc.rk4_step(system, grid.points, K))
    assert rc.certify(V, Vn, grid).level == est.level
    # The float64 kernels come from the float32 free parameters (G1^T G1 + eps I in
    # float64, so the eps the float32 sum would lose is there).
    W = est.lyapunov.kernels[1][:64]
    assert np.linalg.matrix_rank(W) == 64
    f64 = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    assert "proxy_count" not in f64.diagnostics


def test_warm_dtype():
    # warm_dtype changes only the warm starts: the cold estimate is the same, and a warm
    # start in float64 trains as the cold start does (and reuses the cached V values).
    system = rc.benchmark("pendulum_a")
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


def test_diverged_training_is_a_failed_estimate():
    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 21)
    est = rc.get_estimator("neural", lr=1e200, **FAST).estimate(system, rc.lqr_gain(system), grid)
    assert est.status == "failed" and "diverged" in est.message and est.count == 0


@pytest.mark.parametrize(
    "kw, word",
    [
        (dict(layers=(64, 32)), "non-decreasing"),
        (dict(layers=()), "layers"),
        (dict(layers="64"), "layers"),
        (dict(activation="relu"), "activation"),
        (dict(dtype="float16"), "dtype"),
        (dict(warm_dtype="float16"), "warm_dtype"),
        (dict(warm_patience=0), "warm_patience"),
        (dict(warm_patience=1.5), "warm_patience"),
        (dict(warm_patience=True), "warm_patience"),
        (dict(level_multiplier=1.0), "level_multiplier"),
        (dict(lr=-1.0), "lr"),
        (dict(lr=float("nan")), "lr"),
        (dict(outer_iters=2.5), "outer_iters"),
        (dict(batch_size=0), "batch_size"),
        (dict(classifier_level="c_k"), "classifier_level"),
        (dict(certifier="exact"), "certifier"),
        (dict(keep="first"), "keep"),
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(device="gpu"), "device"),
        (dict(threads=0), "threads"),
        (dict(threads="all"), "threads"),
        (dict(warm_start="yes"), "warm_start"),
        (dict(boundary_outside=1), "boundary_outside"),
        (dict(pretrain_target="quadratic"), "pretrain_target"),
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(verify_budget=0), "verify_budget"),
    ],
)
def test_bad_hyperparameters(kw, word):
    with pytest.raises(ValueError, match=word):
        rc.get_estimator("neural", **kw)


def test_unknown_hyperparameter():
    with pytest.raises(TypeError):
        rc.get_estimator("neural", learning_rate=0.1)


def test_first_layer_narrower_than_state():
    system = rc.benchmark("aircraft_pitch")
    est = rc.get_estimator("neural", layers=(2, 8), **FAST).estimate(
        system, rc.lqr_gain(system), rc.StateGrid(system, 5)
    )
    assert est.status == "failed" and "narrower" in est.message


def test_device_selection():
    import torch

    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 21)
    K = rc.lqr_gain(system)
    auto = rc.get_estimator("neural", device="auto", **FAST).estimate(system, K, grid)
    assert auto.diagnostics["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        est = rc.get_estimator("neural", device="cuda", **FAST).estimate(system, K, grid)
        assert est.status == "ok"
    else:
        with pytest.raises(RuntimeError, match="CUDA"):
            rc.get_estimator("neural", device="cuda", **FAST).estimate(system, K, grid)


def test_pickles_without_its_cache():
    system = rc.benchmark("pendulum_a")
    grid = rc.StateGrid(system, 21)
    est = rc.get_estimator("neural", **FAST)
    est.estimate(system, rc.lqr_gain(system), grid)
    clone = pickle.loads(pickle.dumps(est))
    assert len(est._cache) == 1
    assert clone.get_params() == est.get_params() and len(clone._cache) == 0


# The conformance suite, on a CI-sized configuration (the shortened training still has
# to certify half of the cubic system's ROA and stay inside van_der_pol's).
CONFORMANCE = dict(pretrain_steps=100, outer_iters=6, inner_steps=10, batch_size=500, pretrain_batch=500)

try:
    from roacompare.testing import parametrize_with_checks
except ImportError:  # pragma: no cover - older framework without the suite
    parametrize_with_checks = None

if parametrize_with_checks is not None:
    from roacompare.estimators.neural import NeuralEstimator

    @parametrize_with_checks([NeuralEstimator(**CONFORMANCE)])
    def test_conformance(estimator, check):
        check(estimator)


def test_cold_training_is_shared_by_grid_and_verified_instances(monkeypatch):
    # The trainer ranks iterates in grid mode for "verified" too: a verified scorer after
    # a grid-mode one on the same gain (the comparison's order) reuses its training, and
    # the result is what training again gives.
    from roacompare.estimators.neural import estimator as module
    from roacompare.estimators.neural.trainer import Trainer

    calls = []
    run = Trainer.run
    monkeypatch.setattr(Trainer, "run", lambda self, *a, **k: calls.append(1) or run(self, *a, **k))
    monkeypatch.setattr(module, "_COLD", rc.ModeHandoff())
    s = rc.benchmark("pendulum_a")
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
    s = rc.benchmark("pendulum_a")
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

    system = rc.benchmark("pendulum_a")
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
