"""Tests of the ``neural`` estimator's training: pre-training and the growth objective, the
SGD step, determinism (seeds, threads bit for bit, row-parallel V, tanh dispatch), float32
training and diverged training.
"""

import importlib.util

import numpy as np
import pytest
from _neural_helpers import FAST

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402
from roacompare import plugin  # noqa: E402


def _pretrain_mae(system, grid, K, **kw):
    """Mean absolute error of the pre-trained V against the reference target 0.1 |z|^2
    on the grid points of the initial safe set, and the estimate's diagnostics."""
    est = rc.get_estimator("neural", outer_iters=0, **kw).estimate(system, K, grid)
    z = grid.points * (1.0 / system.scale)  # the estimator's own scaling, bit for bit
    ball = np.linalg.norm(z, axis=1) <= 0.1
    return float(np.mean(np.abs(est.lyapunov(grid.points[ball]) - 0.1 * np.sum(z[ball] ** 2, axis=1)))), est


def test_reference_pretraining_fits_its_target():
    s = rc.get_system("pendulum_b")  # physical units: the target lives in z = x / scale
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

    system = rc.get_system("pendulum_a")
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
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    a = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    b = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    c = rc.get_estimator("neural", seed=1, **FAST).estimate(system, K, grid)
    assert all(np.array_equal(u, v) for u, v in zip(a.lyapunov.kernels, b.lyapunov.kernels))
    assert np.array_equal(a.inside, b.inside) and a.level == b.level
    assert not np.array_equal(a.lyapunov.kernels[-1], c.lyapunov.kernels[-1])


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

    system = rc.get_system("pendulum_a")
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
    system = rc.get_system("pendulum_a")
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

    system = rc.get_system("pendulum_a")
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


def test_classifier_level_option_changes_training():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 31)
    K = rc.lqr_gain(system)
    a = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    b = rc.get_estimator("neural", classifier_level="current", **FAST).estimate(system, K, grid)
    assert b.status == "ok" and b.count > 1
    assert not np.array_equal(a.lyapunov.kernels[-1], b.lyapunov.kernels[-1])


def test_three_states_and_float32():
    system = rc.get_system("aircraft_pitch")
    grid = rc.StateGrid(system, 11)
    est = rc.get_estimator("neural", dtype="float32", **FAST).estimate(system, rc.lqr_gain(system), grid)
    assert est.status == "ok" and est.inside[grid.origin_index]
    assert np.array_equal(est.contains(grid.points), est.inside)


def test_float32_training_is_certified_in_float64():
    # A network trained in float32 is ranked by its float32 levels, and the kept iterate is
    # certified again in float64: the estimate is the float64 network's certificate.
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    est = rc.get_estimator("neural", dtype="float32", **FAST).estimate(system, K, grid)
    assert est.status == "ok" and est.diagnostics["proxy_count"] > 1
    assert all(k.dtype == np.float64 for k in est.lyapunov.kernels)
    V = est.lyapunov(grid.points)
    assert V.dtype == np.float64 and np.array_equal(est.inside, V < est.level)
    Vn = est.lyapunov(plugin.rk4_step(system, grid.points, K))
    assert rc.certify_values(V, Vn, grid).level == est.level
    # The float64 kernels come from the float32 free parameters (G1^T G1 + eps I in
    # float64, so the eps the float32 sum would lose is there).
    W = est.lyapunov.kernels[1][:64]
    assert np.linalg.matrix_rank(W) == 64
    f64 = rc.get_estimator("neural", **FAST).estimate(system, K, grid)
    assert "proxy_count" not in f64.diagnostics


def test_diverged_training_is_a_failed_estimate():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 21)
    est = rc.get_estimator("neural", lr=1e200, **FAST).estimate(system, rc.lqr_gain(system), grid)
    assert est.status == "failed" and "diverged" in est.message and est.count == 0
