"""The shared level-set certifier: every Lyapunov-based estimator sizes its set here.

Given a candidate Lyapunov function V evaluated on the grid points x_i and on their
images Phi_K(x_i), the certified level is the largest c such that

* every grid point with 0 < V(x_i) < c has dV(x_i) = V(Phi_K(x_i)) - V(x_i) < -margin_i;
* the sublevel set stays in the domain: c <= min of V over the box boundary.

The estimate is ``{x : V(x) < c}``; on the grid, the points with ``V(x_i) < c``.

Modes (``mode=``):

``"grid"`` (default)
    margin 0: the paper's grid check. Sound on the grid points, not in between.
``"lipschitz"``
    Berkenkamp et al. (NeurIPS 2017): margin ``L_dV * r`` with r the largest distance
    from a state to its nearest grid point and ``L_dV = L_V (1 + L_Phi)``, the
    Lipschitz constants of V and Phi_K over the candidate set; every grid point with
    ``V < c + L_V r`` is checked and the boundary condition tightened by ``L_V r``, so
    the decrease holds between grid points too. dV vanishes at the origin faster than
    any margin, so the grid points within ``origin_cells`` cells of the origin are
    checked with margin 0 instead and the sublevel set inside that neighbourhood is
    taken as certified by the linearization (the caller only certifies Schur-stable
    gains). The Lipschitz constants are the maxima of |grad V| and |D Phi| over the
    grid points of the candidate set and their neighbours (analytic gradients where
    the estimator supplies them, finite differences on the grid otherwise): an
    estimate of the true bound, not an interval-arithmetic one.
``"clipped"``
    The reference implementation's semantics (safe_learning): margin 0 and no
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
        The decrease margin used (0 in grid and clipped modes).
    lipschitz_v, lipschitz_phi : array (...,)
        Lipschitz constants used (NaN outside the lipschitz mode).
    """

    level: np.ndarray
    inside: np.ndarray
    limited_by: np.ndarray
    margin: np.ndarray
    lipschitz_v: np.ndarray
    lipschitz_phi: np.ndarray


def _masked_min(values, mask):
    return np.where(mask, values, np.inf).min(axis=-1)


def certify(values, next_values, grid: StateGrid, *, mode: str = "grid", gradients=None,
            next_states=None, origin_cells: int = 1) -> Certificate:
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
    next_states : array (..., N, n)
        ``Phi_K(x_i)``; required in lipschitz mode.
    origin_cells : int
        Lipschitz mode: radius (in cells, Chebyshev) of the neighbourhood of the origin
        checked without margin.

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
        return _certify_lipschitz(V, dV, positive, grid, gradients, next_states, origin_cells)

    fails = positive & ~(dV < 0)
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
                       margin=np.zeros(lead), lipschitz_v=nan, lipschitz_phi=nan)


def _grid_gradient(grid: StateGrid, arr: np.ndarray, nlead: int) -> np.ndarray:
    """Finite-difference gradient of ``arr`` (lead..., *shape) along the grid axes:
    returns (lead..., *shape, n)."""
    axes = tuple(range(nlead, nlead + grid.ndim))
    g = np.gradient(arr, *grid.spacing, axis=axes)
    if grid.ndim == 1:
        g = [g]
    return np.stack(g, axis=-1)


def _dilate(grid: StateGrid, mask: np.ndarray) -> np.ndarray:
    lead = mask.shape[:-1]
    m = grid.reshape(mask)
    size = (1,) * len(lead) + (3,) * grid.ndim
    return scipy.ndimage.maximum_filter(m, size=size, mode="nearest").reshape(mask.shape)


def _certify_lipschitz(V, dV, positive, grid, gradients, next_states, origin_cells):
    if next_states is None:
        raise ValueError("lipschitz mode needs next_states (Phi_K at the grid points)")
    lead = V.shape[:-1]
    nl = len(lead)
    n = grid.ndim
    r = grid.cell_radius
    # Candidate set: what the plain grid check certifies, plus one cell around it.
    base = certify(V, V + dV, grid, mode="grid")
    region = _dilate(grid, base.inside | (V <= base.level[..., None]))
    if gradients is None:
        gradients = _grid_gradient(grid, grid.reshape(V), nl).reshape(lead + (grid.n_points, n))
    gnorm = np.linalg.norm(np.asarray(gradients, float), axis=-1)
    L_V = np.where(region, gnorm, 0.0).max(axis=-1)
    X = np.asarray(next_states, float).reshape(lead + grid.shape + (n,))
    jac = np.stack([_grid_gradient(grid, X[..., i], nl) for i in range(n)], axis=-2)
    jac = jac.reshape(lead + (grid.n_points, n, n))
    jnorm = np.linalg.norm(jac, ord=2, axis=(-2, -1))
    L_phi = np.where(region, jnorm, 0.0).max(axis=-1)
    margin = L_V * (1.0 + L_phi) * r

    # Grid points near the origin: checked without margin (linearization region).
    idx = np.indices(grid.shape).reshape(n, -1).T
    origin = grid.origin_index
    if origin is None:
        near = np.zeros(grid.n_points, bool)
    else:
        near = np.max(np.abs(idx - idx[origin]), axis=1) <= origin_cells
    margin_i = np.where(near, 0.0, margin[..., None])
    fails = positive & ~(dV < -margin_i)
    slack = L_V * r
    c_dec = _masked_min(V, fails) - slack
    c_box = V[..., grid.boundary].min(axis=-1) - slack
    level = np.minimum(c_dec, c_box)
    limited = np.where(c_dec < c_box, "decrease", "boundary")
    # The neighbourhood of the origin is certified by the linearization even when the
    # margin fails right outside it.
    c_near = _masked_min(V, ~near) - slack
    c_near = np.minimum(c_near, np.minimum(_masked_min(V, fails & near), c_box))
    level = np.maximum(np.maximum(level, c_near), 0.0)
    return Certificate(level=level, inside=V < level[..., None], limited_by=limited,
                       margin=margin, lipschitz_v=L_V, lipschitz_phi=L_phi)
