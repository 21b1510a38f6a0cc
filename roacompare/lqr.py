"""LQR gain and cost of the ZOH-discretized linearization (scipy's Riccati/Lyapunov solvers).

J(K) = lambda_max(P(K)) with (A - B K)^T P (A - B K) - P + Q + K^T R K = 0; +inf when
A - B K is not Schur stable. K_LQR, from the discrete algebraic Riccati equation,
minimizes J.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .closedloop import as_gain, as_gains
from .systems import ControlSystem

__all__ = ["lqr_gain", "lqr_cost", "lqr_costs", "cost_matrix"]


def lqr_gain(system: ControlSystem) -> np.ndarray:
    """K_LQR of ``system``: ``(m, n)`` from the discrete algebraic Riccati equation."""
    Ad, Bd = system.discretization
    P = scipy.linalg.solve_discrete_are(Ad, Bd, system.Q, system.R)
    return np.linalg.solve(system.R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


def cost_matrix(system: ControlSystem, K) -> np.ndarray | None:
    """P(K) of the LQR cost, ``(n, n)`` symmetric; ``None`` when K is not Schur stable."""
    K = as_gain(system, K)
    return _cost_matrix(system, K)


def _cost_matrix(system: ControlSystem, K: np.ndarray) -> np.ndarray | None:
    Ad, Bd = system.discretization
    A_cl = Ad - Bd @ K
    if np.max(np.abs(np.linalg.eigvals(A_cl))) >= 1.0:
        return None
    P = scipy.linalg.solve_discrete_lyapunov(A_cl.T, system.Q + K.T @ system.R @ K)
    return 0.5 * (P + P.T)


def lqr_cost(system: ControlSystem, K) -> float:
    """J(K) = lambda_max(P(K)); ``inf`` for a gain that is not Schur stable."""
    P = cost_matrix(system, K)
    return float("inf") if P is None else float(np.linalg.eigvalsh(P)[-1])


def lqr_costs(system: ControlSystem, Ks) -> np.ndarray:
    """J for a batch of gains ``(G, m, n)``: returns ``(G,)`` (inf where unstable)."""
    Ks = as_gains(system, Ks)
    out = np.full(len(Ks), np.inf)
    for i, K in enumerate(Ks):
        P = _cost_matrix(system, K)
        if P is not None:
            out[i] = np.linalg.eigvalsh(P)[-1]
    return out
