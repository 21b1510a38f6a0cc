"""``quadratic``: V(x) = x^T P(K) x with the P of the LQR cost, sized by the shared certifier."""

from __future__ import annotations

import numpy as np

from roacompare import RoaEstimator, certify, cost_matrix, quadratic_form, rk4_step
from roacompare.certify import MODES


class QuadraticEstimator(RoaEstimator):
    """Quadratic Lyapunov function of the LQR cost.

    P(K) solves (A - B K)^T P (A - B K) - P + Q + K^T R K = 0 for the ZOH-discretized
    linearization, so V decreases near the origin for every Schur-stable K; the level is
    the shared certifier's on the true (nonlinear, saturated) closed loop.

    Parameters
    ----------
    certifier : {"grid", "lipschitz", "clipped"}
        Mode of :func:`roacompare.certify`.
    """

    name = "quadratic"
    certified = True
    supports_batch = True

    def __init__(self, *, certifier: str = "grid"):
        if certifier not in MODES:
            raise ValueError(f"unknown certifier mode {certifier!r}; use one of {MODES}")
        self.certifier = certifier

    def _estimate(self, system, loop, grid):
        return self._estimate_batch(system, [loop], grid)[0]

    def _estimate_batch(self, system, loops, grid):
        X = grid.points
        Ks = np.stack([lp.K for lp in loops])
        Ps = np.stack([cost_matrix(system, K) for K in Ks])
        V = np.einsum("ni,gij,nj->gn", X, Ps, X, optimize=True)
        if self.certifier == "lipschitz":
            Xn = rk4_step(system, X[None], Ks[:, None])
            Vn = np.sum((Xn @ Ps) * Xn, axis=-1)
            cert = certify(V, Vn, grid, mode="lipschitz", gradients=2.0 * (X[None] @ Ps))
        else:
            # Only points below the boundary minimum can be certified (containment), so
            # only they are stepped; the rest count as failing at their own V, which is
            # at or above the boundary level and so never lowers the certified level.
            Vn = np.full_like(V, np.inf)
            c_box = V[:, grid.boundary].min(axis=1) if self.certifier == "grid" else np.full(len(V), np.inf)
            for g in range(len(Ks)):
                sel = np.flatnonzero(V[g] < c_box[g]) if np.isfinite(c_box[g]) else slice(None)
                xn = rk4_step(system, X[sel], Ks[g])
                Vn[g, sel] = np.sum((xn @ Ps[g]) * xn, axis=-1)
            cert = certify(V, Vn, grid, mode=self.certifier)
        out = []
        for g, loop in enumerate(loops):
            P = Ps[g]
            out.append(self.make_estimate(
                system, loop.K, grid, inside=cert.inside[g], level=cert.level[g],
                lyapunov=quadratic_form(P), diagnostics={
                    "limited_by": str(cert.limited_by[g]), "margin": float(cert.margin[g]),
                    "lambda_max_P": float(np.linalg.eigvalsh(P)[-1])}))
        return out
