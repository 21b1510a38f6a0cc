"""Verified mode of the ``neural`` estimator: the network's rigorous enclosures against
sampled values, autograd gradients and Hessians; the proved level against the grid level;
and an independent audit of every proved set by simulation on a finer integrator.

Shortened training and coarse grids keep this file fast (the point is the proof, not the
size); the 251-point figures come from the verified benchmark script.
"""

import importlib.util

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402
from roacompare.compare import invariance, sample_inside  # noqa: E402

# Shortened training (as tests/test_neural.py's FAST).
FAST = dict(pretrain_steps=60, outer_iters=4, inner_steps=5, batch_size=300, pretrain_batch=300)
#: Grids and training of the audited estimates: coarse 2-state grids; the aircraft's slow
#: closed loop needs its default grid and training for a network whose linearization
#: decreases (a short training leaves V increasing along a slow direction at the origin:
#: nothing can be proved there), so its proof is the longest.
CASES = {
    "pendulum_a": (61, FAST),
    "pendulum_b": (61, FAST),
    "vehicle_steering": (61, FAST),
    "van_der_pol": (61, FAST),
    "aircraft_pitch": (41, {}),
}
_CACHE = {}


def _verified(name):
    """The verified estimate at K_LQR and its estimator (cached per module)."""
    if name not in _CACHE:
        s = rc.get_system(name)
        K = rc.lqr_gain(s)
        points, kw = CASES[name]
        grid = rc.StateGrid(s, points)
        est = rc.get_estimator("neural", certifier="verified", **kw)
        _CACHE[name] = (s, K, grid, est, est.estimate(s, K, grid))
    return _CACHE[name]


# -- enclosures ---------------------------------------------------------------------------


def _network(n, scale, seed, noise=0.05):
    """A random network of the estimator's parametrization (perturbed Xavier weights)."""
    import torch

    from roacompare.estimators.neural.config import NeuralConfig
    from roacompare.estimators.neural.network import Parametrization, lyapunov_function

    config = NeuralConfig(**rc.get_estimator("neural").get_params())
    p = Parametrization(config, n, scale, torch.device("cpu"), dtype="float64")
    gen = torch.Generator().manual_seed(seed)
    params = [q + noise * torch.randn(q.shape, generator=gen, dtype=q.dtype) for q in p.initial(1, seed)]
    return lyapunov_function([W[0].numpy() for W in p.kernels(params)], config, scale)


def _torch_v(V):
    import torch

    def f(x):
        z = x * V.inv_scale
        for W in V.weights:
            z = torch.tanh(z @ W.T)
        return (z * z).sum(-1)

    return f


def _sampled(V, x):
    """V, grad V and the Hessian of V at states (..., n) by torch autograd (float64)."""
    import torch

    f = _torch_v(V)
    flat = torch.tensor(x.reshape(-1, x.shape[-1]), dtype=torch.float64)
    H = torch.func.vmap(torch.func.hessian(f))(flat).numpy().reshape(x.shape + (x.shape[-1],))
    return V(x), V.gradient(x), H


