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
    supports_batch = True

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
        return self._estimate_batch(system, [loop], grid)[0]

    def _estimate_batch(self, system, loops, grid):
        # All gains' trajectories advance in one stacked array (one gain per row), so the
        # per-step overhead of numpy is shared: what makes a PSO iteration on a small
        # grid cheap.
        horizon = system.horizon if self.horizon is None else int(self.horizon)
        radius = system.converge_radius if self.radius is None else float(self.radius)
        Ks = np.stack([lp.K for lp in loops])
        sets = [self._attractors(system, lp, grid) for lp in loops]
        inside, steps, undecided = _simulate(system, Ks, grid.points, sets, horizon, radius, self.check_every)
        out = []
        for g, loop in enumerate(loops):
            def membership(x, _K=loop.K, _sets=sets[g]):
                x = as_states(system, x)
                return _simulate(system, _K[None], x, [_sets], horizon, radius, self.check_every)[0][0]

            sg = sets[g]
            out.append(self.make_estimate(
                system, loop.K, grid, inside=inside[g], membership=membership,
                diagnostics={"horizon": horizon, "radius": radius,
                             "terminal_level": sg[0][2] if sg and sg[0][3] else 0.0,
                             "spurious_attractors": sum(not t[3] for t in sg),
                             "steps_simulated": int(steps[g]),
                             "undecided_fraction": undecided[g] / grid.n_points}))
        return out


def _jacobian(fun, x, scale):
    """Central-difference Jacobian of ``fun`` (rows in, rows out) at one state."""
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


def _simulate(system, Ks, X0, sets, horizon, radius, check_every):
    """Simulate every state of ``X0`` (N, n) under every gain of ``Ks`` (G, m, n).

    ``sets[g]`` are gain g's attracting invariant sets (center, P, level, to_origin):
    entering one decides the state (inside when it is the origin's).

    Returns (inside (G, N), point-steps simulated (G,), states still in the domain at
    the horizon but in no attracting set (G,)).
    """
    lo, hi = system.domain
    inv_scale = 1.0 / system.scale
    r2 = radius * radius
    G, N = len(Ks), len(X0)
    inside = np.zeros((G, N), dtype=bool)
    gi = np.repeat(np.arange(G), N)          # rows stay sorted by gain under compaction
    si = np.tile(np.arange(N), G)
    x = np.tile(np.asarray(X0, dtype=float), (G, 1))
    K_rows = Ks[0] if G == 1 else Ks[gi]
    ok = np.all((x >= lo) & (x <= hi), axis=1)
    work = np.zeros(G, dtype=np.int64)
    undecided = np.zeros(G, dtype=np.int64)
    with np.errstate(all="ignore"):
        for r in range(1, horizon + 1):
            x = rk4_step(system, x, K_rows)
            ok &= np.all((x >= lo) & (x <= hi), axis=1)
            if r % check_every == 0 or r == horizon:
                bounds = np.searchsorted(gi, np.arange(G + 1))
                work += (r - (r - 1) // check_every * check_every) * np.diff(bounds)
                done = ~ok
                for g in range(G):
                    a, b = bounds[g], bounds[g + 1]
                    if a == b:
                        continue
                    for center, P, level, to_origin in sets[g]:
                        d = x[a:b] - center
                        hit = ok[a:b] & (np.sum((d @ P) * d, axis=1) < level)
                        if to_origin:
                            inside[g, si[a:b][hit]] = True
                        done[a:b] |= hit
                if r == horizon:
                    open_ = ok & ~done
                    undecided += np.bincount(gi[open_], minlength=G)
                    conv = open_ & (np.sum((x * inv_scale) ** 2, axis=1) <= r2)
                    inside[gi[conv], si[conv]] = True
                    break
                if done.any():
                    keep = ~done
                    x, gi, si, ok = x[keep], gi[keep], si[keep], ok[keep]
                    if G > 1:
                        K_rows = K_rows[keep]
                if len(x) == 0:
                    break
    return inside, work, undecided
