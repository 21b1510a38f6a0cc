"""The shared level-set certifier: every Lyapunov-based estimator sizes its set here.

Given a candidate Lyapunov function V evaluated on the grid points x_i and on their
images Phi_K(x_i), the certified level is the largest c such that

* every grid point with 0 < V(x_i) < c has dV(x_i) = V(Phi_K(x_i)) - V(x_i) < -margin_i;
* the sublevel set stays in the domain: c <= min of V over the box boundary.

The estimate is ``{x : V(x) < c}``; on the grid, the points with ``V(x_i) < c``.

Modes (``mode=``):

``"grid"`` (default)
    the paper's grid check, with no margin beyond rounding: a decrease must exceed
    ``ROUNDING * V(x_i)`` (1e-12 relative), so that an equilibrium (dV = 0 exactly,
    computed as +-1e-16 depending on how V was evaluated) always fails. Sound on the
    grid points, not in between.
``"lipschitz"``
    Sound between grid points (Berkenkamp et al., NeurIPS 2017): the margin at x_i is
    ``L_dV,i * r`` with r the largest distance from a state to its nearest grid point and
    ``L_dV,i`` a local Lipschitz constant of dV over x_i's grid cell; every grid point
    with ``V(x_i) - L_V,i r < c`` is checked, and the boundary condition is tightened the
    same way, so a state between grid points is covered by its nearest one. Local
    constants (not the global ``L_V (1 + L_Phi)``) matter: with tau = 0.01, dV is O(tau)
    and a global bound swallows it. dV vanishes at the origin faster than any margin, so
    near the origin the margin is replaced by the linearization: below the level where
    dV stays within half of its quadratic part 0.5 x^T H x (H the Hessian of dV at the
    origin, negative definite), the decrease is carried by the linearized dynamics.
    The local constants are the maxima of
    |grad V| (analytic where the estimator supplies it) and |grad dV| (finite
    differences) over the 3^n neighbourhood of each grid point: an estimate of the
    true bound, not an interval-arithmetic one.
``"clipped"``
    The reference implementation's semantics (safe_learning): the grid mode's margin and no
    containment condition; the set is the grid points below the first failing level,
    even where the sublevel set would leave the domain. Only for reproducing the
    reference; not comparable to the others.

This module knows only arrays and grids: nothing of systems or estimators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from .grid import StateGrid

__all__ = ["certify", "Certificate", "MODES"]

MODES = ("grid", "lipschitz", "clipped")
#: Relative decrease a grid point must exceed in the grid and clipped modes: far above
#: the rounding of any evaluation of V (1e-15), far below any real decrease per step.
ROUNDING = 1e-12


@dataclass(frozen=True)
class Certificate:
    """Result of :func:`certify`.

    Attributes
    ----------
    level : array (...,)
        Certified level c (0 when nothing but the origin could be certified).
    inside : bool array (..., N)
        Grid points with ``V < c``.
    limited_by : array of str (...,)
        ``"decrease"`` (a point failed the decrease condition), ``"boundary"`` (the
        sublevel set reached the domain boundary) or ``"none"``.
    margin : array (...,)
        The largest decrease margin applied inside the set (0 in grid and clipped modes:
        their rounding floor ``ROUNDING * V`` is not counted).
    lipschitz_v, lipschitz_dv : array (...,)
        Largest local Lipschitz constants of V and dV used inside the set (NaN outside
        the lipschitz mode).
    """

    level: np.ndarray
    inside: np.ndarray
    limited_by: np.ndarray
    margin: np.ndarray
    lipschitz_v: np.ndarray
    lipschitz_dv: np.ndarray


def _masked_min(values, mask):
    return np.where(mask, values, np.inf).min(axis=-1)


def certify(values, next_values, grid: StateGrid, *, mode: str = "grid",
            gradients=None) -> Certificate:
    """Certified level of V on ``grid``, vectorized over leading (gain) dimensions.

    Parameters
    ----------
    values : array (..., N)
        ``V(x_i)`` at the grid points.
    next_values : array (..., N)
        ``V(Phi_K(x_i))``.
    grid : StateGrid
    mode : {"grid", "lipschitz", "clipped"}
    gradients : array (..., N, n), optional
        ``grad V(x_i)`` (lipschitz mode; finite differences of ``values`` if omitted).

    Returns
    -------
    Certificate
    """
    if mode not in MODES:
        raise ValueError(f"unknown certifier mode {mode!r}; use one of {MODES}")
    V = np.asarray(values, dtype=float)
    Vn = np.asarray(next_values, dtype=float)
    if V.shape != Vn.shape or V.shape[-1] != grid.n_points:
        raise ValueError(f"values {V.shape} and next_values {Vn.shape} must both end in the "
                         f"grid size {grid.n_points}")
    if np.isnan(V).any():
        raise ValueError("V is NaN at some grid points")
    dV = Vn - V  # NaN (overflowing trajectories) compares False below: a violation
    positive = V > 0
    lead = V.shape[:-1]

    if mode == "lipschitz":
        return _certify_lipschitz(V, dV, positive, grid, gradients)

    fails = positive & ~(dV < -ROUNDING * V)
    c_dec = _masked_min(V, fails)
    if mode == "grid":
        c_box = V[..., grid.boundary].min(axis=-1)
    else:
        c_box = np.full(lead, np.inf)
    level = np.minimum(c_dec, c_box)
    limited = np.where(c_dec < c_box, "decrease", "boundary")
    none = ~np.isfinite(level)
    if none.any():  # nothing failed and no containment: every grid point
        level = np.where(none, np.nextafter(V.max(axis=-1), np.inf), level)
        limited = np.where(none, "none", limited)
    nan = np.full(lead, np.nan)
    return Certificate(level=level, inside=V < level[..., None], limited_by=limited,
                       margin=np.zeros(lead), lipschitz_v=nan, lipschitz_dv=nan)


def _grid_gradient(grid: StateGrid, arr: np.ndarray, nlead: int) -> np.ndarray:
    """Finite-difference gradient of ``arr`` (lead..., *shape) along the grid axes:
    returns (lead..., *shape, n)."""
    axes = tuple(range(nlead, nlead + grid.ndim))
    g = np.gradient(arr, *grid.spacing, axis=axes)
    if grid.ndim == 1:
        g = [g]
    return np.stack(g, axis=-1)


def _local_max(grid: StateGrid, a: np.ndarray) -> np.ndarray:
    """Max of ``a`` (lead..., N) over each point's 3^n grid neighbourhood."""
    lead = a.shape[:-1]
    size = (1,) * len(lead) + (3,) * grid.ndim
    a = np.where(np.isfinite(a), a, np.inf)
    return scipy.ndimage.maximum_filter(grid.reshape(a), size=size, mode="nearest").reshape(a.shape)


