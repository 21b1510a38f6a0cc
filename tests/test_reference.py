"""The three-valued reference ROA: inside (converged), outside, undecided."""

import numpy as np
import pytest

import roacompare as rc
from roacompare.compare import tightness
from roacompare.reference import reference_roa


def _slow(eps=0.05):
    # x' = -eps x (1 - x^2) + u: the true ROA of K = 0 is exactly (-1, 1), but near the
    # origin it converges slowly (time constant 1/eps = 20 s = 2000 steps of tau).
    return rc.ControlSystem("slow_cubic", lambda x, u: -eps * x * (1 - x ** 2) + u, ([-1.5], [1.5]), [1.0],
                            gain_range=([[0.0]], [[0.0]]), hints={"horizon": 500, "converge_radius": 0.01})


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
    s = rc.benchmark(name)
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

    s = rc.benchmark("vehicle_steering")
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
