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
    a cell also passes by covering the ratio ``rho = dV / q`` (q = 0.5 x^T H x, H the
    Hessian of dV at the origin by central differences, negative definite): dV < 0
    exactly where rho > 0, and rho tends to 1 at the origin instead of vanishing, so
    ``rho(x_i) - L_rho,i r > 0`` decides the cells at and around the origin (the origin's
    own cell included). (This replaced a "linear region" checked at grid points only,
    with no covering: on coarse grids it held most of the set -- a quadratic V on
    pendulum_b at K = (14.711, -0.227), 11 points per axis, got the grid mode's level, and
    469 of 2000 sampled states in it did not converge; now level 0 there.)
    The local constants are the maxima of
    |grad V| (analytic where the estimator supplies it) and |grad dV| (finite
    differences) over the 3^n neighbourhood of each grid point: an estimate of the
    true bound, not an interval-arithmetic one.
``"verified"``
    A proof for every state, not only the grid points (only through
    :func:`certify_lyapunov`): the reported level c satisfies, for the real-arithmetic
    closed loop ``step`` (one RK4 step, saturated input held) and every x,
    ``V(Phi(x)) - V(x) < 0`` for x != 0 in ``{V < c}``, and ``c <=`` a rigorous lower
    bound of V on the faces of the domain box. How:

    * the domain is tiled by the grid cells; a cell that cannot meet ``{V < c}`` (its
      lower bound of V is >= c) is not needed;
    * on a cell X with centre x_c, dV(x) <= dV(x_c) + sum_i |G_i| r_i with G an interval
      enclosure of grad dV over X (mean-value form). ``step`` runs on
      :class:`~roacompare.interval.Dual` states (intervals with forward-mode
      derivatives: Phi(X) and its Jacobian J = I + D), and
      ``grad dV = [grad V(Phi) - grad V(x)] + D^T grad V(Phi)`` with the bracket
      ``H_V(hull) Delta(X)``, ``Delta = Phi - x`` itself enclosed by a mean-value form:
      every term is O(tau), so the O(tau) decrease is not swamped by the dependency
      between V(Phi(x)) and V(x). The saturation's slope enclosure is [0, 1] where it
      may switch inside the cell;
    * branch and bound: inconclusive cells are halved along every axis, up to
      ``max_depth`` times and ``budget`` evaluated boxes; a centre with dV >= 0 refutes
      every larger level. An unproved box lowers the level to its lower bound of V, so
      an unfinished proof is a smaller level (or 0), never a claim;
    * near the origin dV is second order and no cell bound is conclusive. There the proof
      is a second-order form on a box B0 = [-r, r] (the largest r = 2^k grid spacings that
      passes): with Phi(0) = 0 and grad V(0) = 0 checked exactly on intervals,
      ``dV(x) = x^T N(x) x`` with N in ``H_V(B0) D(B0) + 0.5 D^T H_V(hull) D``; the
      interval matrix's symmetric part S is negative definite (centre's largest eigenvalue
      plus the Frobenius norm of the radius below 0, for S or for its congruence
      ``T^T S T`` that makes the centre about -I), so dV < 0 on B0 minus the origin.
      Without that proof nothing is proved (``limited_by="origin"``);
    * rounding: every interval operation rounds outward (see :mod:`roacompare.interval`).

    V must carry three enclosure hooks, boxes ``lo, hi`` of shape (M, n):
    ``V.enclose(lo, hi) -> (vlo, vhi)`` (M,), ``V.gradient_enclose(lo, hi)`` -> bounds
    (M, n), ``V.hessian_enclose(lo, hi)`` -> bounds (M, n, n), all rigorous; with
    ``grad V(0) = 0``. :func:`roacompare.quadratic_form` provides them (exact ranges for
    x^T P x). An optional fourth, ``V.enclose_upper(lo, hi) -> vhi`` (M,), gives the
    upper bounds of ``V.enclose`` alone where they cost less than both (the component
    test below needs only those; ``sos`` has it). A V without the three raises
    :class:`VerificationUnavailable` (an :class:`EstimationError` and a ValueError) naming
    what is missing; so does a closed loop that does not run on interval arrays (a numpy
    function the interval types do not support).

    The proved set. For a V that declares itself convex (an attribute ``V.convex`` that
    is True: V is a convex function on all of R^n, as ``x^T P x`` with P positive
    semidefinite; :func:`roacompare.quadratic_form` sets it when P is positive definite)
    ``{V < c}`` is convex, hence connected, and inside the box: the certificate's
    ``inside`` is ``V < c`` on the grid and ``membership`` is None (``V(x) < c`` decides
    for any state). For every other V, ``{V < c}`` may have several components, and only
    the one holding the origin, C, is proved invariant: Phi is continuous with
    Phi(0) = 0 and V(Phi(x)) < V(x) on C, so Phi(C) is connected, holds 0 and lies in
    ``{V < c}``, hence in C; C meets no face of the box (V >= c there), so it lies inside
    the domain. Another component may well be left by its states. The certificate then
    reports, rigorously from the inside (it may leave out states of C, never take in
    others):

    * ``inside``: the grid points with ``V < c`` joined to the origin by grid edges whose
      segment lies in ``{V < c}`` (enclosed maximum of V on the segment below c), the
      origin's own grid point, or, off the grid, a point whose box with the origin lies in
      ``{V < c}``, as seed;
    * ``membership(x)`` for states (M, n): x in the domain box and the box spanned by x
      and a corner of x's grid cell that is in ``inside`` lies in ``{V < c}`` (enclosed
      maximum below c).

    ``limited_by`` says what stopped the level: ``"boundary"``,
    ``"decrease"`` (a refuted state, or the grid level), ``"depth"`` / ``"budget"``
    (unproved boxes left), ``"origin"``. The certificate also carries ``verified``,
    ``grid_level`` (grid mode on the same V), ``cells_evaluated``, ``cells_split``,
    ``verify_time`` and ``origin_box``.