def _origin_hessian(grid: StateGrid, a: np.ndarray) -> np.ndarray:
    """Central-difference Hessian at the origin grid point of ``a`` (lead..., N):
    returns (lead..., n, n)."""
    o = np.unravel_index(grid.origin_index, grid.shape)
    A = grid.reshape(a)
    n, h = grid.ndim, grid.spacing
    nl = a.ndim - 1

    def at(offset):
        idx = tuple(oi + di for oi, di in zip(o, offset))
        return A[(Ellipsis,) + idx] if nl else A[idx]

    H = np.empty(a.shape[:-1] + (n, n))
    e = np.eye(n, dtype=int)
    for i in range(n):
        H[..., i, i] = (at(e[i]) - 2 * at(0 * e[i]) + at(-e[i])) / h[i] ** 2
        for j in range(i):
            H[..., i, j] = H[..., j, i] = (at(e[i] + e[j]) - at(e[i] - e[j]) - at(e[j] - e[i])
                                           + at(-e[i] - e[j])) / (4 * h[i] * h[j])
    return H


def _linear_region(V, dV, positive, grid):
    """Level c_lin below which dV is within half of its quadratic (linearized) part
    0.5 x^T H x, with H the Hessian of dV at the origin, negative definite: there the
    linearization carries the decrease, between grid points too."""
    lead = V.shape[:-1]
    if grid.origin_index is None or min(grid.shape) < 3:
        return np.zeros(lead)
    o = np.unravel_index(grid.origin_index, grid.shape)
    if any(oi == 0 or oi == s - 1 for oi, s in zip(o, grid.shape)):
        return np.zeros(lead)
    H = _origin_hessian(grid, dV)
    neg_def = np.linalg.eigvalsh(H)[..., -1] < 0
    X = grid.points
    q = 0.5 * np.einsum("ni,...ij,nj->...n", X, H, X)
    bad = positive & ~(dV <= 0.5 * q)
    return np.where(neg_def, _masked_min(V, bad), 0.0)


def _certify_lipschitz(V, dV, positive, grid, gradients):
    lead = V.shape[:-1]
    nl = len(lead)
    n = grid.ndim
    r = grid.cell_radius
    if gradients is None:
        gradients = _grid_gradient(grid, grid.reshape(V), nl).reshape(lead + (grid.n_points, n))
    L_V = _local_max(grid, np.linalg.norm(np.asarray(gradients, float), axis=-1))
    with np.errstate(invalid="ignore"):
        g_dV = _grid_gradient(grid, grid.reshape(dV), nl).reshape(lead + (grid.n_points, n))
    L_dV = _local_max(grid, np.linalg.norm(g_dV, axis=-1))
    c_lin = _linear_region(V, dV, positive, grid)
    near = V < c_lin[..., None]
    margin = np.where(near, 0.0, L_dV * r)
    fails = positive & ~(dV < -margin)
    # A state x with V(x) < c lies within r of a grid point x_i with V(x_i) < c + L_V,i r:
    # every such grid point must pass, and the box boundary must stay above c likewise.
    low = V - L_V * r
    c_dec = _masked_min(low, fails)
    c_box = _masked_min(low, grid.boundary)
    level = np.minimum(c_dec, c_box)
    limited = np.where(c_dec < c_box, "decrease", "boundary")
    # The linear region is certified by the linearization even when the margin fails
    # right outside it.
    level = np.maximum(np.maximum(level, np.minimum(c_lin, c_box)), 0.0)
    inside = V < level[..., None]
    worst = np.where(inside, margin, 0.0).max(axis=-1)
    return Certificate(level=level, inside=inside, limited_by=limited, margin=worst,
                       lipschitz_v=np.where(inside, L_V, 0.0).max(axis=-1),
                       lipschitz_dv=np.where(inside, L_dV, 0.0).max(axis=-1))
