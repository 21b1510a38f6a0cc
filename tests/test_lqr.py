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
    s = rc.benchmark("pendulum_a")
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


@pytest.mark.parametrize("name, K_paper", [("pendulum_b", [19.41, 5.35]), ("vehicle_steering", [0.99, 1.30]),
                                           ("aircraft_pitch", [-0.504, 52.76, 1.41])])
def test_lqr_gains_as_in_design(name, K_paper):
    assert np.allclose(rc.lqr_gain(rc.benchmark(name))[0], K_paper, rtol=5e-3, atol=5e-3)


@pytest.mark.parametrize("name", rc.benchmarks())
def test_lqr_gain_minimizes_cost(name):
    s = rc.benchmark(name)
    K = rc.lqr_gain(s)
    J = rc.lqr_cost(s, K)
    rng = np.random.default_rng(0)
    for _ in range(20):
        dK = 1e-2 * rng.standard_normal(K.shape) * (1 + np.abs(K))
        assert rc.lqr_cost(s, K + dK) >= J * (1 - 1e-9)


def test_unstable_gain_infinite_cost():
    s = rc.benchmark("pendulum_a")
    assert rc.lqr_cost(s, [[0.0, 0.0]]) == np.inf
    assert rc.cost_matrix(s, [[0.0, 0.0]]) is None
    costs = rc.lqr_costs(s, [[[0.0, 0.0]], rc.lqr_gain(s)])
    assert costs[0] == np.inf and np.isfinite(costs[1])


def test_cost_rejects_bad_gain():
    with pytest.raises(ValueError, match="shape"):
        rc.lqr_cost(rc.benchmark("pendulum_a"), [[1.0, 2.0, 3.0]])
