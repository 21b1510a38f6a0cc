"""The three-valued reference ROA: inside (converged), outside, undecided."""

import numpy as np
import pytest

import roacompare as rc
from roacompare.compare import tightness
from roacompare.reference import reference_roa


def _slow(eps=0.05):
    # x' = -eps x (1 - x^2) + u: the true ROA of K = 0 is exactly (-1, 1), but near the
    # origin it converges slowly (time constant 1/eps = 20 s = 2000 steps of tau).
    return rc.ControlSystem(
        "slow_cubic",
        lambda x, u: -eps * x * (1 - x**2) + u,
        ([-1.5], [1.5]),
        [1.0],
        gain_range=([[0.0]], [[0.0]]),
        hints={"horizon": 500, "converge_radius": 0.01},
    )


def test_slow_convergence_is_undecided_not_outside_then_decided_by_doubling():
    s = _slow()
    grid = rc.StateGrid(s, 61)
    x = grid.points[:, 0]
    K = np.zeros((1, 1))
    once = reference_roa(s, K, grid, max_horizon=500, terminal_fraction=0.0)
    # partition of the grid, and nothing that converges is called outside
    assert np.array_equal(once.inside ^ once.outside ^ once.undecided, np.ones(grid.n_points, bool))
    assert not (once.outside & (np.abs(x) < 1.0)).any()
    assert once.n_undecided > 0.5 * np.count_nonzero(np.abs(x) < 1)  # the horizon is far too short
    full = reference_roa(s, K, grid, max_horizon=64 * 500, terminal_fraction=0.0)
    assert full.max_horizon > 500
    inner = np.abs(x) < 0.9
    assert full.inside[inner].all() and not full.undecided[inner].any()
    assert full.outside[np.abs(x) > 1.0 + 1e-9].all()
    assert not full.inside[np.abs(x) >= 1.0 - 1e-9].any()


def test_undecided_points_are_never_a_failure_of_an_estimate():
    s = _slow()
    grid = rc.StateGrid(s, 61)
    K = np.zeros((1, 1))
    ref = reference_roa(s, K, grid, max_horizon=500, terminal_fraction=0.0)
    est = rc.get_estimator("quadratic").estimate(s, K, grid)
    t = tightness(est, ref)
    assert est.count > 0 and t["outside"] == 0 and t["undecided"] > 0
    assert t["undecided"] + np.count_nonzero(est.inside & ref.inside) == est.count


def test_unstable_gain_reference_is_all_outside():
    s = _slow()
    grid = rc.StateGrid(s, 21)
    ref = reference_roa(s, [[-1.0]], grid)
    assert not ref.stable and ref.outside.all() and ref.count == 0


@pytest.mark.parametrize("name", ["pendulum_a", "van_der_pol"])
def test_reference_agrees_with_the_sampling_estimator(name):
    s = rc.get_system(name)
    grid = rc.StateGrid(s, 41)
    K = rc.lqr_gain(s)
    ref = reference_roa(s, K, grid, max_horizon=s.hint("horizon"))
    est = rc.get_estimator("sampling").estimate(s, K, grid)
    assert np.array_equal(ref.inside, est.inside)


def test_a_longer_horizon_continues_the_latest_simulation_exactly(monkeypatch):
    """A simulation of one gain continues from where this process's latest one of it
    stopped (the report's true ROA after the sampling estimate of the same gain): the
    same three-valued ROA, steps and horizons as simulating anew, with fewer point-steps
    simulated; a returned mask is the caller's own (changing it changes nothing kept)."""
    from roacompare import reference as module

    s = rc.get_system("vehicle_steering")
    grid = rc.StateGrid(s, 41)
    K = np.array([[0.05, 2.0]])  # slow: points still undecided after one horizon
    calls = []
    sim = module._simulate
    monkeypatch.setattr(module, "_simulate", lambda *a: calls.append(len(a[2])) or sim(*a))
    monkeypatch.setattr(module, "_PHASES", module.OrderedDict())
    short = reference_roa(s, K, grid, horizon=200, max_horizon=200)
    assert short.n_undecided > 0
    short.inside[:] = True  # the caller's copy
    n_short = len(calls)
    long = reference_roa(s, K, grid, horizon=200, max_horizon=800)
    assert calls[n_short] < grid.n_points  # went on with the undecided points only
    module._PHASES.clear()
    fresh = reference_roa(s, K, grid, horizon=200, max_horizon=800)
    for f in ("inside", "outside", "undecided"):
        assert np.array_equal(getattr(long, f), getattr(fresh, f)), f
    assert (long.steps, long.max_horizon) == (fresh.steps, fresh.max_horizon)
    # a shorter horizon than the latest is simulated anew from the grid
    again = reference_roa(s, K, grid, horizon=200, max_horizon=200)
    assert calls[-1] == grid.n_points and again.n_undecided == short.n_undecided


