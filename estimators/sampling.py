"""``sampling``: simulate every grid point; the reference "true ROA" (not certified)."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from roacompare import RoaEstimator, as_states, certify, cost_matrix, rk4_step


class SamplingEstimator(RoaEstimator):
    """Brute-force simulation of the discrete closed loop from every grid point.

    A state is inside when its trajectory never leaves the domain box within the horizon
    and ends converged: within ``radius`` of the origin (domain-scaled Euclidean norm), or
    earlier inside the terminal set ``{x^T P x < c_t}``. P is the LQR-cost matrix of K and
    c_t is ``terminal_fraction`` times its level certified by the shared certifier on the
    grid: a sublevel set known to be invariant and attractive, so the trajectories that
    enter it are done. Trajectories are dropped as soon as they converge or leave the
    domain, which is where the speed comes from.

    Parameters
    ----------
    horizon : int or None
        Steps of tau to simulate; None takes ``system.horizon``.
    radius : float or None
        Convergence radius in domain-scaled coordinates; None takes
        ``system.converge_radius``.
    terminal_fraction : float
        Fraction of the certified quadratic level used as terminal set; 0 disables the
        terminal set (only the final radius test counts).
    check_every : int
        Steps between compactions of the active set.
    """

    name = "sampling"
    certified = False

    def __init__(self, *, horizon: int | None = None, radius: float | None = None,
                 terminal_fraction: float = 0.5, check_every: int = 10):
        if horizon is not None and (int(horizon) != horizon or horizon < 1):
            raise ValueError(f"horizon must be a positive integer or None, got {horizon!r}")
        if radius is not None and not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive or None, got {radius!r}")
        if not (0.0 <= terminal_fraction < 1.0):
            raise ValueError(f"terminal_fraction must be in [0, 1), got {terminal_fraction!r}")
        if int(check_every) != check_every or check_every < 1:
            raise ValueError(f"check_every must be a positive integer, got {check_every!r}")
        self.horizon = horizon
        self.radius = radius
        self.terminal_fraction = terminal_fraction
        self.check_every = check_every

    def _attractors(self, system, loop, grid):
        """Sets known to be forward invariant and attracting, as (center, P, level, to_origin).

        The origin's is the LQR-cost ellipsoid; each Schur-stable equilibrium other than
        the origin (saturated pendulums have them) gets one from its own linearization.
        Levels come from the shared certifier on the grid (one step of Phi from every grid
        point), scaled by ``terminal_fraction``.
        """
        if self.terminal_fraction == 0.0:
            return []
        X = grid.points
        Xn = rk4_step(system, X, loop.K)
        sets = [(np.zeros(system.n_states), cost_matrix(system, loop.K), True)]
        for xe in _stable_equilibria(system, loop.K):
            J = _jacobian(lambda z: rk4_step(system, z, loop.K), xe, system.scale)
            sets.append((xe, scipy.linalg.solve_discrete_lyapunov(J.T, np.eye(len(xe))), False))
        out = []
        for center, P, to_origin in sets:
            d, dn = X - center, Xn - center
            level = certify(np.sum((d @ P) * d, axis=-1), np.sum((dn @ P) * dn, axis=-1), grid).level
            if level > 0:
                out.append((center, P, float(self.terminal_fraction * level), to_origin))
        return out

    def _estimate(self, system, loop, grid):
        sets = self._attractors(system, loop, grid)
        horizon = system.horizon if self.horizon is None else int(self.horizon)
        radius = system.converge_radius if self.radius is None else float(self.radius)
        inside, steps, undecided = _simulate(system, loop.K, grid.points, sets, horizon, radius,
                                             self.check_every)

        def membership(x, _K=loop.K):
            x = as_states(system, x)
            return _simulate(system, _K, x, sets, horizon, radius, self.check_every)[0]

        return self.make_estimate(system, loop.K, grid, inside=inside, membership=membership,
                                  diagnostics={"horizon": horizon, "radius": radius,
                                               "terminal_level": sets[0][2] if sets and sets[0][3] else 0.0,
                                               "spurious_attractors": sum(not s[3] for s in sets),
                                               "steps_simulated": steps,
                                               "undecided_fraction": undecided / grid.n_points})


def _jacobian(fun, x, scale):
    """Central-difference Jacobian of ``fun`` (rows in, rows out) at one state."""
    n = len(x)
    h = 1e-6 * scale
    E = np.diag(h)
    cols = (fun(x + E) - fun(x - E)) / (2 * h[:, None])
    return cols.T


def _stable_equilibria(system, K, per_axis=9, iters=40):
    """Equilibria of xdot = f(x, sat(-K x)) in the domain other than the origin whose
    discrete closed loop is Schur stable. Vectorized damped Newton from a coarse grid."""
    lo, hi = system.domain
    n = system.n_states
    x = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], per_axis) for i in range(n)],
                             indexing="ij"), -1).reshape(-1, n)
    h = 1e-7 * system.scale

    def F(z):
        u = np.clip(z @ (-K.T), -system.u_max, system.u_max)
        return system.f(z, u)

    with np.errstate(all="ignore"):
        for _ in range(iters):
            fx = F(x)
            J = np.stack([(F(x + h[j] * np.eye(n)[j]) - F(x - h[j] * np.eye(n)[j])) / (2 * h[j])
                          for j in range(n)], axis=-1)
            ok = np.abs(np.linalg.det(J)) > 1e-12
            step = np.zeros_like(x)
            step[ok] = np.linalg.solve(J[ok], fx[ok][..., None])[..., 0]
            x = np.clip(x - step, lo, hi)
        res = np.linalg.norm(F(x) / system.scale, axis=1)
    roots = x[(res < 1e-9) & np.all(np.isfinite(x), axis=1)]
    roots = roots[np.linalg.norm(roots / system.scale, axis=1) > 1e-6]
    found = []
    for r in roots:
        if all(np.linalg.norm((r - q) / system.scale) > 1e-6 for q in found):
            found.append(r)
    stable = []
    for r in found:
        J = _jacobian(lambda z: rk4_step(system, z, K), r, system.scale)
        if np.max(np.abs(np.linalg.eigvals(J))) < 1.0:
            stable.append(r)
    return stable


def _simulate(system, K, X0, sets, horizon, radius, check_every):
    """Returns (inside mask over X0, total point-steps simulated, number of states still
    inside the domain at the horizon but in no attracting set).

    ``sets`` are attracting invariant sets (center, P, level, to_origin): entering one
    decides the state (inside when it is the origin's).
    """
    lo, hi = system.domain
    inv_scale = 1.0 / system.scale
    r2 = radius * radius
    n0 = len(X0)
    inside = np.zeros(n0, dtype=bool)
    idx = np.arange(n0)
    x = np.array(X0, dtype=float)
    ok = np.all((x >= lo) & (x <= hi), axis=1)
    work = 0
    undecided = 0
    with np.errstate(all="ignore"):
        for r in range(1, horizon + 1):
            x = rk4_step(system, x, K)
            work += len(x)
            ok &= np.all((x >= lo) & (x <= hi), axis=1)
            if r % check_every == 0 or r == horizon:
                done = ~ok
                for center, P, level, to_origin in sets:
                    d = x - center
                    hit = ok & (np.sum((d @ P) * d, axis=1) < level)
                    if to_origin:
                        inside[idx[hit]] = True
                    done |= hit
                if r == horizon:
                    open_ = ok & ~done
                    undecided = int(np.count_nonzero(open_))
                    inside[idx[open_ & (np.sum((x * inv_scale) ** 2, axis=1) <= r2)]] = True
                    break
                if done.any():
                    keep = ~done
                    x, idx, ok = x[keep], idx[keep], ok[keep]
                if len(x) == 0:
                    break
    return inside, work, undecided
