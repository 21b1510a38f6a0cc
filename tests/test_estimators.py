"""The built-in sampling and quadratic estimators against independent computations."""

import numpy as np
import pytest

import roacompare as rc
from roacompare.testing import assert_sound

TWO_STATE = ["pendulum_a", "pendulum_b", "vehicle_steering", "van_der_pol"]


def _plain_sampling(system, K, points, horizon):
    """Straightforward reference: simulate every point for the whole horizon."""
    cl = rc.ClosedLoop(system, K)
    x = points.copy()
    ok = system.in_domain(x)
    with np.errstate(all="ignore"):
        for _ in range(horizon):
            x = cl.step(x)
            ok &= system.in_domain(x)
    return ok & (np.linalg.norm(x / system.scale, axis=1) <= system.hint("converge_radius"))


@pytest.mark.parametrize("name", TWO_STATE)
def test_sampling_matches_plain_simulation(name):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    g = rc.StateGrid(s, 61)
    est = rc.get_estimator("sampling").estimate(s, K, g)
    # the plain loop runs twice the horizon so that slow convergers are decided
    ref = _plain_sampling(s, K, g.points, 2 * s.hint("horizon"))
    disagree = est.inside != ref
    assert disagree.mean() < 0.003, f"{int(disagree.sum())} grid points classified differently"
    assert est.diagnostics["undecided_fraction"] < 0.01


def test_sampling_finds_spurious_attractors_of_saturated_pendulum():
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, 61)
    est = rc.get_estimator("sampling").estimate(s, rc.lqr_gain(s), g)
    # gravity balances the saturated torque at theta = +-(pi - pi/3): two stable equilibria
    assert est.diagnostics["spurious_attractors"] == 2
    no_sets = rc.get_estimator("sampling", terminal_fraction=0.0).estimate(s, rc.lqr_gain(s), g)
    assert np.array_equal(est.inside, no_sets.inside)
    assert est.diagnostics["steps_simulated"] < 0.5 * no_sets.diagnostics["steps_simulated"]


def test_cubic_sampling_is_exact():
    from roacompare.testing import cubic_system

    s = cubic_system()
    g = rc.StateGrid(s, 301)
    est = rc.get_estimator("sampling").estimate(s, [[0.0]], g)
    x = g.points[:, 0]
    assert np.array_equal(est.inside, np.abs(x) < 1 - 1e-9)


@pytest.mark.parametrize("name", TWO_STATE)
def test_quadratic_inside_sampling_at_lqr(name):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    g = rc.StateGrid(s)  # the default (paper) resolution
    q = rc.get_estimator("quadratic").estimate(s, K, g)
    samp = rc.get_estimator("sampling").estimate(s, K, g)
    assert q.count > 0 and samp.count >= q.count
    assert not (q.inside & ~samp.inside).any()


@pytest.mark.parametrize("name", rc.available_systems())
def test_quadratic_sound_between_grid_points(name):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    est = rc.get_estimator("quadratic").estimate(s, K, rc.StateGrid(s, 41 if s.n_states == 3 else 101))
    assert est.certified and est.count > 0
    assert_sound(est, s, n=300, steps=3000)


def test_quadratic_level_closed_form_on_linear_part():
    # van_der_pol at K_LQR: the quadratic's level is where dV first fails on the grid,
    # recomputed here from P directly.
    s = rc.get_system("van_der_pol")
    K = rc.lqr_gain(s)
    g = rc.StateGrid(s, 81)
    est = rc.get_estimator("quadratic").estimate(s, K, g)
    P = rc.cost_matrix(s, K)
    X = g.points
    V = np.einsum("ni,ij,nj->n", X, P, X)
    Xn = rc.ClosedLoop(s, K).step(X)
    dV = np.einsum("ni,ij,nj->n", Xn, P, Xn) - V
    c = min(V[(V > 0) & (dV >= 0)].min(), V[g.boundary].min())
    assert est.level == pytest.approx(c)
    assert est.contains(np.zeros(2))[0] and np.allclose(est.lyapunov(X), V)


def test_quadratic_batch_vectorized_equals_loop():
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, 101)
    rng = np.random.default_rng(3)
    lo, hi = s.gain_range
    Ks = lo + (hi - lo) * rng.random((12,) + lo.shape)
    est = rc.get_estimator("quadratic")
    batch = est.estimate_batch(s, Ks, g)
    for K, b in zip(Ks, batch):
        single = est.estimate(s, K, g)
        assert b.status == single.status and np.array_equal(b.inside, single.inside)
        assert (b.level is None and single.level is None) or b.level == pytest.approx(single.level)
    assert any(b.status == "unstable" for b in batch) and any(b.ok for b in batch)


def test_estimates_are_frozen():
    s = rc.get_system("pendulum_a")
    est = rc.get_estimator("quadratic").estimate(s, rc.lqr_gain(s), rc.StateGrid(s, 21))
    with pytest.raises(ValueError):
        est.inside[0] = False
    with pytest.raises(AttributeError):
        est.status = "failed"


def test_grid_of_another_system_rejected():
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(rc.get_system("pendulum_b"), 11)
    with pytest.raises(ValueError, match="does not cover"):
        rc.get_estimator("quadratic").estimate(s, rc.lqr_gain(s), g)


@pytest.mark.parametrize(
    "kwargs", [{"horizon": 0}, {"horizon": 2.5}, {"radius": -1.0}, {"terminal_fraction": 1.0}, {"check_every": 0}]
)
def test_sampling_bad_hyperparameters(kwargs):
    with pytest.raises(ValueError):
        rc.get_estimator("sampling", **kwargs)


def test_quadratic_bad_certifier():
    with pytest.raises(ValueError, match="certifier"):
        rc.get_estimator("quadratic", certifier="exact")
