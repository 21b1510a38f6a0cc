"""The simulated reference ROA: every grid point simulated on the discrete closed loop,
classified three ways -- inside (converged), outside (left the domain or reached another
attractor), undecided (still on its way when the horizon ran out).

A framework service, not an estimator: the comparison, the audit, the plots and the
conformance suite call it, and the ``sampling`` estimator wraps it. Undecided points
are re-simulated from where they stopped with a doubling horizon up to ``max_horizon``;
what is still undecided then is reported as such, never counted as inside or as a
failure.

Speed: all gains' trajectories advance in one stacked array (one gain per row), and a
trajectory is dropped as soon as it leaves the domain or enters an attracting invariant
set (the origin's: the LQR-cost ellipsoid and the modal ellipsoid of the closed loop's
Jacobian, each at a fraction of its grid-certified level; or that of a stable equilibrium
other than the origin, which saturated pendulums have).

This module knows systems, closed loops, grids and the certifier; no estimator.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .certify import certify_values
from .closedloop import ClosedLoop, as_gains, rk4_step
from .grid import GridSet, StateGrid
from .lqr import cost_matrix
from .systems import ControlSystem

__all__ = ["ReferenceRoa", "reference_roa", "reference_roas", "simulate_membership"]


@dataclass(frozen=True, eq=False)
class ReferenceRoa(GridSet):
    """The three-valued simulated ROA of one gain on one grid.

    Attributes
    ----------
    K : array (m, n)
    inside, outside, undecided : bool arrays (N,)
        Converged to the origin; left the domain or reached another attractor; neither
        within ``horizon`` (after the doubling re-simulations). A partition of the grid.
    horizon : int
        First simulation horizon (steps of tau).
    max_horizon : int
        The longest horizon any undecided point was simulated for.
    steps : int
        Point-steps simulated (work).
    terminal_level : float
        Level of the origin's LQR-cost terminal ellipsoid (0 when none; the modal one,
        where certified, is among ``attractors``).
    spurious_attractors : int
        Stable equilibria other than the origin that were found.
    stable : bool
        False for a gain that is not Schur stable (then every point is outside).
    attractors : tuple
        The attracting invariant sets used, as (center, P, level, to_origin).
    """

    K: np.ndarray
    inside: np.ndarray
    outside: np.ndarray
    undecided: np.ndarray
    horizon: int
    max_horizon: int
    steps: int
    terminal_level: float
    spurious_attractors: int
    stable: bool = True
    attractors: tuple = field(default=(), repr=False)

    @property
    def n_undecided(self) -> int:
        return int(np.count_nonzero(self.undecided))


def reference_roa(
    system: ControlSystem,
    K,
    grid: StateGrid | None = None,
    *,
    horizon: int | None = None,
    max_horizon: int | None = None,
    radius: float | None = None,
    terminal_fraction: float = 0.5,
    check_every: int = 10,
) -> ReferenceRoa:
    """The simulated ROA of ``ClosedLoop(system, K)`` on ``grid``: see :func:`reference_roas`."""
    return reference_roas(
        system,
        np.asarray(K, float)[None],
        grid,
        horizon=horizon,
        max_horizon=max_horizon,
        radius=radius,
        terminal_fraction=terminal_fraction,
        check_every=check_every,
    )[0]


def reference_roas(
    system: ControlSystem,
    Ks,
    grid: StateGrid | None = None,
    *,
    horizon: int | None = None,
    max_horizon: int | None = None,
    radius: float | None = None,
    terminal_fraction: float = 0.5,
    check_every: int = 10,
) -> list[ReferenceRoa]:
    """Simulated three-valued ROAs of a batch of gains ``(G, m, n)``.

    Parameters
    ----------
    system : ControlSystem
    Ks : array (G, m, n)
    grid : StateGrid, optional
        Default ``StateGrid(system)``.
    horizon : int, optional
        Steps of tau; default the system's ``horizon`` hint.
    max_horizon : int, optional
        Undecided points are re-simulated with a doubling total horizon up to this many
        steps; default ``8 * horizon``. ``max_horizon = horizon`` simulates once.
    radius : float, optional
        A trajectory counts as converged when it ends within this domain-scaled radius
        of the origin; default the system's ``converge_radius`` hint.
    terminal_fraction : float
        Fraction of each certified quadratic level used as a terminal set (the origin's
        LQR-cost and modal ellipsoids, other stable equilibria's; 0: none, only the final
        radius test decides).
    check_every : int
        Steps between checks for finished trajectories.

    Returns
    -------
    list of ReferenceRoa
    """
    Ks = as_gains(system, Ks)
    grid = StateGrid(system) if grid is None else grid
    horizon = int(system.hint("horizon") if horizon is None else horizon)
    max_horizon = 8 * horizon if max_horizon is None else int(max_horizon)
    radius = float(system.hint("converge_radius") if radius is None else radius)
    if horizon < 1 or max_horizon < horizon:
        raise ValueError(f"need 1 <= horizon <= max_horizon, got {horizon} and {max_horizon}")
    if not 0.0 <= terminal_fraction < 1.0:
        raise ValueError(f"terminal_fraction must be in [0, 1), got {terminal_fraction!r}")
    N = grid.n_points
    # Schur stable without the estimates' margin (ClosedLoop.is_stable): a loop within
    # 1e-9 of the unit circle still has a basin, which the simulation may decide
    stable = [ClosedLoop(system, K).spectral_radius < 1.0 for K in Ks]
    out: list[ReferenceRoa | None] = [None] * len(Ks)
    todo = [g for g in range(len(Ks)) if stable[g]]
    for g in range(len(Ks)):
        if not stable[g]:
            z = np.zeros(N, bool)
            out[g] = ReferenceRoa(Ks[g], z, ~z, z.copy(), horizon, horizon, 0, 0.0, 0, stable=False)
    if not todo:
        return out  # type: ignore[return-value]
    sub = Ks[todo]
    # one gain: continue from this process's latest simulation of it that stopped at most
    # max_horizon steps in (see _PHASES), else simulate from the grid
    phases = (
        _phases_of(system, sub[0], grid, horizon, radius, terminal_fraction, check_every) if len(sub) == 1 else None
    )
    start = max((t for t in phases if t <= max_horizon), default=None) if phases else None
    if start is not None:
        sets, inside, work, open_, ends, longest = (copy.deepcopy(v) for v in phases[start])
        totals = [start]
    else:
        sets = [_attractors(system, K, grid, terminal_fraction) if terminal_fraction > 0 else [] for K in sub]
        inside, work, open_, ends = _simulate(system, sub, grid.points, sets, horizon, radius, check_every)
        longest = np.full(len(sub), horizon)
        totals = [horizon] * len(sub)
    for j in range(len(sub)):
        total = totals[j]
        while open_[j].any() and total < max_horizon:
            extra = min(total, max_horizon - total)  # doubling: simulate as long again
            idx = np.flatnonzero(open_[j])
            ins, w, op, en = _simulate(system, sub[j : j + 1], ends[j][idx], [sets[j]], extra, radius, check_every)
            inside[j, idx] = ins[0]
            open_[j, idx] = op[0]
            ends[j][idx] = en[0]
            work[j] += w[0]
            total += extra
            longest[j] = total
        totals[j] = total
    if phases is not None:
        phases[totals[0]] = copy.deepcopy((sets, inside, work, open_, ends, longest))
    for j, g in enumerate(todo):
        sg = sets[j]
        outside = ~inside[j] & ~open_[j]
        out[g] = ReferenceRoa(
            Ks[g],
            inside[j],
            outside,
            open_[j].copy(),
            horizon,
            int(longest[j]),
            int(work[j]),
            sg[0][2] if sg and sg[0][3] else 0.0,
            sum(not t[3] for t in sg),
            attractors=tuple(sg),
        )
    return out  # type: ignore[return-value]


#: The latest simulations of single gains in this process: key -> {total steps: state
#: after them}. A simulation is a function of the system, the gain, the grid and the
#: options, and the doubling re-simulation continues from the state it stopped at, so a
#: later call with a larger ``max_horizon`` (the report's true ROA after the ``sampling``
#: estimate of the same gain) goes on from there instead of simulating anew. Its
#: segments end at other step counts than a fresh simulation's (a review: max_horizon
#: 360 against 240, 18600 steps against 18620), so its reported horizon and steps may
#: differ, and its labels too where a trajectory is within the convergence radius at one
#: segment end and not at the other's (none seen: the labels matched in every case
#: tried). Two gains kept.
_PHASES: OrderedDict[tuple, dict] = OrderedDict()
_PHASES_KEPT = 2


def _phases_of(system, K, grid, horizon, radius, terminal_fraction, check_every) -> dict:
    """The stored states of one gain's simulation (an empty dict, stored, when none)."""
    key = (system.key(), np.asarray(K, float).tobytes(), grid.shape, horizon, radius, terminal_fraction, check_every)
    phases = _PHASES.pop(key, {})
    _PHASES[key] = phases
    while len(_PHASES) > _PHASES_KEPT:
        _PHASES.popitem(last=False)
    return phases


