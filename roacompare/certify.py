"""The shared level-set certifier: every Lyapunov-based estimator sizes its set here.

Given a candidate Lyapunov function V on the grid points x_i and on their images
Phi_K(x_i), the certified level is the largest c such that every grid point with
0 < V(x_i) < c has dV(x_i) = V(Phi_K(x_i)) - V(x_i) < -margin_i, and the sublevel set
stays in the domain (c <= min of V over the box boundary). The estimate is
``{x : V(x) < c}``.

Modes (:data:`MODES`):

``"grid"`` (default)
    The paper's grid check: a decrease must exceed ``ROUNDING * V(x_i)``, so an
    equilibrium always fails. A claim about the grid points, not the states between.
``"lipschitz"``
    Sound between grid points (Berkenkamp et al., NeurIPS 2017): the margin at x_i is
    ``L_dV,i * r`` with r the covering radius of the grid and ``L_dV,i`` a local
    Lipschitz estimate of dV over x_i's neighbourhood; near the origin, where dV
    vanishes faster than any margin, the ratio of dV to its quadratic part is covered
    instead. The constants are estimates from the grid, not interval bounds.
``"verified"``
    A proof for every state of the set (:mod:`roacompare.verify`): interval mean-value
    bounds of dV on the true discrete closed loop, branch and bound, a second-order proof
    at the origin, outward rounding. Only through :func:`certify_lyapunov`.
``"clipped"``
    The reference implementation's semantics (safe_learning): no containment condition.
    Only for reproducing that reference; not comparable to the others.

Two entry points: :func:`certify_values` takes V and V(Phi(x)) already evaluated on the
grid (arrays, vectorized over gains); :func:`certify_lyapunov` is the front end every
Lyapunov estimator calls with V and the closed loop: it owns which successors are
computed, the gradients of the lipschitz mode, symmetry, and the verified mode.

This module knows only arrays, grids and maps: nothing of systems or estimators.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from . import _deprecation
from .estimator import check_count
from .grid import StateGrid
from .verify import check_hooks, prove

__all__ = [
    "certify_values",
    "certify_lyapunov",
    "Certificate",
    "MODES",
    "odd_successors",
]

MODES = ("grid", "lipschitz", "clipped", "verified")
#: Relative decrease a grid point must exceed in the grid and clipped modes: far above
#: the rounding of any evaluation of V (1e-15), far below any real decrease per step.
ROUNDING = 1e-12


@dataclass(frozen=True)
class Certificate:
    """Result of :func:`certify_values` and :func:`certify_lyapunov`.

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
        connected component of ``{V < level}`` holding the origin (see
        :mod:`roacompare.verify`); ``inside`` is the same set on the grid. None where
        ``V(x) < level`` (inside the domain) is the proved set.
    equilibrium : str
        Verified mode: ``"exact"`` (``Phi(0) = 0`` in interval arithmetic) or
        ``"declared"`` (the system's declaration, checked: the proof is of ``Phi -
        Phi(0)``, see :class:`~roacompare.systems.ControlSystem`).
    equilibrium_shift : float
        Verified mode: the largest magnitude in the enclosure of ``Phi(0)`` that a
        declared equilibrium subtracted (0 for an exact one).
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
    equilibrium: str = "exact"
    equilibrium_shift: float = 0.0

    def diagnostics(self) -> dict:
        """The certificate's facts for an estimate's ``diagnostics``: ``limited_by`` and
        ``margin``, and in verified mode ``verified``, ``grid_level``,
        ``cells_evaluated``, ``cells_split`` and ``verify_time`` (scalar certificates),
        with ``equilibrium`` and ``equilibrium_shift`` where the equilibrium was declared."""
        out = {"limited_by": str(self.limited_by), "margin": float(self.margin)}
        if self.verified is not None:
            out.update(
                verified=self.verified,
                grid_level=self.grid_level,
                cells_evaluated=self.cells_evaluated,
                cells_split=self.cells_split,
                verify_time=self.verify_time,
            )
            if self.equilibrium != "exact":
                out.update(equilibrium=self.equilibrium, equilibrium_shift=self.equilibrium_shift)
        return out


def _masked_min(values, mask):
    return np.where(mask, values, np.inf).min(axis=-1)


def certify_values(values, next_values, grid: StateGrid, *, mode: str = "grid", gradients=None) -> Certificate:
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
    equilibrium: str | None = None,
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
    equilibrium : {"exact", "declared"}, optional
        Verified mode: how the origin is known to be an equilibrium (see
        :class:`~roacompare.systems.ControlSystem`); by default the ``equilibrium`` of the
        :class:`ClosedLoop` that ``step`` is bound to, else ``"exact"``.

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
        check_hooks(V)
        if equilibrium is None:
            equilibrium = getattr(getattr(step, "__self__", None), "equilibrium", "exact")
        base = certify_lyapunov(
            V, step, grid, mode="grid", values=values, successors=successors, even=even, odd=odd, rtol=rtol
        )
        return _certify_verified(V, step, grid, base, budget=budget, max_depth=max_depth, equilibrium=str(equilibrium))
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
        cert = certify_values(Vx, Vn, grid, mode="lipschitz", gradients=grads)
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
        cert = certify_values(Vx, Vn, grid, mode=mode)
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
        cert = certify_values(Vx, Vn, grid, mode=mode)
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
    return dataclasses.replace(cert, values=V, next_values=Vn)


def _certify_verified(
    V, step, grid: StateGrid, base: Certificate, *, budget: int, max_depth: int, equilibrium: str = "exact"
) -> Certificate:
    """The verified certificate of V: :func:`roacompare.verify.prove` below the grid
    mode's level ``base``."""
    proof = prove(
        V, step, grid, float(base.level), base.values, budget=budget, max_depth=max_depth, equilibrium=equilibrium
    )
    nan = np.asarray(np.nan)
    return Certificate(
        level=np.asarray(proof.level),
        inside=proof.inside,
        limited_by=np.asarray(proof.limited_by),
        margin=np.asarray(0.0),
        lipschitz_v=nan,
        lipschitz_dv=nan,
        values=base.values,
        next_values=base.next_values,
        verified=bool(proof.level > 0),
        grid_level=float(base.level),
        cells_evaluated=proof.cells_evaluated,
        cells_split=proof.cells_split,
        verify_time=proof.verify_time,
        origin_box=proof.origin_box,
        membership=proof.membership,
        equilibrium=proof.equilibrium,
        equilibrium_shift=proof.equilibrium_shift,
    )


# ``rc.certify(...)`` called the function this module now names certify_values
_deprecation.callable_module(__name__, certify_values, "roacompare.certify(...)", "roacompare.certify_values(...)")