``"clipped"``
    The reference implementation's semantics (safe_learning): the grid mode's margin and no
    containment condition; the set is the grid points below the first failing level,
    even where the sublevel set would leave the domain. Only for reproducing the
    reference; not comparable to the others.

Two entry points: :func:`certify` takes V and V(Phi(x)) already evaluated on the grid
(arrays, vectorized over gains); :func:`certify_lyapunov` is the front end every
Lyapunov estimator calls: it takes the function V (optionally its gradient) and the
closed loop, and owns which successors are computed (only the points below the boundary
minimum, in increasing V, up to the first failing one), the gradients of the lipschitz
mode and the exploitation of symmetry, so a new mode is added in one place.

This module knows only arrays, grids and maps: nothing of systems or estimators.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from .estimator import EstimationError, check_count
from .grid import StateGrid

__all__ = [
    "certify",
    "certify_lyapunov",
    "Certificate",
    "MODES",
    "VerificationUnavailable",
    "declares_convex",
    "odd_successors",
]

MODES = ("grid", "lipschitz", "clipped", "verified")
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
        Grid points with ``V < c``; in verified mode, for a V not declared convex, only
        those proved to lie in the component of ``{V < c}`` holding the origin.
    limited_by : array of str (...,)
        ``"decrease"`` (a point failed the decrease condition), ``"boundary"`` (the
        sublevel set reached the domain boundary) or ``"none"``.
    margin : array (...,)
        The largest decrease margin applied inside the set (0 in grid and clipped modes:
        their rounding floor ``ROUNDING * V`` is not counted).
    lipschitz_v, lipschitz_dv : array (...,)
        Largest local Lipschitz constants of V and dV used inside the set (NaN outside
        the lipschitz mode).
    values, next_values : array (N,) or None
        From :func:`certify_lyapunov`: V on the grid and V(Phi(x)) where it was computed
        (``inf`` where the successor was not needed).
    verified : bool or None
        Verified mode only (None otherwise): True when ``level > 0`` carries a proof for
        every state of ``{V < level}`` (decrease and containment); False when nothing
        could be proved (level 0). An unfinished proof is a smaller level, never a claim.
    grid_level : float or None
        Verified mode: the grid-mode level of the same V, for reference.
    cells_evaluated, cells_split : int
        Verified mode: boxes whose decrease bound was evaluated, and boxes split by the
        branch and bound.
    verify_time : float
        Verified mode: seconds of the proof (after the grid-mode level).
    origin_box : array (2, n) or None
        Verified mode: the box around the origin proved by the second-order (Hessian)
        form, where no cell bound can be conclusive; None when that proof failed.
    membership : callable or None
        Verified mode, for a V that does not declare itself convex: ``membership(x)``
        (states (M, n) -> bool (M,)) is True only for states of the proved set, the
        connected component of ``{V < level}`` holding the origin (see the verified mode
        in the module docstring); ``inside`` is the same set on the grid. None where
        ``V(x) < level`` (inside the domain) is the proved set.
    """

    level: np.ndarray
    inside: np.ndarray
    limited_by: np.ndarray
    margin: np.ndarray
    lipschitz_v: np.ndarray
    lipschitz_dv: np.ndarray
    values: np.ndarray | None = None
    next_values: np.ndarray | None = None
    verified: bool | None = None
    grid_level: float | None = None
    cells_evaluated: int = 0
    cells_split: int = 0
    verify_time: float = float("nan")
    origin_box: np.ndarray | None = None
    membership: object = None


def _masked_min(values, mask):
    return np.where(mask, values, np.inf).min(axis=-1)


def certify(values, next_values, grid: StateGrid, *, mode: str = "grid", gradients=None) -> Certificate:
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
    if mode == "verified":
        raise ValueError(
            "the verified mode proves the decrease between grid points: it needs V and the "
            "closed loop, not values on the grid; use certify_lyapunov(V, step, grid, "
            "mode='verified')"
        )
    V = np.asarray(values, dtype=float)
    Vn = np.asarray(next_values, dtype=float)
    if V.shape != Vn.shape or V.shape[-1] != grid.n_points:
        raise ValueError(f"values {V.shape} and next_values {Vn.shape} must both end in the grid size {grid.n_points}")
    if np.isnan(V).any():
        raise ValueError("V is NaN at some grid points")
    dV = Vn - V  # NaN (overflowing trajectories) compares False below: a violation
    positive = V > 0
    lead = V.shape[:-1]

    if mode == "lipschitz":
        return _certify_lipschitz(V, dV, positive, grid, gradients)

    nonpos = _nonpositive(V, positive, grid)
    fails = positive & ~(dV < -ROUNDING * V) | nonpos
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
    level = np.where(nonpos.any(axis=-1), 0.0, level)
    nan = np.full(lead, np.nan)
    return Certificate(
        level=level,
        inside=(V < level[..., None]) & ~nonpos,
        limited_by=limited,
        margin=np.zeros(lead),
        lipschitz_v=nan,
        lipschitz_dv=nan,
    )


def _nonpositive(V, positive, grid):
    """The grid points other than the origin where V <= 0, and the origin where V < 0. V
    must be positive away from the origin: such a point lies in every ``{V < c}``, c > 0,
    so it counts as a failure and the level is 0 (nothing certified). A V negative
    somewhere (an SOS or network V off by its solver's tolerance) used to pass
    unchecked, with a negative grid-mode level."""
    nonpos = ~positive
    if grid.origin_index is not None:
        nonpos[..., grid.origin_index] = V[..., grid.origin_index] < 0
    return nonpos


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
            H[..., i, j] = H[..., j, i] = (at(e[i] + e[j]) - at(e[i] - e[j]) - at(e[j] - e[i]) + at(-e[i] - e[j])) / (
                4 * h[i] * h[j]
            )
    return H


def _fitted_hessian(grid: StateGrid, a: np.ndarray):
    """The Hessian at an origin between grid points of ``a`` (lead..., N), a function with
    a(0) = 0 and grad a(0) = 0 (dV), fitted by least squares to ``a(x) = x^T H x / 2`` on
    the grid points around the origin (per axis two on each side of 0, or 0 and one on
    each side where 0 is a grid coordinate); returns (lead..., n, n), or None where the
    origin lies outside such a block of the grid."""
    n = grid.ndim
    blocks = []
    for ax in grid.axes:
        k = int(np.searchsorted(ax, 0.0))  # ax[k - 1] < 0 <= ax[k]
        if k < len(ax) and ax[k] == 0.0:
            lo, hi = k - 1, k + 2
        else:
            lo, hi = k - 2, k + 2
        if lo < 0 or hi > len(ax):
            return None
        blocks.append(np.arange(lo, hi))
    idx = np.stack([b.ravel() for b in np.meshgrid(*blocks, indexing="ij")], axis=-1)  # (4^n, n)
    flat = np.ravel_multi_index(tuple(idx.T), grid.shape)
    X = grid.points[flat]
    pairs = [(i, j) for i in range(n) for j in range(i + 1)]
    # x^T H x / 2 = sum_i H_ii x_i^2 / 2 + sum_{i>j} H_ij x_i x_j
    M = np.stack([X[:, i] * X[:, j] * (0.5 if i == j else 1.0) for i, j in pairs], axis=-1)
    coef = np.linalg.lstsq(M, np.moveaxis(a[..., flat], -1, 0).reshape(len(flat), -1), rcond=None)[0]
    H = np.empty((int(np.prod(a.shape[:-1], dtype=int)), n, n))
    for c, (i, j) in zip(coef, pairs):
        H[:, i, j] = H[:, j, i] = c
    return H.reshape(a.shape[:-1] + (n, n))


def _ratio_test(V, dV, grid, r):
    """Cells where the decrease holds by covering the ratio ``rho = dV / q`` instead of dV
    (q = 0.5 x^T H x, H the Hessian of dV at the origin by central differences): where q
    is negative definite, dV(x) < 0 exactly where rho(x) > 0, and rho, unlike dV, does not
    vanish at the origin (it tends to 1), so its covering ``rho(x_i) - L_rho,i r > 0``
    (L_rho the local maximum of |grad rho| over the 3^n neighbourhood) decides the cells
    at and around the origin, where every dV margin fails. An origin between grid points
    (an asymmetric domain, an even number of points per axis) gets H fitted to dV on the
    grid points around it (:func:`_fitted_hessian`), and the coverings of the points
    around it decide its cell. False everywhere when H is not negative definite or the
    origin is not inside the grid (a grid point of its own, or two on each side per axis)."""
    lead = V.shape[:-1]
    none = np.zeros(V.shape, bool)
    if min(grid.shape) < 3:
        return none
    if grid.origin_index is not None:
        o = np.unravel_index(grid.origin_index, grid.shape)
        if any(oi == 0 or oi == s - 1 for oi, s in zip(o, grid.shape)):
            return none
        H = _origin_hessian(grid, dV)
    else:
        H = _fitted_hessian(grid, dV)
        if H is None:
            return none
    neg_def = np.linalg.eigvalsh(H)[..., -1] < 0
    X = grid.points
    q = 0.5 * np.einsum("ni,...ij,nj->...n", X, H, X)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(q < 0, dV / np.where(q < 0, q, -1.0), -np.inf)
    if grid.origin_index is not None:
        rho[..., grid.origin_index] = 1.0
    with np.errstate(invalid="ignore"):
        g = _grid_gradient(grid, grid.reshape(np.where(np.isfinite(rho), rho, np.nan)), len(lead))
    L_rho = _local_max(grid, np.linalg.norm(g.reshape(lead + (grid.n_points, grid.ndim)), axis=-1))
    with np.errstate(invalid="ignore"):
        ok = rho - L_rho * r > 0
    return ok & neg_def[..., None]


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
    margin = L_dV * r
    # a grid point's cell passes by the dV margin or by the ratio's (near the origin)
    passes = (dV < -margin) | _ratio_test(V, dV, grid, r)
    check = positive.copy()
    if grid.origin_index is not None:
        check[..., grid.origin_index] = True  # the origin's cell must pass too
    nonpos = _nonpositive(V, positive, grid)
    fails = check & ~passes | nonpos
    # A state x with V(x) < c lies within r of a grid point x_i with V(x_i) < c + L_V,i r:
    # every such grid point must pass, and the box boundary must stay above c likewise.
    low = V - L_V * r
    c_dec = _masked_min(low, fails)
    c_box = _masked_min(low, grid.boundary)
    level = np.maximum(np.minimum(c_dec, c_box), 0.0)
    limited = np.where(c_dec < c_box, "decrease", "boundary")
    level = np.where(nonpos.any(axis=-1), 0.0, level)
    inside = (V < level[..., None]) & ~nonpos
    worst = np.where(inside, margin, 0.0).max(axis=-1)
    return Certificate(
        level=level,
        inside=inside,
        limited_by=limited,
        margin=worst,
        lipschitz_v=np.where(inside, L_V, 0.0).max(axis=-1),
        lipschitz_dv=np.where(inside, L_dV, 0.0).max(axis=-1),
    )


def odd_successors(successors) -> bool:
    """``successors[N-1-i] == -successors[i]`` bit for bit (NaN equal to NaN): on a grid
    symmetric about the origin, the closed loop is odd at its points (the test behind
    :func:`certify_lyapunov`'s ``odd``)."""
    return bool(np.array_equal(successors[::-1], -successors, equal_nan=True))


def certify_lyapunov(
    V,
    step,
    grid: StateGrid,
    *,
    mode: str = "grid",
    gradient=None,
    values=None,
    successors=None,
    even: bool = False,
    odd: bool | None = None,
    rtol: float = 1e-9,
    budget: int = 400_000,
    max_depth: int = 12,
) -> Certificate:
    """The certifier front end: the certified level of one Lyapunov function V for one
    closed loop on ``grid``.

    Parameters
    ----------
    V : callable
        ``V(x)`` for states ``(M, n)``, returning ``(M,)``.
    step : callable or None
        The closed loop ``Phi(x)`` for states ``(M, n)`` (a :class:`ClosedLoop`'s
        ``step``); not called when ``successors`` is given.
    grid : StateGrid
    mode : {"grid", "lipschitz", "clipped", "verified"}
    gradient : callable, optional
        ``grad V(x)`` ``(M, n)``, used by the lipschitz mode (finite differences of V on
        the grid when omitted).
    values : array (N,), optional
        V on the grid points, when the caller has it already.
    successors : array (N, n), optional
        ``Phi(x_i)`` for every grid point, when the caller has them already.
    even : bool
        V is even, V(-x) = V(x) (a caller's declaration). On a grid symmetric about the
        origin V is then evaluated on one half and mirrored, and so is V(Phi(x)) when the
        successors show the closed loop to be odd bit for bit. Mirrored values are V
        mathematically but may differ from direct evaluation by rounding, so the points
        whose decision lies within ``rtol`` of a threshold, and the boundary, are
        re-evaluated directly before the level is final: the certificate is that of V
        evaluated point by point.
    odd : bool, optional
        With ``even`` on a symmetric grid: whether ``successors`` is odd bit for bit,
        ``successors[N-1-i] == -successors[i]`` (NaN equal to NaN,
        :func:`odd_successors`); tested here when omitted. A caller certifying many V with the same
        successors tests once and
        passes the answer (a wrong True would mirror values that are not V's).
    budget, max_depth : int
        Verified mode: the most boxes whose decrease bound is evaluated, and the most
        halvings of a grid cell, before an unproved box lowers the level.

    Returns
    -------
    Certificate
        Scalar level; ``values`` and ``next_values`` filled.

    Notes
    -----
    In the grid and clipped modes only the points that can be inside are stepped (grid:
    below the minimum of V on the box boundary), in increasing V, and only up to the
    first chunk that holds a point failing the decrease: the level is the smallest V of
    a failing point, so the later (larger V) points can neither lower it nor be inside.
    They keep ``next_values = inf`` (failing, at a V at or above the level).
    """
    if mode not in MODES:
        raise ValueError(f"unknown certifier mode {mode!r}; use one of {MODES}")
    if odd is not None and not isinstance(odd, (bool, np.bool_)):
        raise ValueError(f"odd must be True, False or None (tested), got {odd!r}")
    if not (isinstance(rtol, numbers.Real) and not isinstance(rtol, bool) and math.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"rtol must be a finite number >= 0, got {rtol!r}")
    if successors is not None:
        successors = np.asarray(successors, dtype=float)
        if successors.shape != (grid.n_points, grid.ndim):
            raise ValueError(
                f"successors must be Phi(x_i) for every grid point, shape "
                f"({grid.n_points}, {grid.ndim}); got {successors.shape}"
            )
    elif not callable(step):
        raise ValueError(
            "certify_lyapunov needs the closed loop: a callable step, or the successors of the "
            f"grid points; got step={step!r} and no successors"
        )
    if mode == "verified":
        check_count("budget", budget)
        check_count("max_depth", max_depth, 0)
        _verification_hooks(V)
        base = certify_lyapunov(
            V, step, grid, mode="grid", values=values, successors=successors, even=even, odd=odd, rtol=rtol
        )
        return _certify_verified(V, step, grid, base, budget=budget, max_depth=max_depth)
    X = grid.points
    N = len(X)
    half = (N + 1) // 2 if even and grid.symmetric else None
    fold = None if half is None else np.minimum(np.arange(N), N - 1 - np.arange(N))
    if values is not None:
        Vx = np.array(values, dtype=float)
    elif fold is not None:
        Vx = np.asarray(V(X[:half]), float)[fold]
    else:
        Vx = np.asarray(V(X), float)
    if Vx.shape != (N,):
        raise ValueError(f"V must return one value per state: got shape {Vx.shape} for {N} grid points")
    if np.isnan(Vx).any():
        raise ValueError("V is NaN at some grid points")

    def succ(idx):
        return successors[idx] if successors is not None else step(X[idx])

    if mode == "lipschitz":
        Xn = successors if successors is not None else step(X)
        with np.errstate(invalid="ignore", over="ignore"):
            Vn = np.asarray(V(Xn), float)
        grads = None if gradient is None else np.asarray(gradient(X), float)
        if grads is not None and grads.shape != X.shape:
            raise ValueError(
                f"gradient must return grad V, one row per state: got shape {grads.shape} for states {X.shape}"
            )
        cert = certify(Vx, Vn, grid, mode="lipschitz", gradients=grads)
        return _with_values(cert, Vx, Vn)

    if fold is None or successors is None:
        odd = False
    elif odd is None:
        odd = odd_successors(successors)
    Vn = np.full(N, np.inf)
    cand = np.flatnonzero(Vx < Vx[grid.boundary].min()) if mode == "grid" else np.arange(N)
    if odd:
        cand = cand[cand < half]
    _lazy_successors(V, succ, Vx, Vn, cand)
    if odd:
        Vn = Vn[fold]
    with np.errstate(invalid="ignore", over="ignore"):
        cert = certify(Vx, Vn, grid, mode=mode)
    if fold is None or values is not None and not odd:
        return _with_values(cert, Vx, Vn)
    # Repair the mirrored decisions: re-evaluate directly every point whose decision
    # lies within rtol of a threshold (the level, a zero decrease) and the boundary.
    lev = float(cert.level)
    with np.errstate(invalid="ignore"):
        at_level = np.abs(Vx - lev) <= rtol * abs(lev)
        at_zero = np.isfinite(Vn) & (np.abs(Vn - Vx) <= rtol * np.abs(Vx))
    idx = np.flatnonzero(grid.boundary | at_level | at_zero)
    Vx[idx] = np.asarray(V(X[idx]), float)
    stepped = idx[np.isfinite(Vn[idx]) | at_level[idx]]
    if len(stepped):
        with np.errstate(invalid="ignore", over="ignore"):
            Vn[stepped] = np.asarray(V(succ(stepped)), float)
    with np.errstate(invalid="ignore", over="ignore"):
        cert = certify(Vx, Vn, grid, mode=mode)
    return _with_values(cert, Vx, Vn)


def _lazy_successors(V, succ, Vx, Vn, cand):
    """Fill ``Vn[cand]`` = V(Phi(x)) in increasing V, in doubling chunks, until a chunk
    holds a point that fails the decrease (see :func:`certify_lyapunov`)."""
    order = cand[np.argsort(Vx[cand], kind="stable")]
    start, size = 0, 4096
    while start < len(order):
        idx = order[start : start + size]
        with np.errstate(invalid="ignore", over="ignore"):
            Vn[idx] = np.asarray(V(succ(idx)), float)
            if np.any((Vx[idx] > 0) & ~(Vn[idx] - Vx[idx] < -ROUNDING * Vx[idx])):
                return
        start += size
        size *= 2


def _with_values(cert: Certificate, V, Vn) -> Certificate:
    import dataclasses

    return dataclasses.replace(cert, values=V, next_values=Vn)


# ======================================================================================
# The verified mode: a proof for every state, not only the grid points
# ======================================================================================


class VerificationUnavailable(EstimationError, ValueError):
    """The verified mode cannot run: V lacks a rigorous enclosure hook, or the closed
    loop does not run on interval arrays. An estimator turns it into a failed estimate
    (it is an :class:`EstimationError`); direct callers may catch it as a ValueError."""


#: The enclosure hooks a Lyapunov function must carry for the verified mode.
HOOKS = ("enclose", "gradient_enclose", "hessian_enclose")


def _verification_hooks(V):
    missing = [h for h in HOOKS if not callable(getattr(V, h, None))]
    if missing:
        raise VerificationUnavailable(
            "certifier mode 'verified' needs rigorous enclosures of V over boxes (lo, hi) of shape (M, n): "
            f"V has no {', '.join(f'V.{m}(lo, hi)' for m in missing)} (see roacompare.certify, 'verified'; "
            "quadratic_form provides them)"
        )


class _Prover:
    """Interval bounds of dV = V(Phi(x)) - V(x) over boxes, and the origin proof."""

    def __init__(self, V, step, n):
        self.V, self.step, self.n = V, step, n
        self.eye = np.eye(n)
        self.evaluated = 0

    def run_step(self, x):

        try:
            out = self.step(x)
        except TypeError as exc:
            raise VerificationUnavailable(
                f"certifier mode 'verified': the closed loop does not run on interval arrays: {exc}"
            ) from exc
        if not isinstance(out, type(x)) or out.shape != x.shape:
            raise VerificationUnavailable(
                "certifier mode 'verified': the closed loop returned "
                f"{type(out).__name__} {getattr(out, 'shape', '')} for interval "
                f"states {x.shape}"
            )
        return out

    def enclose(self, lo, hi):
        """V's enclosure over the boxes, a NaN bound read as no bound (-inf, +inf): an
        undecided enclosure (an overflow, a function of a range it is not defined on)
        proves nothing, where a NaN would pass every comparison as false."""
        vlo, vhi = self.V.enclose(lo, hi)
        vlo, vhi = np.asarray(vlo, float), np.asarray(vhi, float)
        return np.where(np.isnan(vlo), -np.inf, vlo), np.where(np.isnan(vhi), np.inf, vhi)

    def decrease_bound(self, lo, hi):
        """Upper bound of dV over each box (mean-value form), and lower bound of dV and
        upper bound of V at its centre (a centre with dV >= 0 refutes any larger level)."""
        from .interval import Dual, Interval, mat_transpose, mat_vec

        self.evaluated += len(lo)
        n = self.n
        xc = 0.5 * (lo + hi)
        r = np.maximum(np.nextafter(hi - xc, np.inf), np.nextafter(xc - lo, np.inf))
        # centre: dV(xc) = V(Phi(xc)) - V(xc), both enclosed at (near) points
        pc = self.run_step(Interval(xc))
        vp = Interval(*self.enclose(pc.lo, pc.hi))
        vc = Interval(*self.enclose(xc, xc))
        dvc = vp - vc
        # box: Phi with its Jacobian J; D = J - I and Delta(x) = Phi(x) - x enclosed by
        # the mean-value form around the centre, so the O(tau) increment is not swamped
        # by the box width
        box = Interval(lo, hi)
        dual = self.run_step(Dual.variables(lo, hi))
        D = dual.d - self.eye
        delta = (pc - xc) + mat_vec(D, box - xc)
        phi = _intersect(dual.v, box + delta)
        hull = Interval(np.minimum(lo, phi.lo), np.maximum(hi, phi.hi))
        H = Interval(*self.V.hessian_enclose(hull.lo, hull.hi))
        gphi = Interval(*self.V.gradient_enclose(phi.lo, phi.hi))
        Dt = mat_transpose(D)
        # grad dV = J^T gradV(Phi) - gradV(x) = [gradV(Phi) - gradV(x)] + D^T gradV(Phi)
        G = mat_vec(H, delta) + mat_vec(Dt, gphi)
        rem = G[..., 0] * Interval(-r[..., 0], r[..., 0])
        for i in range(1, n):
            rem = rem + G[..., i] * Interval(-r[..., i], r[..., i])
        ub = (dvc + rem).hi
        return np.where(np.isnan(ub), np.inf, ub), dvc.lo, vc.hi

    def origin_boxes(self, radii, dom_lo, dom_hi):
        """The largest box [-r, r] (within the domain) on which dV(x) = x^T N(x) x with
        every N(x) in an interval matrix whose symmetric part is negative definite: there
        dV < 0 for x != 0. Returns ``(lo, hi)`` or None."""
        from .interval import Dual, Interval, mat_mul, mat_transpose

        n = self.n
        z = self.run_step(Interval(np.zeros((1, n))))
        g0lo, g0hi = self.V.gradient_enclose(np.zeros((1, n)), np.zeros((1, n)))
        if not (
            np.all(z.lo == 0) and np.all(z.hi == 0) and np.all(np.asarray(g0lo) == 0) and np.all(np.asarray(g0hi) == 0)
        ):
            return None  # the origin is not exactly an equilibrium / minimum of V
        lo = np.maximum(-radii, dom_lo)
        hi = np.minimum(radii, dom_hi)
        dual = self.run_step(Dual.variables(lo, hi))
        # Phi(x) = x + D~(x) x and grad V(x) = H~(x) x (Phi(0) = 0, grad V(0) = 0), with
        # D~ in [D] over the box and H~ in [H_V] over the box (integral forms along the ray
        # from 0); Taylor: dV = gradV(x) . Delta + 0.5 Delta^T H_V(xi) Delta, xi in the hull.
        D = dual.d - self.eye
        phi = dual.v
        H1 = Interval(*self.V.hessian_enclose(lo, hi))
        hull_lo, hull_hi = np.minimum(lo, phi.lo), np.maximum(hi, phi.hi)
        H2 = Interval(*self.V.hessian_enclose(hull_lo, hull_hi))
        Dt = mat_transpose(D)
        N = mat_mul(H1, D) + mat_mul(mat_mul(Dt, H2), D) * 0.5
        ok = _negative_definite(_symmetric_part(N))
        if not ok.any():
            return None
        k = np.flatnonzero(ok)[-1]  # radii increase
        return lo[k], hi[k]


def _symmetric_part(A):
    """The interval matrix (A + A^T) / 2 of interval matrices (..., n, n): it holds the
    symmetric part of every matrix of A, and its bounds are exactly symmetric (the sum
    commutes), as the eigenvalue test below needs."""
    from .interval import mat_transpose

    return (A + mat_transpose(A)) * 0.5


def _negative_definite(S) -> np.ndarray:
    """Whether every symmetric matrix of the interval matrix S (..., n, n), with exactly
    symmetric bounds, is negative definite (True proves it; False decides nothing): the
    test of :func:`_weyl_negative` on S, or on its congruence ``T^T S T`` with T the
    centre's eigenvectors scaled by |lambda|^-1/2, so that the centre becomes about -I
    (Sylvester: the same inertia for a nonsingular T, and a passing test proves T
    nonsingular too, since T^T S T is then definite). Where the centre's eigenvalues
    spread (the aircraft's -271 / -0.068 / -0.0042) the test on S compares the radius
    with the smallest |lambda| alone: the verified mode's origin box passed at 1/64 of a
    grid spacing instead of 1/4, and the branch and bound split four more rounds of
    cells around it."""
    from .interval import Interval, mat_mul

    ok = _weyl_negative(S)
    C = 0.5 * (S.lo + S.hi)
    with np.errstate(all="ignore"):
        try:
            lam, vec = np.linalg.eigh(np.where(np.isfinite(C), C, 0.0))
        except np.linalg.LinAlgError:  # no decomposition: the test on S alone
            return ok
        T = vec * np.where(lam < 0, 1.0 / np.sqrt(np.abs(lam)), 1.0)[..., None, :]
        Tt = np.swapaxes(T, -1, -2)
        congruent = _symmetric_part(mat_mul(mat_mul(Interval(Tt), S), Interval(T)))
    return ok | _weyl_negative(congruent)


def _weyl_negative(S) -> np.ndarray:
    """Whether every symmetric matrix of S is negative definite by Weyl's bound:
    lambda_max(C + E) <= lambda_max(C) + |E|_2 <= lambda_max(C) + |R|_F for the centre C
    and the radius R (rounded up); eigvalsh's own error is far below 1e-12 |C|_F
    (backward stable)."""
    with np.errstate(invalid="ignore", over="ignore"):
        C = 0.5 * (S.lo + S.hi)
        R = np.nextafter(np.maximum(S.hi - C, C - S.lo), np.inf)
        finite = np.all(np.isfinite(S.lo) & np.isfinite(S.hi), axis=(-1, -2))
        Cs = np.where(finite[..., None, None], C, 0.0)
        lam = np.linalg.eigvalsh(Cs)[..., -1]
        bound = (
            lam + np.sqrt(np.sum(R * R, axis=(-1, -2))) * (1 + 1e-12) + 1e-12 * np.sqrt(np.sum(Cs * Cs, axis=(-1, -2)))
        )
    return finite & (bound < 0)


def _intersect(a, b):
    from .interval import Interval

    return Interval(np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi))


def _split(lo, hi):
    """Each box into 2^n halves."""
    import itertools

    n = lo.shape[-1]
    mid = 0.5 * (lo + hi)
    los, his = [], []
    for corner in itertools.product((0, 1), repeat=n):
        c = np.array(corner, bool)
        los.append(np.where(c, mid, lo))
        his.append(np.where(c, hi, mid))
    return np.concatenate(los), np.concatenate(his)


def _grid_cells(grid: StateGrid):
    lows = np.meshgrid(*[a[:-1] for a in grid.axes], indexing="ij")
    highs = np.meshgrid(*[a[1:] for a in grid.axes], indexing="ij")
    return (np.stack([m.ravel() for m in lows], axis=-1), np.stack([m.ravel() for m in highs], axis=-1))


def _certify_verified(V, step, grid: StateGrid, base: Certificate, *, budget: int, max_depth: int) -> Certificate:
    """The verified level (see :func:`certify_lyapunov`, mode "verified")."""
    import time

    t0 = time.perf_counter()
    n = grid.ndim
    prover = _Prover(V, step, n)
    dom_lo, dom_hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    c_grid = float(base.level)
    # containment: a rigorous lower bound of V on every face of the domain box
    flo = np.repeat(dom_lo[None], 2 * n, axis=0)
    fhi = np.repeat(dom_hi[None], 2 * n, axis=0)
    for i in range(n):
        fhi[2 * i, i] = dom_lo[i]
        flo[2 * i + 1, i] = dom_hi[i]
    c_box = float(prover.enclose(flo, fhi)[0].min())
    level, limited = (c_box, "boundary") if c_box < c_grid else (c_grid, "decrease")
    split = 0
    # the origin: the largest proved box [-r, r], r = 2^k grid spacings
    h = np.asarray(grid.spacing, float)
    kmax = int(np.ceil(np.log2(np.max((dom_hi - dom_lo) / h)))) + 1
    radii = h[None] * 2.0 ** np.arange(-40, kmax + 1)[:, None]
    B0 = prover.origin_boxes(radii, dom_lo, dom_hi)
    if B0 is None:
        # no box around the origin is proved, and a box containing the origin (dV(0) = 0)
        # never passes the mean-value bound: nothing can be proved
        level, limited = 0.0, "origin"
    lo, hi = _grid_cells(grid)
    vmin = prover.enclose(lo, hi)[0]
    keep = vmin < level
    lo, hi, vmin = lo[keep], hi[keep], vmin[keep]
    depth = 0
    while len(lo) and level > 0:
        if B0 is not None:
            inside0 = np.all((lo >= B0[0]) & (hi <= B0[1]), axis=-1)
            lo, hi, vmin = lo[~inside0], hi[~inside0], vmin[~inside0]
            if not len(lo):
                break
        ub, dvc_lo, vc_hi = prover.decrease_bound(lo, hi)
        refuted = (dvc_lo >= 0) & (vc_hi > 0)
        if refuted.any() and vc_hi[refuted].min() < level:
            level, limited = float(vc_hi[refuted].min()), "decrease"
        todo = ~(ub < 0) & (vmin < level)
        if not todo.any():
            break
        lo, hi, vmin = lo[todo], hi[todo], vmin[todo]
        room = (budget - prover.evaluated) // 2**n
        if depth >= max_depth or room <= 0:
            c = float(vmin.min())
            if c < level:
                level = c
                limited = (
                    "origin"
                    if B0 is None and np.all((lo <= 0) & (hi >= 0), axis=-1)[np.argmin(vmin)]
                    else ("budget" if depth < max_depth else "depth")
                )
            break
        if len(lo) > room:
            order = np.argsort(vmin, kind="stable")
            rest = order[room:]
            c = float(vmin[rest].min())
            if c < level:
                level, limited = c, "budget"
            lo, hi, vmin = lo[order[:room]], hi[order[:room]], vmin[order[:room]]
            keep = vmin < level
            lo, hi, vmin = lo[keep], hi[keep], vmin[keep]
        split += len(lo)
        lo, hi = _split(lo, hi)
        vmin = prover.enclose(lo, hi)[0]
        keep = vmin < level
        lo, hi, vmin = lo[keep], hi[keep], vmin[keep]
        depth += 1
    level = max(level, 0.0)
    Vx = base.values
    inside, membership = Vx < level, None
    if not declares_convex(V):
        inside, membership = _origin_component(V, grid, level, inside)
    lev = np.asarray(level)
    nan = np.asarray(np.nan)
    return Certificate(
        level=lev,
        inside=inside,
        limited_by=np.asarray(limited),
        margin=np.asarray(0.0),
        lipschitz_v=nan,
        lipschitz_dv=nan,
        values=Vx,
        next_values=base.next_values,
        verified=bool(level > 0),
        grid_level=c_grid,
        cells_evaluated=int(prover.evaluated),
        cells_split=int(split),
        verify_time=time.perf_counter() - t0,
        origin_box=None if B0 is None else np.stack(B0),
        membership=membership,
    )


def declares_convex(V) -> bool:
    """Whether V declares itself a convex function (attribute ``V.convex`` is True):
    then every sublevel set is convex, so connected, and the verified mode reports
    ``{V < c}`` itself; otherwise only its component holding the origin."""
    return getattr(V, "convex", False) is True


def _enclosed_max(V, lo, hi) -> np.ndarray:
    """Rigorous upper bounds (M,) of V over the boxes: ``V.enclose_upper`` where V has
    it, else the upper half of ``V.enclose``."""
    upper = getattr(V, "enclose_upper", None)
    vhi = np.asarray(upper(lo, hi) if callable(upper) else V.enclose(lo, hi)[1], float)
    return np.where(np.isnan(vhi), np.inf, vhi)  # an undecided bound is no bound


def _origin_component(V, grid: StateGrid, level: float, below: np.ndarray):
    """The connected component of ``{V < level}`` holding the origin, on the grid and
    for arbitrary states, rigorously from the inside (see the verified mode in the
    module docstring).

    ``below``: the grid points with V < level (float values, a superset). Grid points
    are joined along grid edges whose segment has an enclosed maximum of V below the
    level (so the whole segment, both ends included, lies in the set); kept are those
    joined to a seed: the origin's grid point, or, when the origin is not a grid point,
    one of the 2^n grid points nearest to it whose box with the origin lies in the set.
    Returns ``(inside, membership)``.
    """
    import itertools

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    X = grid.points
    N = len(X)
    shape = tuple(grid.shape)
    n = grid.ndim
    keep = np.zeros(N, bool)
    if level > 0 and below.any():
        idx = np.arange(N).reshape(shape)
        rows, cols = [], []
        for k in range(n):
            a = np.take(idx, range(shape[k] - 1), axis=k).ravel()
            b = np.take(idx, range(1, shape[k]), axis=k).ravel()
            both = below[a] & below[b]
            a, b = a[both], b[both]
            if len(a):
                vhi = _enclosed_max(V, np.minimum(X[a], X[b]), np.maximum(X[a], X[b]))
                ok = vhi < level
                rows.append(a[ok])
                cols.append(b[ok])
        rows = np.concatenate(rows) if rows else np.zeros(0, int)
        cols = np.concatenate(cols) if cols else np.zeros(0, int)
        graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(N, N))
        _, label = connected_components(graph, directed=False)
        if grid.origin_index is not None:
            near = np.array([grid.origin_index])
        else:
            near = np.argsort(np.abs(X).max(axis=1), kind="stable")[: 2**n]
        near = near[below[near]]
        if len(near):
            z = np.zeros_like(X[near])
            vhi = _enclosed_max(V, np.minimum(X[near], z), np.maximum(X[near], z))
            seeds = near[vhi < level]
            keep = below & np.isin(label, np.unique(label[seeds]))
    keep.setflags(write=False)
    lo, hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    h = np.asarray(grid.spacing, float)
    corners = np.array(list(itertools.product((0, 1), repeat=n)))
    top = np.array(shape) - 2

    def membership(x):
        """True for states (M, n) proved to lie in the origin's component."""
        x = np.asarray(x, float).reshape(-1, n)
        ok = np.all((x >= lo) & (x <= hi), axis=-1)
        if ok.any():
            with np.errstate(invalid="ignore", over="ignore"):
                ok[ok] = np.asarray(V(x[ok]), float) < level  # a prefilter; the proof follows
        if not ok.any() or not keep.any():
            return ok & keep.any()
        rows = np.flatnonzero(ok)
        xs = x[rows]
        cell = np.clip(np.floor((xs - lo) / h).astype(int), 0, top)
        found = np.zeros(len(xs), bool)
        for c in corners:
            j = np.ravel_multi_index(tuple((cell + c).T), shape)
            cand = np.flatnonzero(~found & keep[j])
            if len(cand):
                p = X[j[cand]]
                vhi = _enclosed_max(V, np.minimum(xs[cand], p), np.maximum(xs[cand], p))
                found[cand[vhi < level]] = True
        ok[rows[~found]] = False
        return ok

    return keep, membership