def simulate_membership(
    system: ControlSystem,
    reference: ReferenceRoa,
    x,
    *,
    horizon: int | None = None,
    radius: float | None = None,
    check_every: int = 10,
) -> np.ndarray:
    """Inside (converged within one ``horizon``) mask ``(M,)`` for arbitrary states ``x``
    (M, n), with the attracting sets of ``reference`` (the same gain)."""
    horizon = int(system.hint("horizon") if horizon is None else horizon)
    radius = float(system.hint("converge_radius") if radius is None else radius)
    return _simulate(
        system, reference.K[None], np.asarray(x, float), [list(reference.attractors)], horizon, radius, check_every
    )[0][0]


#: The fewest points per axis (by state dimension 1, 2, 3 and more) of the grid that sizes
#: the attracting sets. Sized on 5 and 7 points, pendulum_b's took in divergent states; a
#: review found no wrong label from 9 points on (2 states) and at 11 (3 states): 21 and 11
#: keep a margin over what was seen.
SIZING_POINTS = (41, 21, 11)


def _attractors(system, K, grid, terminal_fraction):
    """Sets known to be forward invariant and attracting, as (center, P, level, to_origin).

    The origin has two: the LQR-cost ellipsoid, and the modal ellipsoid of the closed
    loop's Jacobian at the origin (:func:`_modal_matrix`), which for a slowly converging
    gain reaches along the slow mode where the cost ellipsoid, steep there, does not: the
    trajectories that crawl along it are decided when they enter it instead of running
    out the horizon undecided. Each Schur-stable equilibrium other than the origin
    (saturated pendulums have them) gets one from its own linearization. Levels come
    from the shared certifier on the grid (one step of Phi from every grid point),
    scaled by ``terminal_fraction``; on a grid coarser than :data:`SIZING_POINTS` per
    axis, on a grid of that many instead (the certifier is sound on grid points only:
    sized on 5 or 7 points per axis, pendulum_b's cost ellipsoid took in states that
    end at its saturated equilibria, labelled inside).
    """
    if terminal_fraction == 0.0:
        return []
    need = SIZING_POINTS[min(system.n_states, len(SIZING_POINTS)) - 1]
    if min(grid.shape) < need:
        grid = StateGrid(system, need)
    X = grid.points
    Xn = rk4_step(system, X, K)
    origin = np.zeros(system.n_states)

    def step(z):
        return rk4_step(system, z, K)

    P_cost = cost_matrix(system, K)  # None within the stability margin: no LQR terminal set
    sets = [] if P_cost is None else [(origin, P_cost, True)]
    P_modal = _modal_matrix(_jacobian(step, origin, system.scale), system.domain)
    if P_modal is not None:
        sets.append((origin, P_modal, True))
    for xe in _stable_equilibria(system, K):
        J = _jacobian(step, xe, system.scale)
        sets.append((xe, scipy.linalg.solve_discrete_lyapunov(J.T, np.eye(len(xe))), False))
    out = []
    for center, P, to_origin in sets:
        d, dn = X - center, Xn - center
        level = certify_values(np.sum((d @ P) * d, axis=-1), np.sum((dn @ P) * dn, axis=-1), grid).level
        if level > 0:
            out.append((center, P, float(terminal_fraction * level), to_origin))
    return out


