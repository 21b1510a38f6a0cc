"""LQR gain and cost of the ZOH-discretized linearization (scipy's Riccati/Lyapunov solvers).

J(K) = lambda_max(P(K)) with (A - B K)^T P (A - B K) - P + Q + K^T R K = 0; +inf when
A - B K is not Schur stable (spectral radius >= 1 - :data:`~roacompare.closedloop.STABILITY_MARGIN`,
as :attr:`ClosedLoop.is_stable <roacompare.ClosedLoop.is_stable>`). K_LQR, from the discrete algebraic Riccati equation,
minimizes J.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from .closedloop import STABILITY_MARGIN, as_gain, as_gains, rk4_held

if TYPE_CHECKING:
    from .systems import ControlSystem

__all__ = ["lqr_gain", "lqr_cost", "lqr_costs", "cost_matrix", "strict_cost_matrix", "SINGULAR"]

#: The decrease weight Q + K^T R K counts as singular when its smallest eigenvalue (in
#: domain-scaled coordinates) is below this fraction of its largest.
SINGULAR = 1e-9

#: A solved P(K) whose smallest eigenvalue is below ``-INDEFINITE`` times its largest
#: magnitude is not the cost matrix (which is positive semidefinite, ``P >= Q + K^T R K``):
#: the Lyapunov solve broke down next to the stability boundary.
INDEFINITE = 1e-9


def lqr_gain(system: ControlSystem) -> np.ndarray:
    """K_LQR of ``system``: ``(m, n)`` from the discrete algebraic Riccati equation.

    Raises
    ------
    ValueError
        The Riccati equation has no stabilizing solution (the linearization is not
        stabilizable, or (Q, A) has an unstable mode it does not detect), naming the system.
    """
    Ad, Bd = system.discretization
    try:
        P = scipy.linalg.solve_discrete_are(Ad, Bd, system.Q, system.R)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ValueError(
            f"system {system.name!r}: no LQR gain: the discrete Riccati equation of its "
            f"linearization has no stabilizing solution ({exc}); is (A, B) stabilizable?"
        ) from None
    return np.linalg.solve(system.R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)


def cost_matrix(system: ControlSystem, K) -> np.ndarray | None:
    """P(K) of the LQR cost, ``(n, n)`` symmetric positive semidefinite; ``None`` when K is
    not Schur stable (with the margin of :attr:`ClosedLoop.is_stable
    <roacompare.ClosedLoop.is_stable>`), or when the solved P is not positive semidefinite
    or not finite (the solve broke down; not met on the benchmarks outside the margin)."""
    K = as_gain(system, K)
    return _cost_matrix(system, K)


def _cost_matrix(system: ControlSystem, K: np.ndarray) -> np.ndarray | None:
    Ad, Bd = system.discretization
    A_cl = Ad - Bd @ K
    if np.max(np.abs(np.linalg.eigvals(A_cl))) >= 1.0 - STABILITY_MARGIN:
        return None
    P = scipy.linalg.solve_discrete_lyapunov(A_cl.T, system.Q + K.T @ system.R @ K)
    P = 0.5 * (P + P.T)
    if not np.isfinite(P).all():
        return None
    w = np.linalg.eigvalsh(P)
    if w[0] < -INDEFINITE * max(abs(w[0]), abs(w[-1])):
        return None
    return P


def strict_cost_matrix(system: ControlSystem, K, regularize: float = 1e-2):
    """P of a quadratic Lyapunov function whose decrease is strict at the origin.

    ``cost_matrix(system, K)`` when the decrease weight ``W = Q + K^T R K`` is positive
    definite. When W is singular (smallest eigenvalue of ``S W S`` below ``SINGULAR``
    of its largest, S = diag(domain scale); e.g. aircraft_pitch, whose Q weighs only the
    pitch angle and m = 1 < n - 1) the LQR cost's decrease ``-x^T W x`` vanishes along
    null(W) for the ZOH model, so on the project's closed loop (RK4) its sign there is
    the O(tau^5) difference between the two, and no level set of it may decrease at
    every state. Then P solves the Lyapunov equation of the closed loop's own Jacobian
    at the origin, ``M^T P M - P = -(W + regularize * lambda_max(S W S) * S^-2)``, with
    M one RK4 step of the linearization ``xdot = A x - B K x``, input held over tau
    (the Jacobian of the RK4 closed loop at the origin, where the saturation is
    inactive): the right-hand side is positive definite, so the decrease of V is strict
    near the origin on the true closed loop up to terms of third order.

    Returns ``(P, regularized)``: P (``None`` when the loop is not Schur stable) and
    whether the regularized equation was used.
    """
    K = as_gain(system, K)
    if isinstance(regularize, bool) or not (
        isinstance(regularize, (int, float, np.floating, np.integer)) and np.isfinite(regularize) and regularize >= 0
    ):
        raise ValueError(f"regularize must be a finite number >= 0, got {regularize!r}")
    P = _cost_matrix(system, K)
    if P is None or not regularize > 0:
        return P, False
    S = np.diag(system.scale)
    W = system.Q + K.T @ system.R @ K
    w = np.linalg.eigvalsh(S @ W @ S)
    if w[0] > SINGULAR * w[-1]:
        return P, False
    A, B = system.linearization
    n = system.n_states
    X = np.eye(n)
    M = rk4_held(lambda x, u: x @ A.T + u @ B.T, X, -X @ K.T, system.tau).T  # row i: image of e_i
    if np.max(np.abs(np.linalg.eigvals(M))) >= 1.0 - STABILITY_MARGIN:
        return None, True
    Sinv = np.diag(1.0 / system.scale)
    Wr = W + float(regularize) * float(w[-1]) * (Sinv @ Sinv)
    P = scipy.linalg.solve_discrete_lyapunov(M.T, Wr)
    return 0.5 * (P + P.T), True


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
