"""Tests of the ``neural`` estimator's certified sets: against quadratic and sampling, states
inside converge, ``contains`` and the Lyapunov function, the certifier front end, the
lipschitz certifier, and the public conformance suite.

The default (faithful) estimate is trained once per module (``reference_estimates``); the
251-point figures come from ``benchmarks/bench_neural.py``.
"""

import dataclasses
import importlib.util

import numpy as np
import pytest
from _neural_helpers import FAST

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402
from roacompare import plugin  # noqa: E402


@pytest.fixture(scope="module")
def pendulum():
    system = rc.get_system("pendulum_a")
    return system, rc.StateGrid(system, 61), rc.lqr_gain(system)


@pytest.fixture(scope="module")
def reference_estimates(pendulum):
    """Default (faithful) hyperparameters at K_LQR, next to quadratic and sampling."""
    system, grid, K = pendulum
    est = rc.get_estimator("neural").estimate(system, K, grid)
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    samp = rc.get_estimator("sampling").estimate(system, K, grid)
    return est, quad, samp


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
    Vn = est.lyapunov(plugin.rk4_step(system, grid.points, K))
    assert rc.certify_values(V, Vn, grid).level == est.level


def test_certifier_front_end_changes_nothing(monkeypatch):
    # V is even (tanh, no biases) and the pendulum's closed loop odd: the certifier front
    # end evaluates V and V(Phi) on half the grid, successors only up to the first failing
    # level, and repairs near-threshold points. The estimate must be the one of the plain
    # full evaluation.
    from roacompare.estimators.neural import trainer

    system = rc.get_system("pendulum_a")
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
        return dataclasses.replace(rc.certify_values(Vx, Vn, grid, mode=mode), values=Vx, next_values=Vn)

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

    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    est = rc.get_estimator("neural", certifier="lipschitz", **FAST).estimate(system, K, grid)
    assert est.status == "ok", est.message
    X = grid.points
    Xn = plugin.rk4_step(system, X, K)
    V, Vn = est.lyapunov(X), est.lyapunov(Xn)
    grads = _network_gradients(est.lyapunov.kernels, X, system.scale)
    # The autograd gradients are those of the returned V (central differences).
    h = 1e-6
    fd = np.stack([(est.lyapunov(X + h * e) - est.lyapunov(X - h * e)) / (2 * h) for e in np.eye(2)], -1)
    assert np.allclose(grads, fd, rtol=1e-5, atol=1e-8)
    # The reported level is the shared certifier's lipschitz level with those gradients.
    kw = {"next_states": Xn} if "next_states" in inspect.signature(rc.certify_values).parameters else {}
    ref = rc.certify_values(V, Vn, grid, mode="lipschitz", gradients=grads, **kw)
    assert np.isclose(ref.level, est.level, rtol=1e-9, atol=1e-15)
    assert np.isclose(ref.lipschitz_v, est.diagnostics["lipschitz_v"], rtol=1e-9)
    # Margins only shrink the set: the plain grid check of the same V certifies more.
    assert rc.certify_values(V, Vn, grid, mode="grid").level >= est.level
    samp = rc.get_estimator("sampling").estimate(system, K, grid)
    assert not (est.inside & ~samp.inside).any()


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