def _modal_matrix(J, domain, max_condition=1e8):
    """P of the modal norm of a Schur-stable map's Jacobian J, scaled to the domain.

    With J = T L T^-1 in its real modal form (a real eigenvector per real eigenvalue, the
    real and imaginary parts of one eigenvector per complex pair, so L is block diagonal
    with blocks |lambda| times a rotation), V(x) = sum_k (z_k / r_k)^2 of the modal
    coordinates z = T^-1 x decreases along the linearization for any positive weights
    that are equal within a pair: each real mode by lambda^2, each pair by |lambda|^2.
    r_k is how far mode k's direction reaches inside the domain (for a pair the smaller
    of its two), so the ellipsoid has every mode's extent in proportion, however slowly
    that mode decays. None when J has non-finite entries, is not diagonalizable in
    floating point (T's condition number above ``max_condition``) or V does not
    decrease along J (checked).
    """
    if not np.all(np.isfinite(J)):
        return None
    lam, T = np.linalg.eig(J)
    if np.max(np.abs(lam)) >= 1.0:
        return None
    lo, hi = (np.asarray(b, float) for b in domain)
    bound = np.minimum(-lo, hi)
    cols, groups = [], []
    for i in np.argsort(-np.abs(lam), kind="stable"):
        im = lam[i].imag / max(1.0, abs(lam[i]))
        if im > 1e-12:  # a complex pair, at its member of positive imaginary part
            groups.append([len(cols), len(cols) + 1])
            cols += [T[:, i].real, T[:, i].imag]
        elif im >= -1e-12:  # a real mode
            groups.append([len(cols)])
            cols.append(T[:, i].real)
    B = np.array(cols).T
    if B.shape != J.shape or np.linalg.cond(B) > max_condition:
        return None
    reach = np.array([np.min(bound / np.maximum(np.abs(v), 1e-300)) for v in B.T])
    for g in groups:
        reach[g] = reach[g].min()
    Binv = np.linalg.inv(B)
    P = Binv.T @ np.diag(1.0 / reach**2) @ Binv
    P = 0.5 * (P + P.T)
    if np.max(np.linalg.eigvalsh(J.T @ P @ J - P)) >= 0.0:
        return None
    return P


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
    x = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], per_axis) for i in range(n)], indexing="ij"), -1).reshape(
        -1, n
    )
    h = 1e-7 * system.scale

    def F(z):
        u = np.clip(z @ (-K.T), -system.u_max, system.u_max)
        return system.f(z, u)

    with np.errstate(all="ignore"):
        for _ in range(iters):
            fx = F(x)
            J = np.stack(
                [(F(x + h[j] * np.eye(n)[j]) - F(x - h[j] * np.eye(n)[j])) / (2 * h[j]) for j in range(n)], axis=-1
            )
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


