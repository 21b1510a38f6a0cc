import numpy as np
import pytest
import scipy.integrate

import roacompare as rc


def test_rk4_step_matches_accurate_integration():
    s = rc.benchmark("pendulum_a")
    K = np.array([[3.0, 1.0]])
    cl = rc.ClosedLoop(s, K)
    x0 = np.array([0.3, -0.2])
    u = np.clip(-K @ x0, -1, 1)  # held over the step
    sol = scipy.integrate.solve_ivp(lambda t, x: s.f(x, u), (0, s.tau), x0, rtol=1e-12, atol=1e-14)
    assert np.allclose(cl.step(x0[None])[0], sol.y[:, -1], atol=1e-9)


def test_saturation_is_applied():
    s = rc.benchmark("pendulum_a")
    cl = rc.ClosedLoop(s, [[100.0, 0.0]])
    assert np.allclose(cl.control(np.array([[0.5, 0.0], [-0.5, 0.0], [0.001, 0.0]])),
                       [[-1.0], [1.0], [-0.1]])


def test_batched_gains_match_single():
    s = rc.benchmark("vehicle_steering")
    X = np.random.default_rng(1).uniform(-1, 1, (50, 2))
    Ks = np.array([[[1.0, 2.0]], [[0.5, 0.1]], [[3.0, 3.0]]])
    batched = rc.rk4_step(s, X[None], Ks[:, None])
    for g, K in enumerate(Ks):
        assert np.allclose(batched[g], rc.ClosedLoop(s, K).step(X), atol=0, rtol=0)


def test_simulate_and_substeps():
    s = rc.benchmark("van_der_pol")
    cl = rc.ClosedLoop(s, [[0.0, 0.0]])
    traj = cl.simulate([0.5, 0.5], 200)
    assert traj.shape == (201, 1, 2)
    assert np.allclose(traj[0], [[0.5, 0.5]])
    fine = rc.ClosedLoop(s, [[0.0, 0.0]], substeps=10).simulate([0.5, 0.5], 200)
    assert np.allclose(traj, fine, atol=1e-7)  # RK4 is converged at tau = 0.01


@pytest.mark.parametrize("bad, word", [([1.0, 2.0, 3.0], "shape"), ([[1.0]], "shape"),
                                       ([[np.nan, 1.0]], "non-finite"), ([[1.0, np.inf]], "non-finite"),
                                       (["a", "b"], "numeric")])
def test_bad_gains(bad, word):
    with pytest.raises(ValueError, match=word):
        rc.ClosedLoop(rc.benchmark("pendulum_a"), bad)


def test_bad_states_and_steps():
    cl = rc.ClosedLoop(rc.benchmark("pendulum_a"), [[1.0, 1.0]])
    with pytest.raises(ValueError, match="NaN"):
        cl.simulate([[np.nan, 0.0]], 3)
    with pytest.raises(ValueError, match="shape"):
        cl.simulate([[0.0, 0.0, 0.0]], 3)
    with pytest.raises(ValueError, match="steps"):
        cl.simulate([[0.0, 0.0]], -1)


def test_stability_flag():
    s = rc.benchmark("pendulum_a")
    assert rc.ClosedLoop(s, rc.lqr_gain(s)).is_stable
    assert not rc.ClosedLoop(s, [[0.0, 0.0]]).is_stable  # upright pendulum, no feedback