def test_modal_matrix_is_a_lyapunov_function_of_its_map_scaled_to_the_domain():
    from roacompare.reference import _modal_matrix

    rng = np.random.default_rng(3)
    domain = (np.array([-0.5, -0.02, -1.0]), np.array([0.5, 0.02, 1.0]))
    for _ in range(20):
        # a stable map with a complex pair and a slow real mode, in random coordinates
        r, th, slow = rng.uniform(0.5, 0.99), rng.uniform(0.1, 1.0), 1 - 10 ** rng.uniform(-6, -2)
        L = np.array([[r * np.cos(th), r * np.sin(th), 0], [-r * np.sin(th), r * np.cos(th), 0], [0, 0, slow]])
        T = rng.normal(size=(3, 3)) * np.array([0.5, 0.02, 1.0])[:, None]
        J = T @ L @ np.linalg.inv(T)
        P = _modal_matrix(J, domain)
        assert P is not None and np.allclose(P, P.T) and np.linalg.eigvalsh(P)[0] > 0
        assert np.linalg.eigvalsh(J.T @ P @ J - P)[-1] < 0  # decreases along J
        # the slow mode's direction reaches the domain's boundary at V = 1: its extent is
        # the domain's, not shrunk by how slowly it decays
        v = T[:, 2] / np.max(np.abs(T[:, 2]) / domain[1])
        assert np.isclose(v @ P @ v, 1.0)
    assert _modal_matrix(np.array([[0.9, 1.0], [0.0, 0.9]]), ([-1, -1], [1, 1])) is None  # a Jordan block
    assert _modal_matrix(np.diag([1.01, 0.5]), ([-1, -1], [1, 1])) is None  # not stable


def test_slow_convergers_are_decided_by_the_modal_set_and_truly_converge(monkeypatch):
    # a gain synthesized for the aircraft whose slowest mode decays by 0.99974 per step: the
    # LQR-cost ellipsoid is steep along that mode, so without the modal ellipsoid most
    # points crawl along it past the horizon undecided
    import roacompare.reference as reference

    s = rc.get_system("aircraft_pitch")
    K = [[3.032552940519, 27.548711339466, 0.83621195936]]
    grid = rc.StateGrid(s, 11)
    kw = dict(max_horizon=2 * s.hint("horizon"))
    new = reference_roa(s, K, grid, **kw)
    assert len(new.attractors) == 2
    reference._PHASES.clear()
    monkeypatch.setattr(reference, "_modal_matrix", lambda J, domain: None)
    old = reference_roa(s, K, grid, **kw)
    assert len(old.attractors) == 1
    assert old.n_undecided > 0.3 * grid.n_points and new.n_undecided < 0.1 * old.n_undecided
    assert new.steps < 0.6 * old.steps
    decided = ~old.undecided  # what was decided keeps its class; the rest is inside or open
    assert np.array_equal(new.inside[decided], old.inside[decided])
    assert np.array_equal(new.outside[decided], old.outside[decided])
    newly = old.undecided & ~new.undecided
    assert not (newly & new.outside).any()
    # brute force: those points, simulated on plainly for 8 times the horizon, never leave
    # the domain and converge (0.99974 ** 24000 < 0.002)
    loop = rc.ClosedLoop(s, K)
    x = grid.points[newly]
    low, high = x.min(axis=0), x.max(axis=0)
    for _ in range(24000):
        x = loop.step(x)
        low, high = np.minimum(low, x.min(axis=0)), np.maximum(high, x.max(axis=0))
    assert np.all(low >= s.domain[0]) and np.all(high <= s.domain[1])
    assert np.all(np.linalg.norm(x / s.scale, axis=1) <= s.hint("converge_radius"))


@pytest.mark.parametrize("K, points", [([[16.019, -0.409]], 7), ([[16.019, -0.409]], 5), ([[12.186, 0.236]], 7)])
def test_coarse_grids_label_no_divergent_state_inside(K, points):
    # the attracting ellipsoids were sized by the grid-mode certifier on the caller's grid,
    # sound on its points only: at 5-7 points per axis pendulum_b's took in states that end
    # at the saturated equilibria (+-2.094, 0), and the reference called them inside
    from roacompare.reference import reference_roa

    s = rc.get_system("pendulum_b")
    loop = rc.ClosedLoop(s, K)
    g = rc.StateGrid(s, points)
    ref = reference_roa(s, K, g)
    x, ok = g.points.copy(), s.in_domain(g.points)
    for _ in range(30000):
        x = loop.step(x)
        ok &= s.in_domain(x)
    converged = ok & (np.linalg.norm(x, axis=1) < 1e-6)
    assert ref.inside.any() and not (ref.inside & ~converged).any()
