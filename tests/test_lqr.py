import numpy as np
import pytest
import scipy.linalg

import roacompare as rc


def _independent_dlqr(Ad, Bd, Q, R, iters=20000):
    """Riccati difference equation iterated to its fixed point (no scipy solver)."""
    P = Q.copy()
    for _ in range(iters):
        K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        P_new = Q + Ad.T @ P @ (Ad - Bd @ K)
        if np.max(np.abs(P_new - P)) < 1e-12 * np.max(np.abs(P)):
            break
        P = P_new
    return K


def _series_cost(A_cl, W, steps=200000):
    """P = sum_k (A_cl^T)^k W A_cl^k by doubling: P_{2k} = P_k + (A^k)^T P_k A^k."""
    P, Ak = W.copy(), A_cl.copy()
    for _ in range(60):
        P = P + Ak.T @ P @ Ak
        Ak = Ak @ Ak
    return P


def test_pendulum_a_lqr_gain_and_cost_independent():
    s = rc.get_system("pendulum_a")
    A, B = s.linearization
    n = 2
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    E = scipy.linalg.expm(M * 0.01)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    K_ref = _independent_dlqr(Ad, Bd, np.eye(n), np.eye(1))
    K = rc.lqr_gain(s)
    assert np.allclose(K, K_ref, rtol=1e-8)
    assert np.allclose(K, [[7.260, 2.554]], atol=1e-3)  # the reference code's value
    J_ref = np.linalg.eigvalsh(_series_cost(Ad - Bd @ K_ref, np.eye(n) + K_ref.T @ K_ref))[-1]
    assert rc.lqr_cost(s, K) == pytest.approx(J_ref, rel=1e-9)


@pytest.mark.parametrize(
    "name, K_paper",
    [("pendulum_b", [19.41, 5.35]), ("vehicle_steering", [0.99, 1.30]), ("aircraft_pitch", [-0.504, 52.76, 1.41])],
)
def test_lqr_gains_as_in_design(name, K_paper):
    assert np.allclose(rc.lqr_gain(rc.get_system(name))[0], K_paper, rtol=5e-3, atol=5e-3)


@pytest.mark.parametrize("name", rc.available_systems())
def test_lqr_gain_minimizes_cost(name):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    J = rc.lqr_cost(s, K)
    rng = np.random.default_rng(0)
    for _ in range(20):
        dK = 1e-2 * rng.standard_normal(K.shape) * (1 + np.abs(K))
        assert rc.lqr_cost(s, K + dK) >= J * (1 - 1e-9)


def test_unstable_gain_infinite_cost():
    s = rc.get_system("pendulum_a")
    assert rc.lqr_cost(s, [[0.0, 0.0]]) == np.inf
    assert rc.cost_matrix(s, [[0.0, 0.0]]) is None
    costs = rc.lqr_costs(s, [[[0.0, 0.0]], rc.lqr_gain(s)])
    assert costs[0] == np.inf and np.isfinite(costs[1])


def test_cost_rejects_bad_gain():
    with pytest.raises(ValueError, match="shape"):
        rc.lqr_cost(rc.get_system("pendulum_a"), [[1.0, 2.0, 3.0]])


def _towards_the_boundary(s, direction, steps=200):
    """Bisection from K_LQR (stable) along ``direction`` to the last float64 gain with
    spectral radius < 1: the gains closest to the unit circle."""
    K0 = rc.lqr_gain(s)
    lo, hi = 0.0, 1.0
    while rc.ClosedLoop(s, K0 + hi * direction).spectral_radius < 1.0:
        hi *= 2.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if rc.ClosedLoop(s, K0 + mid * direction).spectral_radius < 1.0:
            lo = mid
        else:
            hi = mid
    return K0 + lo * direction


@pytest.mark.parametrize("name", ["pendulum_a", "pendulum_b"])
def test_gains_next_to_the_unit_circle_cost_inf_never_negative(name):
    # At spectral radius 1 - 1e-16 the Lyapunov solve returned a negative definite P
    # (J = -2.5e17 on pendulum_a, the synthesis' best gain by far, `quadratic` "ok" with
    # level -6.7e17): within the margin a gain is unstable for the cost and every estimate,
    # and outside it P is positive semidefinite.
    s = rc.get_system(name)
    rng = np.random.default_rng(1)
    grid = rc.StateGrid(s, 9)
    for _ in range(12):
        d = rng.standard_normal(rc.lqr_gain(s).shape)
        K = _towards_the_boundary(s, d)
        rho = rc.ClosedLoop(s, K).spectral_radius
        assert 1.0 - 1e-12 < rho < 1.0
        assert rc.lqr_cost(s, K) == np.inf and rc.cost_matrix(s, K) is None
        assert not rc.ClosedLoop(s, K).is_stable
        assert rc.get_estimator("quadratic").estimate(s, K, grid).status == rc.Status.UNSTABLE
        # just outside the margin: the true cost is huge, and P is the cost matrix
        K_in = rc.lqr_gain(s) + (K - rc.lqr_gain(s)) * (1.0 - 1e-6)
        P = rc.cost_matrix(s, K_in)
        assert P is not None and np.linalg.eigvalsh(P)[0] >= 0 and rc.lqr_cost(s, K_in) > 1e4
    K_bad = [[4.886330010597636, -0.937134904674553]]  # the gain that gave J = -2.5e17
    if name == "pendulum_a":
        assert rc.lqr_cost(s, K_bad) == np.inf


def test_lqr_gain_of_an_unstabilizable_system_names_it():
    # an unstable mode the input cannot reach: no stabilizing Riccati solution
    f = lambda x, u: np.stack([x[..., 0], u[..., 0]], -1)  # noqa: E731
    s = rc.ControlSystem("unreachable", f, ([-1, -1], [1, 1]), [1.0], gain_range=([-5, -5], [5, 5]))
    with pytest.raises(ValueError, match="system 'unreachable': no LQR gain.*stabilizable"):
        rc.lqr_gain(s)