def _check_enclosures(V, scale, rng, m=300):
    """Every sampled value, gradient and Hessian lies in the enclosures of its box (points
    and widths from 0 to a tenth of the domain), the enclosures of small boxes are tight
    (a few times the sampled spread, where the natural interval extension through three
    64-unit layers is ~100 times it), and V(0), grad V(0) are exactly 0."""
    n = len(scale)
    c = rng.uniform(-0.8, 0.8, (m, n)) * scale
    w = rng.uniform(0, 1, (m, n)) * rng.choice([0.0, 1e-9, 1e-4, 1e-3, 1e-2, 0.1], (m, 1)) * scale
    lo, hi = c - w, c + w
    vlo, vhi = V.enclose(lo, hi)
    glo, ghi = V.gradient_enclose(lo, hi)
    Hlo, Hhi = V.hessian_enclose(lo, hi)
    assert vlo.shape == (m,) and glo.shape == (m, n) and Hlo.shape == (m, n, n)
    t = rng.uniform(0, 1, (24, m, n))
    t[0], t[1] = 0.0, 1.0  # the corners lo and hi
    x = lo + t * (hi - lo)
    v, g, H = _sampled(V, x)
    # the float evaluation of the samples rounds too (~1e-15 relative)
    assert np.all((vlo <= v + 1e-12 * (1 + np.abs(v))) & (v - 1e-12 * (1 + np.abs(v)) <= vhi))
    assert np.all((glo <= g + 1e-11 * (1 + np.abs(g))) & (g - 1e-11 * (1 + np.abs(g)) <= ghi))
    assert np.all((Hlo <= H + 1e-10 * (1 + np.abs(H))) & (H - 1e-10 * (1 + np.abs(H)) <= Hhi))
    assert np.all(Hlo == np.swapaxes(Hlo, -1, -2)) and np.all(vlo >= 0)
    small = (w.max(1) >= 1e-4 * scale.max()) & (w.max(1) <= 1e-2 * scale.max())

    def ratio(width, spread):
        return float(np.median((width / (spread + 1e-300))[small]))

    assert ratio(vhi - vlo, v.max(0) - v.min(0)) < 10
    assert ratio(ghi - glo, g.max(0) - g.min(0)) < 10
    assert ratio(Hhi - Hlo, H.max(0) - H.min(0)) < 10
    z = np.zeros((1, n))
    assert [np.all(b == 0) for b in V.gradient_enclose(z, z)] == [True, True]
    assert [np.all(b == 0) for b in V.enclose(z, z)] == [True, True]


@pytest.mark.parametrize("n", [2, 3])
def test_enclosures_of_a_random_network(n):
    rng = np.random.default_rng(n)
    scale = rng.uniform(0.3, 3.0, n)
    _check_enclosures(_network(n, scale, seed=n), scale, rng)


def test_enclosures_of_a_trained_network():
    s, _, _, _, ver = _verified("pendulum_a")
    _check_enclosures(ver.lyapunov, np.asarray(s.scale, float), np.random.default_rng(5))


def test_wide_boxes_bound_the_minimum_tightly():
    """A whole face of the domain (the certifier's containment bound): the lower bound
    holds every sampled value and lies within 1 % of the sampled minimum; the box about
    the origin holds V's exact minimum 0 and its Hessian holds the one at 0."""
    scale = np.array([1.0, 2.0])
    V = _network(2, scale, seed=11)
    lo = np.array([[-1.0, -2.0], [1.0, -2.0]])
    hi = np.array([[-1.0, 2.0], [1.0, 2.0]])
    vlo, vhi = V.enclose(lo, hi)
    x = lo[:, None] + np.linspace(0, 1, 20001)[None, :, None] * (hi - lo)[:, None]
    v = V(x)
    assert np.all(vlo <= v.min(1)) and np.all(v.max(1) <= vhi)
    assert np.all(vlo >= 0.99 * v.min(1))
    box = (-0.01 * scale[None], 0.01 * scale[None])  # (lo, hi)
    assert V.enclose(*box)[0][0] == 0.0
    Hlo, Hhi = V.hessian_enclose(*box)
    H0 = _sampled(V, np.zeros((1, 2)))[2]
    assert np.all((Hlo <= H0) & (H0 <= Hhi))
    # about the origin the second-order form is tight (V even: the odd derivatives vanish
    # there): its width shrinks with the square of the box, not linearly
    width = np.max(Hhi - Hlo)
    hlo2, hhi2 = V.hessian_enclose(0.5 * box[0], 0.5 * box[1])
    half = np.max(hhi2 - hlo2)
    assert width < 1e-2 * np.abs(H0).max() and width > 3 * half


def test_leaky_relu_has_no_verified_mode():
    from roacompare.verify import VerificationUnavailable

    with pytest.raises(ValueError, match="tanh"):
        rc.get_estimator("neural", certifier="verified", activation="leaky_relu")
    s = rc.get_system("pendulum_a")
    est = rc.get_estimator("neural", activation="leaky_relu", **FAST).estimate(s, rc.lqr_gain(s), rc.StateGrid(s, 31))
    with pytest.raises(VerificationUnavailable, match="tanh"):
        est.lyapunov.enclose(np.zeros((1, 2)), np.ones((1, 2)))


def test_declares_the_verified_mode():
    cls = rc.estimator_class("neural")
    assert "verified" in cls.certifier_modes
    V = _network(2, np.ones(2), seed=1)
    assert getattr(V, "convex", None) is not True  # not convex: the origin's component is reported


