"""``quadratic``: V(x) = x^T P(K) x with the P of the LQR cost, sized by the shared certifier."""

from __future__ import annotations

import numpy as np

from roacompare.plugin import (
    MODES,
    EstimationError,
    RoaEstimator,
    certify_lyapunov,
    check_count,
    quadratic_form,
    strict_cost_matrix,
)


class QuadraticEstimator(RoaEstimator):
    """Quadratic Lyapunov function of the LQR cost.

    P(K) solves (A - B K)^T P (A - B K) - P + Q + K^T R K = 0 for the ZOH-discretized
    linearization, so V decreases near the origin for every Schur-stable K; the level is
    the shared certifier's on the true (nonlinear, saturated) closed loop.

    Deviation where ``W = Q + K^T R K`` is singular (aircraft_pitch, at every gain: Q
    weighs only the pitch angle and there is one input): the LQR cost's decrease is then
    only semidefinite, zero along null(W) for the ZOH model and of the sign of the
    ZOH-RK4 difference on the true loop (positive for the aircraft: x^T (M^T P M - P) x
    reaches ``+5e-11 |x|^2``), so no level set of it can be proved. V is then
    :func:`roacompare.lqr.strict_cost_matrix`: the Lyapunov equation of the RK4 closed
    loop's Jacobian M at the origin with the right-hand side ``W + regularize *
    lambda_max(S W S) S^-2`` (S the domain scale), positive definite; diagnostic
    ``regularized``. For a nonsingular W (the other built-in benchmarks) V is the LQR
    cost exactly.

    Parameters
    ----------
    certifier : {"grid", "lipschitz", "clipped", "verified"}
        Mode of :func:`roacompare.certify_lyapunov`. ``"verified"`` proves the decrease
        and containment for every state of the reported set (interval enclosures of V
        from :func:`roacompare.quadratic_form`); its diagnostics carry ``verified``,
        ``grid_level`` (the grid mode's level of the same V), ``cells_evaluated``,
        ``cells_split`` and ``verify_time``.
    regularize : float
        Relative weight of the positive definite term added to a singular ``W`` (see
        above; 1e-2: on aircraft_pitch at K_LQR it proves 5011 of 41^3 grid points where
        1e-3 proves 4753 and 1e-4 next to nothing within the budget, the decrease along
        null(W) being too small for the cell bounds). 0: always the LQR cost.
    verify_budget : int
        Verified mode: the most boxes whose decrease bound is evaluated per proof
        (:func:`roacompare.certify_lyapunov`'s ``budget``) before an unproved box lowers
        the level (an unfinished proof is a smaller level, never a claim). Coarse grids
        of 3-state systems need the most; a smaller budget trades level for time.
    """

    name = "quadratic"
    certified = True
    certifier_modes = MODES

    def __init__(self, *, certifier: str = "grid", regularize: float = 1e-2, verify_budget: int = 400_000):
        if isinstance(regularize, bool) or not float(regularize) >= 0:
            raise ValueError(f"regularize must be a number >= 0, got {regularize!r}")
        check_count("verify_budget", verify_budget)
        self._store_params(locals())

    def _estimate(self, system, loop, grid):
        P, regularized = strict_cost_matrix(system, loop.K, float(self.regularize))
        if P is None:  # a stable loop whose cost matrix the solve could not give
            raise EstimationError(
                f"no positive semidefinite LQR cost matrix at K = {loop.K.tolist()} "
                f"(spectral radius {loop.spectral_radius:.17g})"
            )
        V = quadratic_form(P)  # convex where P is positive definite: {V < c} connected
        cert = certify_lyapunov(V, loop.step, grid, mode=self.certifier, gradient=V.gradient, budget=self.verify_budget)
        diagnostics = {
            **cert.diagnostics(),
            "lambda_max_P": float(np.linalg.eigvalsh(P)[-1]),
            "regularized": regularized,
        }
        return self.make_estimate(
            system, loop.K, grid, inside=cert.inside, level=cert.level, lyapunov=V, diagnostics=diagnostics
        )
