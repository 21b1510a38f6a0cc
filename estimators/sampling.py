"""``sampling``: the simulated reference ROA as an estimator (not certified)."""

from __future__ import annotations

import numpy as np

from roacompare.plugin import RoaEstimator, as_states, check_count, reference_roas, simulate_membership


class SamplingEstimator(RoaEstimator):
    """Brute-force simulation of the discrete closed loop from every grid point.

    The framework's reference ROA (:func:`roacompare.reference.reference_roa`) as an
    estimator: a state is inside when its trajectory never leaves the domain box and
    converges (ends within ``radius`` of the origin, domain-scaled, or enters one of the
    origin's terminal sets ``{x^T P x < c_t}`` earlier; P the LQR-cost matrix of K or the
    modal matrix of the closed loop's Jacobian, c_t ``terminal_fraction`` times its
    grid-certified level). Points the reference leaves
    undecided after ``max_horizon`` steps are not inside (the estimate is two-valued);
    their fraction is recorded as ``undecided_fraction``.

    Parameters
    ----------
    horizon : int or None
        Steps of tau to simulate; None takes the system's ``horizon`` hint.
    max_horizon : int or None
        Undecided points are re-simulated with a doubling horizon up to this many steps;
        None simulates once (``max_horizon = horizon``).
    radius : float or None
        Convergence radius in domain-scaled coordinates; None takes the system's
        ``converge_radius`` hint.
    terminal_fraction : float
        Fraction of the certified quadratic level used as terminal set; 0 disables the
        terminal set (only the final radius test counts).
    check_every : int
        Steps between compactions of the active set.
    """

    name = "sampling"
    certified = False
    supports_batch = True

    def __init__(
        self,
        *,
        horizon: int | None = None,
        max_horizon: int | None = None,
        radius: float | None = None,
        terminal_fraction: float = 0.5,
        check_every: int = 10,
    ):
        for key, val in (("horizon", horizon), ("max_horizon", max_horizon)):
            if val is not None:
                check_count(key, val)
        if radius is not None and not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive or None, got {radius!r}")
        if not (0.0 <= terminal_fraction < 1.0):
            raise ValueError(f"terminal_fraction must be in [0, 1), got {terminal_fraction!r}")
        check_count("check_every", check_every)
        self._store_params(locals())

    def _estimate(self, system, loop, grid):
        return self._estimate_batch(system, [loop], grid)[0]

    def _estimate_batch(self, system, loops, grid):
        horizon = int(system.hint("horizon") if self.horizon is None else self.horizon)
        radius = float(system.hint("converge_radius") if self.radius is None else self.radius)
        max_horizon = horizon if self.max_horizon is None else max(int(self.max_horizon), horizon)
        kw = dict(
            horizon=horizon, radius=radius, terminal_fraction=self.terminal_fraction, check_every=self.check_every
        )
        refs = reference_roas(system, np.stack([lp.K for lp in loops]), grid, max_horizon=max_horizon, **kw)
        out = []
        for loop, ref in zip(loops, refs):

            def membership(x, _ref=ref):
                return simulate_membership(
                    system, _ref, as_states(system, x), horizon=horizon, radius=radius, check_every=self.check_every
                )

            out.append(
                self.make_estimate(
                    system,
                    loop.K,
                    grid,
                    inside=ref.inside,
                    membership=membership,
                    diagnostics={
                        "horizon": horizon,
                        "max_horizon": ref.max_horizon,
                        "radius": radius,
                        "terminal_level": ref.terminal_level,
                        "spurious_attractors": ref.spurious_attractors,
                        "steps_simulated": ref.steps,
                        "undecided_fraction": ref.n_undecided / grid.n_points,
                    },
                )
            )
        return out