# -- the proof ----------------------------------------------------------------------------


def test_proved_level_on_pendulum_a():
    s, K, grid, est, ver = _verified("pendulum_a")
    est.certifier = "grid"  # the same instance: its cache must not answer this request
    grid_est = est.estimate(s, K, grid)
    est.certifier = "verified"
    assert est.estimate(s, K, grid).diagnostics.get("cached") is True  # and this one it does
    d = ver.diagnostics
    assert ver.ok and d["verified"] is True and d["cells_evaluated"] > 0
    # the same network: the verified mode trains and ranks in grid mode, then proves it
    assert d["grid_level"] == pytest.approx(grid_est.level, rel=1e-12)
    assert "cached" not in grid_est.diagnostics and "verified" not in grid_est.diagnostics
    assert 0 < ver.level <= d["grid_level"]
    assert ver.level >= 0.8 * d["grid_level"]
    assert d["limited_by"] in ("boundary", "decrease", "depth", "budget")
    # the proved component on the grid: inside the grid set, and what contains() says
    assert ver.count > 0 and not (ver.inside & ~grid_est.inside).any()
    assert d["proved_component"] == ver.count and d["grid_count"] == grid_est.count
    assert np.array_equal(ver.contains(grid.points), ver.inside)


@pytest.mark.parametrize("name", list(CASES))
def test_audit_of_the_proved_sets(name):
    """1e5 states uniform in the proved set, simulated with RK4 at tau/10 (input held over
    tau): none leaves the set {V < c} or the domain."""
    s, K, grid, _, ver = _verified(name)
    d = ver.diagnostics
    assert ver.ok and d["verified"] is True and ver.level > 0, (name, d)
    assert ver.level <= d["grid_level"] and ver.count > 0
    x = sample_inside(ver, s, 100_000, seed=0, tries=60, oversample=2)
    assert len(x) == 100_000
    left_set, left_domain, _ = invariance(s, K, ver.lyapunov, ver.level, x, steps=5, substeps=10)
    assert int(left_set.sum()) == 0 and int(left_domain.sum()) == 0


def test_verify_budget_lowers_the_level_never_claims_more():
    s, K, grid, _, ver = _verified("pendulum_a")
    small = rc.get_estimator("neural", certifier="verified", verify_budget=50, **FAST).estimate(s, K, grid)
    d = small.diagnostics
    # the same network (the memo of cold trainings or a new training: identical) and a proof
    # that stopped at its budget: a smaller level, every proved grid point proved before
    assert d["grid_level"] == ver.diagnostics["grid_level"]
    # (the budget bounds the splitting: the first pass over the grid's cells always runs)
    assert d["cells_evaluated"] < ver.diagnostics["cells_evaluated"] and d["limited_by"] == "budget"
    assert small.level < ver.level and not (small.inside & ~ver.inside).any()
    with pytest.raises(ValueError, match="verify_budget"):
        rc.get_estimator("neural", verify_budget=0)


def test_enclosure_of_boxes_too_wide_to_cut_is_the_trivial_one():
    # a box wider than MAX_PIECES pieces overflowed the piece count (no piece: the
    # enclosure came back inverted, (inf, -inf)), and so did boxes reaching infinity
    from roacompare.estimators.neural.network import _Enclosure

    rng = np.random.default_rng(0)
    enc = _Enclosure([rng.normal(size=(8, 2)), rng.normal(size=(8, 8)) / 3], np.ones(2))
    with np.errstate(all="ignore"):
        for lo, hi in [
            ([-1e18, -1e18], [1e18, 1e18]),
            ([1e300, 1e300], [1e300, 1e300]),
            ([-np.inf, -1.0], [1.0, 1.0]),
            ([-1e4, -1e4], [1e4, 1e4]),
        ]:
            vlo, vhi = enc.enclose(np.array([lo]), np.array([hi]))
            assert 0.0 <= vlo[0] <= vhi[0] <= 8.0, (lo, hi, vlo, vhi)
    vlo, vhi = enc.enclose(np.array([[-1.0, -1.0]]), np.array([[1.0, 1.0]]))
    assert 0.0 <= vlo[0] < vhi[0] < 8.0  # an ordinary wide box keeps its bound
