"""``quadratic``: V(x) = x^T P(K) x with the P of the LQR cost, sized by the shared certifier."""

from __future__ import annotations

import numpy as np

from roacompare import RoaEstimator, certify_lyapunov, cost_matrix, quadratic_form
from roacompare.certify import MODES
from roacompare.interval import is_positive_definite


class QuadraticEstimator(RoaEstimator):
    """Quadratic Lyapunov function of the LQR cost.

    P(K) solves (A - B K)^T P (A - B K) - P + Q + K^T R K = 0 for the ZOH-discretized
    linearization, so V decreases near the origin for every Schur-stable K; the level is
    the shared certifier's on the true (nonlinear, saturated) closed loop.

    Parameters
    ----------
    certifier : {"grid", "lipschitz", "clipped", "verified"}
        Mode of :func:`roacompare.certify_lyapunov`. ``"verified"`` proves the decrease
        and containment for every state of the reported set (interval enclosures of V
        from :func:`roacompare.quadratic_form`); its diagnostics carry ``verified``,
        ``grid_level`` (the grid mode's level of the same V), ``cells_evaluated``,
        ``cells_split`` and ``verify_time``.
    """

    name = "quadratic"
    certified = True
    certifier_modes = MODES

    def __init__(self, *, certifier: str = "grid"):
        if certifier not in MODES:
            raise ValueError(f"unknown certifier mode {certifier!r}; use one of {MODES}")
        self.certifier = certifier

    def _estimate(self, system, loop, grid):
        P = cost_matrix(system, loop.K)
        V = quadratic_form(P)
        V.convex = is_positive_definite(P)  # {V < c} connected: no component restriction
        cert = certify_lyapunov(V, loop.step, grid, mode=self.certifier, gradient=V.gradient)
        diagnostics = {"limited_by": str(cert.limited_by), "margin": float(cert.margin),
                       "lambda_max_P": float(np.linalg.eigvalsh(P)[-1])}
        if cert.verified is not None:
            diagnostics.update(verified=cert.verified, grid_level=cert.grid_level,
                               cells_evaluated=cert.cells_evaluated, cells_split=cert.cells_split,
                               verify_time=cert.verify_time)
        return self.make_estimate(system, loop.K, grid, inside=cert.inside, level=cert.level, lyapunov=V,
                                  diagnostics=diagnostics)