def _in_box(x, lo, hi):
    """Rows of ``x`` (N, n) inside the box [lo, hi], column by column: the same mask as
    ``np.all((x >= lo) & (x <= hi), axis=1)`` at a tenth of its cost (numpy reduces
    along a short last axis slowly; this runs every simulated step)."""
    ok = x[:, 0] >= lo[0]
    ok &= x[:, 0] <= hi[0]
    for i in range(1, x.shape[1]):
        ok &= x[:, i] >= lo[i]
        ok &= x[:, i] <= hi[i]
    return ok


def _simulate(system, Ks, X0, sets, horizon, radius, check_every):
    """Simulate every state of ``X0`` (N, n) under every gain of ``Ks`` (G, m, n).

    ``sets[g]`` are gain g's attracting invariant sets (center, P, level, to_origin):
    entering one decides the state (inside when it is the origin's).

    Returns (inside (G, N), point-steps simulated (G,), undecided (G, N): still in the
    domain at the horizon, in no attracting set and not within ``radius``, and their
    end states (G, N, n), NaN elsewhere).
    """
    lo, hi = system.domain
    inv_scale = 1.0 / system.scale
    r2 = radius * radius
    G, N = len(Ks), len(X0)
    inside = np.zeros((G, N), dtype=bool)
    gi = np.repeat(np.arange(G), N)  # rows stay sorted by gain under compaction
    si = np.tile(np.arange(N), G)
    x = np.tile(np.asarray(X0, dtype=float), (G, 1))
    K_rows = Ks[0] if G == 1 else Ks[gi]
    ok = _in_box(x, lo, hi)
    work = np.zeros(G, dtype=np.int64)
    undecided = np.zeros((G, N), dtype=bool)
    ends = np.full((G, N, system.n_states), np.nan)
    with np.errstate(all="ignore"):
        for r in range(1, horizon + 1):
            x = rk4_step(system, x, K_rows)
            ok &= _in_box(x, lo, hi)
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
                    conv = open_ & (np.sum((x * inv_scale) ** 2, axis=1) <= r2)
                    inside[gi[conv], si[conv]] = True
                    still = open_ & ~conv
                    undecided[gi[still], si[still]] = True
                    ends[gi[still], si[still]] = x[still]
                    break
                if done.any():
                    keep = ~done
                    x, gi, si, ok = x[keep], gi[keep], si[keep], ok[keep]
                    if G > 1:
                        K_rows = K_rows[keep]
                if len(x) == 0:
                    break
    return inside, work, undecided, ends
