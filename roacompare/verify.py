"""The verified mode of the certifier: a proof for every state, not only grid points.

:func:`prove` returns a level c such that, for the real-arithmetic closed loop ``step``
(one RK4 step, saturated input held) and every state x, ``V(Phi(x)) - V(x) < 0`` for
x != 0 in the proved set and ``c <=`` a rigorous lower bound of V on the faces of the
domain box. The domain is tiled by the grid cells; on each cell dV is bounded above by a
mean-value form whose terms are all O(tau) (``step`` runs on
:class:`~roacompare.interval.Dual` states, intervals with forward-mode derivatives);
inconclusive cells are halved by a branch and bound under a box ``budget`` and
``max_depth``; near the origin, where dV is second order, a second-order form on a box
``[-r, r]`` is shown negative definite (Weyl's bound on an interval matrix, or on its
congruence that makes the centre about -I). An unproved box lowers the level to its
lower bound of V, so an unfinished proof is a smaller level (or 0), never a claim. Every
interval operation rounds outward (:mod:`roacompare.interval`).

The proved set is ``{V < c}`` for a V that declares itself convex (:func:`declares_convex`),
else its connected component holding the origin (:func:`origin_component`), which Phi
maps into itself. The derivation is in the documentation's certifier page.

V must carry the enclosure hooks :data:`HOOKS` over boxes ``lo, hi`` of shape (M, n):
``V.enclose(lo, hi) -> (vlo, vhi)``, ``V.gradient_enclose(lo, hi)`` -> bounds (M, n),
``V.hessian_enclose(lo, hi)`` -> bounds (M, n, n), all rigorous, with ``grad V(0) = 0``;
optionally ``V.enclose_upper(lo, hi) -> vhi``. This module knows arrays, grids, interval
arithmetic and maps; nothing of systems, estimators or the grid certifier.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .estimator import EstimationError
from .grid import StateGrid
from .interval import Dual, Interval, mat_mul, mat_transpose, mat_vec

__all__ = ["prove", "Proof", "VerificationUnavailable", "HOOKS", "check_hooks", "declares_convex", "origin_component"]


@dataclass(frozen=True)
class Proof:
    """The result of :func:`prove`.

    Attributes
    ----------
    level : float
        The proved level (0 when nothing could be proved).
    limited_by : str
        What stopped the level: ``"boundary"``, ``"decrease"`` (a refuted state, or the
        grid level), ``"depth"`` / ``"budget"`` (unproved boxes left) or ``"origin"``.
    inside : bool array (N,)
        The grid points of the proved set.
    membership : callable or None
        ``membership(x)`` for states (M, n) of the proved component (None where V is
        convex and ``V(x) < level`` decides).
    cells_evaluated, cells_split : int
        Boxes whose decrease bound was evaluated, and boxes split.
    verify_time : float
        Seconds of the proof.
    origin_box : array (2, n) or None
        The box around the origin proved by the second-order form; None when that
        proof failed.
    equilibrium : str
        ``"exact"`` (``Phi(0)`` enclosed as exactly 0), ``"declared"`` (the system's
        declaration, checked; the proof is of ``Phi - Phi(0)``) or ``"inexact"``
        (``Phi(0)``'s enclosure holds 0 but is not 0 and nothing was declared: the origin
        proof cannot start, ``limited_by`` is ``"origin"``).
    equilibrium_shift : float
        The largest magnitude in the enclosure of ``Phi(0)`` (0 for an exact equilibrium).
    """

    level: float
    limited_by: str
    inside: np.ndarray
    membership: object
    cells_evaluated: int
    cells_split: int
    verify_time: float
    origin_box: np.ndarray | None
    equilibrium: str = "exact"
    equilibrium_shift: float = 0.0


class VerificationUnavailable(EstimationError, ValueError):
    """The verified mode cannot run: V lacks a rigorous enclosure hook, or the closed
    loop does not run on interval arrays. An estimator turns it into a failed estimate
    (it is an :class:`EstimationError`); direct callers may catch it as a ValueError."""


#: The largest magnitude of the enclosure of ``Phi(0)`` that a declared equilibrium may
#: have, relative to the domain's largest half-width: a declaration checks that the
#: origin is an equilibrium up to rounding, not a trim point that is off.
EQUILIBRIUM_TOLERANCE = 1e-9

#: The enclosure hooks a Lyapunov function must carry for the verified mode.
HOOKS = ("enclose", "gradient_enclose", "hessian_enclose")


def check_hooks(V) -> None:
    """Raise :class:`VerificationUnavailable` naming the enclosure hooks V lacks."""
    missing = [h for h in HOOKS if not callable(getattr(V, h, None))]
    if missing:
        raise VerificationUnavailable(
            "certifier mode 'verified' needs rigorous enclosures of V over boxes (lo, hi) of shape (M, n): "
            f"V has no {', '.join(f'V.{m}(lo, hi)' for m in missing)} (see roacompare.verify; "
            "quadratic_form provides them)"
        )


class _Prover:
    """Interval bounds of dV = V(Phi(x)) - V(x) over boxes, and the origin proof."""

    def __init__(self, V, step, n):
        self.V, self.step, self.n = V, step, n
        self.eye = np.eye(n)
        self.evaluated = 0
        self.shift = None  # Phi(0)'s enclosure, subtracted from every step (declared equilibrium)
        self.equilibrium, self.equilibrium_shift = "exact", 0.0

    def establish_equilibrium(self, how: str, scale: float) -> bool:
        """Whether the origin is an equilibrium of the map being proved. ``how``:
        ``"exact"``: ``Phi(0)`` must be enclosed as exactly 0; ``"declared"``: its
        enclosure must hold 0 and lie within ``EQUILIBRIUM_TOLERANCE * scale``, and the
        map proved from here on is ``Phi - Phi(0)`` (every step's enclosure minus
        ``Phi(0)``'s: it holds that map's values, whose ``Phi(0)`` is exactly 0). A
        declaration that fails the check raises :class:`VerificationUnavailable`."""
        z = self.run_step(Interval(np.zeros((1, self.n))))
        zlo, zhi = np.asarray(z.lo, float), np.asarray(z.hi, float)
        size = float(np.max(np.maximum(np.abs(zlo), np.abs(zhi))))
        self.equilibrium_shift = size
        if np.all(zlo == 0) and np.all(zhi == 0):
            self.equilibrium = "exact"
            return True
        holds = bool(np.all(zlo <= 0) and np.all(zhi >= 0))
        if how == "declared":
            if not (holds and size <= EQUILIBRIUM_TOLERANCE * scale):
                raise VerificationUnavailable(
                    "certifier mode 'verified': the system declares its equilibrium at the origin "
                    f"(equilibrium='declared'), but the closed loop's Phi(0) is enclosed in "
                    f"[{zlo.min():.3g}, {zhi.max():.3g}] per coordinate, "
                    + ("not within the tolerance" if holds else "which does not contain 0")
                    + f" ({EQUILIBRIUM_TOLERANCE:g} x {scale:g}): the origin is not its equilibrium"
                )
            self.shift, self.equilibrium = z, "declared"
            return True
        self.equilibrium = "inexact" if holds else "none"
        return False

    def run_step(self, x):
        out = self._run_step(x)
        if self.shift is None:
            return out
        if isinstance(out, Dual):  # Phi - Phi(0): the values shift, the Jacobian stays
            return Dual(out.v - self.shift, out.d)
        return out - self.shift

    def _run_step(self, x):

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

        n = self.n
        g0lo, g0hi = self.V.gradient_enclose(np.zeros((1, n)), np.zeros((1, n)))
        if not (
            self.equilibrium in ("exact", "declared")
            and np.all(np.asarray(g0lo) == 0)
            and np.all(np.asarray(g0hi) == 0)
        ):
            return None  # the origin is not (known to be) an equilibrium / minimum of V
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

    return Interval(np.maximum(a.lo, b.lo), np.minimum(a.hi, b.hi))


def _split(lo, hi):
    """Each box into 2^n halves."""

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


def prove(
    V, step, grid: StateGrid, grid_level: float, values, *, budget: int, max_depth: int, equilibrium: str = "exact"
) -> Proof:
    """The verified level of V for the closed loop ``step`` on ``grid`` (the verified mode
    of :func:`roacompare.certify.certify_lyapunov`, which calls it).

    Parameters
    ----------
    V : callable
        The Lyapunov function with the enclosure hooks (:data:`HOOKS`).
    step : callable
        The closed loop Phi; runs on :class:`~roacompare.interval.Interval` and
        :class:`~roacompare.interval.Dual` states.
    grid : StateGrid
        Its cells tile the domain.
    grid_level : float
        The grid mode's level of the same V: no larger level can be proved.
    values : array (N,)
        V on the grid points.
    budget, max_depth : int
        The most boxes evaluated, and the most halvings of a grid cell.
    equilibrium : {"exact", "declared"}
        How the origin is known to be an equilibrium: ``"exact"``, ``Phi(0)`` enclosed
        as exactly 0 (else nothing is proved: ``limited_by = "origin"``); ``"declared"``,
        the system's declaration of an equilibrium by cancellation, checked (the
        enclosure of ``Phi(0)`` holds 0 and lies within :data:`EQUILIBRIUM_TOLERANCE`
        times the domain's largest half-width), and the proof is of ``Phi - Phi(0)``.

    Returns
    -------
    Proof
    """

    t0 = time.perf_counter()
    n = grid.ndim
    if equilibrium not in ("exact", "declared"):
        raise ValueError(f"equilibrium must be 'exact' or 'declared', got {equilibrium!r}")
    prover = _Prover(V, step, n)
    dom_lo, dom_hi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    at_rest = prover.establish_equilibrium(equilibrium, float(np.max(np.maximum(np.abs(dom_lo), np.abs(dom_hi)))))
    c_grid = float(grid_level)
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
    B0 = prover.origin_boxes(radii, dom_lo, dom_hi) if at_rest else None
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
    inside, membership = values < level, None
    if not declares_convex(V):
        inside, membership = origin_component(V, grid, level, inside)
    return Proof(
        level=level,
        limited_by=limited,
        inside=inside,
        membership=membership,
        cells_evaluated=int(prover.evaluated),
        cells_split=int(split),
        verify_time=time.perf_counter() - t0,
        origin_box=None if B0 is None else np.stack(B0),
        equilibrium=prover.equilibrium,
        equilibrium_shift=prover.equilibrium_shift,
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


#: The pieces a membership query cuts the segment from a state to a corner of its grid
#: cell into, in turn, for the states the coarser cuts left undecided.
MEMBERSHIP_PIECES = (1, 4, 16, 64)


def _segment_max(V, a, b, pieces: int) -> np.ndarray:
    """Rigorous upper bounds (M,) of V along the polylines from ``a`` to ``b`` (M, n)
    through ``pieces - 1`` intermediate points: the largest enclosed maximum over the
    pieces' boxes. The polyline starts at ``a`` and ends at ``b`` exactly, and each box
    holds its piece (the rounded intermediate points are shared by neighbouring boxes),
    so a bound below the level proves the whole polyline inside the set."""
    if pieces == 1:
        return _enclosed_max(V, np.minimum(a, b), np.maximum(a, b))
    t = np.linspace(0.0, 1.0, pieces + 1)
    pts = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    pts[:, 0], pts[:, -1] = a, b
    lo = np.minimum(pts[:, :-1], pts[:, 1:]).reshape(-1, a.shape[1])
    hi = np.maximum(pts[:, :-1], pts[:, 1:]).reshape(-1, a.shape[1])
    return _enclosed_max(V, lo, hi).reshape(len(a), pieces).max(axis=1)


def origin_component(V, grid: StateGrid, level: float, below: np.ndarray):
    """The connected component of ``{V < level}`` holding the origin, on the grid and
    for arbitrary states, rigorously from the inside (see the module docstring).

    ``below``: the grid points with V < level (float values, a superset). Grid points
    are joined along grid edges whose segment has an enclosed maximum of V below the
    level (so the whole segment, both ends included, lies in the set); kept are those
    joined to a seed: the origin's grid point, or, when the origin is not a grid point,
    one of the 2^n grid points nearest to it whose box with the origin lies in the set.
    Returns ``(inside, membership)``.
    """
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
                # the edge's segment below the level: enclosed whole, else in pieces (the
                # rule membership() applies, so the grid mask is its answer on the grid)
                ok = np.zeros(len(a), bool)
                for pieces in MEMBERSHIP_PIECES:
                    todo = np.flatnonzero(~ok)
                    if not len(todo):
                        break
                    ok[todo] = _segment_max(V, X[a[todo]], X[b[todo]], pieces) < level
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
        # a path from x to a kept corner of its cell inside {V < level}: the segment, its
        # box enclosed whole and then, where that box's bound is too coarse (x near the
        # level, V curved across the cell), in pieces
        for pieces in MEMBERSHIP_PIECES:
            for c in corners:
                j = np.ravel_multi_index(tuple((cell + c).T), shape)
                cand = np.flatnonzero(~found & keep[j])
                if len(cand):
                    vhi = _segment_max(V, xs[cand], X[j[cand]], pieces)
                    found[cand[vhi < level]] = True
            if found.all():
                break
        ok[rows[~found]] = False
        return ok

    return keep, membership
