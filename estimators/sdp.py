# Over the ~600-line guide: one formulation (the saturation LMIs of Hu, Lin & Chen), its
# level search and its verified-mode hooks, which read the same program's data.
"""``quadratic_sdp``: V = x^T P x from the saturation LMIs of Hu, Lin & Chen (2002).

The SDP is a design tool: it picks the shape of the ellipsoid. Its size on the true
closed loop comes from the shared certifier, like every other estimator's.

Besides the estimator this module exports the LDI construction (:func:`secant_ldi`,
checked on its own by the tests).
"""

from __future__ import annotations

import itertools
import time
import weakref

import numpy as np
import scipy.linalg

from roacompare.plugin import (
    MODES,
    EstimationError,
    RoaEstimator,
    SolverBreakdown,
    Status,
    certify_lyapunov,
    check_count,
    check_solver,
    quadratic_form,
    solve_status,
    strict_cost_matrix,
)

__all__ = ["QuadraticSdpEstimator", "secant_ldi"]

SHAPES = ("box", "ball", "volume")
SECANTS = ("staircase", "segment")

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(8)
_GL_NODES = 0.5 * (_GL_NODES + 1.0)  # on [0, 1]
_GL_WEIGHTS = 0.5 * _GL_WEIGHTS


def secant_ldi(system, active_scale, *, points: int = 9, entries=None, kind: str = "staircase"):
    """Polytopic (interval-matrix) bound of the secant matrices of ``f`` over a box.

    For every state x in the box ``B = {|x_i| <= active_scale_i * scale_i}`` (clipped
    to the domain) and input w with ``|w| <= u_max``, integrating along the axes from
    the origin gives ``f(x, w) = Mx(x, w) x + Mw(x, w) w`` with the staircase secant
    (see ``_secants``). Each entry of the secant is bounded by its
    extremes over a ``points``-per-axis sample of ``B x [-u_max, u_max]`` (8-node
    Gauss-Legendre, central differences for the partial derivatives); the vertices of that interval
    matrix form a polytope containing every secant. For the pendulums this is exactly
    the sector bound ``sin(th)/th in [sin(th_max)/th_max, 1]``.

    Parameters
    ----------
    system : ControlSystem
    active_scale : array (n,)
        Half-width of the box per axis, as a fraction of ``system.scale``.
    points : int
        Samples per axis.
    kind : {"staircase", "segment"}
        Which secant factorization (see ``_secants``).
    entries : list of (row, col), optional
        Treat exactly these entries as varying (so boxes of different sizes give
        polytopes with the same vertex count); default: those whose range exceeds a
        relative 1e-7.

    Returns
    -------
    vertices : list of (A_k, B_k)
        Continuous-time vertex matrices, ``(n, n)`` and ``(n, m)``.
    varying : list of (row, col)
        Entries of ``[Mx, Mw]`` that vary over the box.
    """
    n = system.n_states
    lo, hi = system.domain
    half = np.minimum(np.asarray(active_scale, float) * system.scale, np.maximum(-lo, hi))
    axes = [np.linspace(-h, h, points) for h in half] + [np.linspace(-u, u, points) for u in system.u_max]
    z = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=-1)  # (S, n+m)
    M = _secants(system, z, kind)  # (S, n, n+m)
    mlo, mhi = M.min(axis=0), M.max(axis=0)
    tol = 1e-7 * (1.0 + np.abs(M).max())
    varying = (
        [tuple(int(i) for i in ix) for ix in np.argwhere(mhi - mlo > tol)]
        if entries is None
        else [tuple(e) for e in entries]
    )
    if len(varying) > 8:
        raise EstimationError(
            f"system {system.name!r}: {len(varying)} secant entries vary over the "
            f"domain; more than 8 gives too many LDI vertices"
        )
    mid = 0.5 * (mlo + mhi)
    vertices = []
    for corner in itertools.product((0, 1), repeat=len(varying)):
        Mk = mid.copy()
        for (i, j), c in zip(varying, corner):
            Mk[i, j] = (mlo, mhi)[c][i, j]
        vertices.append((Mk[:, :n], Mk[:, n:]))
    return vertices, varying


def _secants(system, z, kind="staircase"):
    """Secant matrices (S, n, n+m) at the samples z (S, n+m).

    ``kind="segment"``: the mean-value integral ``int_0^1 Df(s z) ds`` along the
    straight segment from the origin.

    ``kind="staircase"`` (default): column i is
    ``int_0^1 df/dz_i(z_1..z_{i-1}, s z_i, 0, ..., 0) ds``.

    Moving along the axes one at a time (states, then inputs) telescopes to
    ``f(z) - f(0) = sum_i M_i(z) z_i`` exactly, and gives the textbook sector forms with
    the fewest varying entries (the pendulum's ``sin(th)/th``, the Van der Pol
    ``mu (x1^2 - 1)``), where the straight-segment secant would couple the axes.
    """
    if kind not in SECANTS:
        raise ValueError(f"unknown secant {kind!r}; use one of {SECANTS}")
    n, m = system.n_states, system.n_inputs
    hstep = 1e-6 * np.concatenate([system.scale, np.maximum(system.u_max, 1e-3)])
    M = np.zeros(z.shape[:1] + (n, n + m))
    for j in range(n + m):
        if kind == "segment":
            base = _GL_NODES[:, None, None] * z[None]
        else:
            base = np.zeros((len(_GL_NODES),) + z.shape)
            base[..., :j] = z[None, :, :j]
            base[..., j] = _GL_NODES[:, None] * z[None, :, j]
        e = np.zeros(n + m)
        e[j] = hstep[j]
        fp = system.f((base + e)[..., :n], (base + e)[..., n:])
        fm = system.f((base - e)[..., :n], (base - e)[..., n:])
        d = (fp - fm) / (2 * hstep[j])  # (G, S, n)
        M[:, :, j] = np.tensordot(_GL_WEIGHTS, d, axes=(0, 0))
    return M


def active_coordinates(system, *, points: int = 7, kind: str = "staircase") -> np.ndarray:
    """Boolean (n,): the state coordinates on which the secant matrices depend."""
    n = system.n_states
    lo, hi = system.domain
    half = np.maximum(-lo, hi)
    rng = np.random.default_rng(0)
    z = np.concatenate(
        [rng.uniform(-1, 1, (points**2, n)) * half, rng.uniform(-1, 1, (points**2, system.n_inputs)) * system.u_max],
        axis=1,
    )
    M0 = _secants(system, z, kind)
    tol = 1e-7 * (1.0 + np.abs(M0).max())
    active = np.zeros(n, bool)
    for i in range(n):
        z2 = z.copy()
        z2[:, i] *= 0.37
        active[i] = np.abs(_secants(system, z2, kind) - M0).max() > tol
    return active


def _zoh(A, B, tau):
    n, m = B.shape
    blk = np.zeros((n + m, n + m))
    blk[:n, :n] = A * tau
    blk[:n, n:] = B * tau
    E = scipy.linalg.expm(blk)
    return E[:n, :n], E[:n, n:]


class _SdpProgram:
    """The DPP-parametrized Hu-Lin-Chen SDP for one system and one setting (built once)."""

    def __init__(self, system, n_vertices, shape, strict=False):
        import cvxpy as cp

        n, m = system.n_states, system.n_inputs
        self.n, self.m = n, m
        self.Q = Q = cp.Variable((n, n), symmetric=True)
        self.Z = Z = cp.Variable((m, n))
        self.Acl = [cp.Parameter((n, n)) for _ in range(n_vertices)]
        self.N = [cp.Parameter((n, m)) for _ in range(n_vertices)]
        self.bound = cp.Parameter(n, nonneg=True)
        # strict: a decrease margin delta, (1 - delta) P - M^T P M >= 0 for every vertex
        # M (congruence with P = Q^-1 of the Schur complement of the block below)
        self.margin = cp.Parameter(nonneg=True) if strict else None
        cons = []
        for A, N in zip(self.Acl, self.N):
            M = A @ Q + N @ Z
            top = (1.0 - self.margin) * Q if strict else Q
            cons.append(cp.bmat([[top, M.T], [M, Q]]) >> 0)
        for j in range(m):  # E(P) inside L(H) = {|h_j x| <= 1} (inputs normalized)
            zj = Z[j : j + 1, :]
            cons.append(cp.bmat([[np.ones((1, 1)), zj], [zj.T, Q]]) >> 0)
        cons.append(cp.diag(Q) <= self.bound)
        if shape == "box":  # alpha * box inside E(P), gamma = 1 / alpha^2
            self.gamma = g = cp.Variable()
            signs = [np.array((1.0,) + s) for s in itertools.product((1.0, -1.0), repeat=n - 1)]
            for v in signs:
                cons.append(cp.bmat([[cp.reshape(g, (1, 1), order="C"), v[None, :]], [v[:, None], Q]]) >> 0)
            objective = cp.Minimize(g)
        elif shape == "ball":  # Q >= beta I: alpha * unit ball inside E(P), gamma = 1 / beta
            self.gamma = b = cp.Variable()
            cons.append(Q - b * np.eye(n) >> 0)
            objective = cp.Maximize(b)
        else:
            self.gamma = None
            cons.append(Q >> 1e-9 * np.eye(n))
            objective = cp.Maximize(cp.log_det(Q))
        self.shape = shape
        self.problem = cp.Problem(objective, cons)
        if not self.problem.is_dpp():  # pragma: no cover - a programming error
            raise RuntimeError("the quadratic_sdp program is not DPP")

    def size(self) -> float:
        """The SDP's own ellipsoid size: alpha with alpha * shape inside E(P)."""
        if self.shape == "box":
            return float(1.0 / np.sqrt(self.gamma.value))
        if self.shape == "ball":
            return float(np.sqrt(self.gamma.value))
        return float(np.exp(np.linalg.slogdet(self.Q.value)[1] / (2 * self.n)))


class _SystemModel:
    """Everything of the SDP that depends on the system and the settings but not on the gain."""

    def __init__(self, system, shape, ldi_points, secant):
        self.S = np.diag(system.scale)
        self.Sinv = np.diag(1.0 / system.scale)
        self.U = np.diag(system.u_max)
        self.secant = secant
        self.active = active_coordinates(system, kind=secant)
        lo, hi = system.domain
        self.contain = np.minimum(-lo, hi) / system.scale  # symmetric ellipsoid inside the box
        self.ldi_points = ldi_points
        self._ldi = {}
        self.system = system
        # The varying entries (so the vertex count) are those of the full domain; smaller
        # boxes give narrower, possibly degenerate, intervals on the same entries.
        self.varying = secant_ldi(system, np.ones(system.n_states), points=ldi_points, kind=secant)[1]
        self.n_vertices = 2 ** (len(self.varying) + system.n_inputs)
        self.shape = shape
        self.program = _SdpProgram(system, self.n_vertices, shape)
        self._strict = None

    @property
    def strict_program(self) -> _SdpProgram:
        """The same SDP with a decrease-margin parameter (built on first use)."""
        if self._strict is None:
            self._strict = _SdpProgram(self.system, self.n_vertices, self.shape, strict=True)
        return self._strict

    def ldi(self, r):
        r = float(r)
        if r not in self._ldi:
            scale = np.where(self.active, r, 1.0)
            verts, _ = secant_ldi(self.system, scale, points=self.ldi_points, entries=self.varying, kind=self.secant)
            tau = self.system.tau
            disc = []
            for A, B in verts:
                Ay = self.Sinv @ A @ self.S
                By = self.Sinv @ B @ self.U
                disc.append(_zoh(Ay, By, tau))
            self._ldi[r] = disc
        return self._ldi[r]

    def bound(self, r):
        return np.where(self.active, np.minimum(self.contain, r), self.contain) ** 2


class QuadraticSdpEstimator(RoaEstimator):
    """Quadratic Lyapunov function from the discrete-time saturation LMIs of Hu, Lin & Chen.

    What it certifies: the sublevel set ``{x : x^T P x < c}`` with c from the shared
    certifier (:func:`roacompare.certify`) on the true closed loop (RK4 of the nonlinear
    dynamics, saturated input held over tau), exactly like ``quadratic``; only P differs.

    How P is chosen (in domain-scaled coordinates, inputs normalized by u_max): for a
    region scale r, the nonlinear dynamics on the box ``B_r`` (the domain shrunk by r
    along the coordinates the nonlinearity depends on) are covered by a polytope of
    linear systems (:func:`secant_ldi`: interval bounds of the secant matrices,
    ``sin(th)/th in [sin(th_max)/th_max, 1]`` for the pendulum), each vertex
    discretized by zero-order hold. The SDP in ``Q = P^-1``, ``Z = H Q``

    * ``[[Q, (A_k Q + B_k (D_i F Q + D_i^- Z))^T], [., Q]] >= 0`` for every LDI vertex k
      and every 0/1 diagonal D_i (Hu, Lin & Chen 2002, Thm. 1),
    * ``[[1, z_j], [z_j^T, Q]] >= 0``: E(P) inside the linear region L(H) of H,
    * ``Q_ii <= (r s_i)^2`` on the nonlinear axes and ``Q_ii`` inside the domain,

    maximizes the ellipsoid E(P) = {x^T P x <= 1} in the chosen shape. r is searched:
    ``region_candidates`` values on (0, 1], then ``region_refine`` bisection steps
    around the best, the best being the one whose V certifies the most grid points on
    the true closed loop. The LQR-cost ellipsoid (``quadratic``'s V) is one more
    candidate, certified the same way; the one certifying more grid points is reported
    (``lqr_candidate``).

    Assumptions: ``f(0, 0) = 0``; the LDI is exact for the continuous dynamics up to the
    sampling of the secant bounds, but the vertex discretization covers the RK4 map
    only to O(tau^2): the SDP's own level (1, recorded as ``sdp_level``) is a design
    quantity, never the answer. The certified level is the shared certifier's.

    Parameters
    ----------
    certifier : {"grid", "lipschitz", "clipped"}
        Mode of :func:`roacompare.certify` for the final level (and the r search).
    solver : {"CLARABEL", "SCS"}
        cvxpy solver.
    fallback_solver : {"SCS", "CLARABEL"} or None
        Tried when ``solver`` errs or returns a non-optimal status.
    shape : {"box", "ball", "volume"}
        Objective: largest ``alpha`` with ``alpha * box`` (the domain box, scaled) inside
        E(P); largest scaled ball inside E(P); or largest volume (log det Q).
    secant : {"staircase", "segment"}
        Secant factorization of the nonlinearity: along the axes one at a time
        (the textbook sector forms) or along the straight segment from the origin.
    region_candidates : int
        Number of region scales r tried (evenly spaced on (0, 1]).
    region_refine : int
        Bisection steps around the best candidate.
    ldi_points : int
        Samples per axis for the secant bounds.
    lqr_candidate : bool
        Also certify the LQR-cost ellipsoid ``P(K)`` (the V of ``quadratic``:
        :func:`roacompare.lqr.strict_cost_matrix` with its default regularization, which
        is :func:`roacompare.cost_matrix` unless ``Q + K^T R K`` is singular) and report it when it
        certifies more grid points than the
        SDP's best P (diagnostic ``candidate``: ``"sdp"`` or ``"lqr"``), so the estimate
        is never smaller than ``quadratic``'s at the same gain; also when the LMIs have
        no solution at any region scale (the message says so). A solver breakdown (every
        attempt raised) stays a failed estimate. Costs one certification.
    decrease_margin : float in [0, 1)
        One more candidate, the strict SDP at the best region scale: the LMIs with
        ``(1 - delta) Q`` in the upper left block, i.e. ``A_k^T P A_k <= (1 - delta) P``
        at every vertex, ``delta = decrease_margin (1 - rho^2)`` with rho the spectral
        radius of the ZOH closed loop (:meth:`margin_of`). The non-strict LMIs'
        optimum lies on their boundary, where the decrease of some vertex is only
        semidefinite; when the LDI is exact at the origin (aircraft_pitch: linear but
        for saturation) the true RK4 loop's decrease then has an uncontrolled sign there
        and the verified mode refutes V at the origin. The strict candidate's decrease
        is ``-delta V`` for the model, which dominates the O(tau^5) ZOH-RK4 difference.
        It is reported when it certifies more grid points (``candidate="strict"``,
        diagnostic ``decrease_margin``). In verified mode it is proved in addition to
        the candidates the run without it proves, and reported when it proves strictly
        more; so no count is lower than without it. 0: no strict candidate.
        Costs one solve and one certification (verified mode: at most one more proof).
    verify_budget : int
        Verified mode: the most boxes whose decrease bound is evaluated per proof
        (:func:`roacompare.certify_lyapunov`'s ``budget``) before an unproved box lowers
        the level (an unfinished proof is a smaller level, never a claim). Coarse grids
        of 3-state systems need the most; a smaller budget trades level for time.
    """

    name = "quadratic_sdp"
    certified = True
    requires_polynomial = False
    required_modules = ("cvxpy", "clarabel")
    supports_batch = False
    stochastic = False
    certifier_modes = MODES

    def __init__(
        self,
        *,
        certifier: str = "grid",
        solver: str = "CLARABEL",
        fallback_solver: str | None = "SCS",
        shape: str = "volume",
        secant: str = "staircase",
        region_candidates: int = 5,
        region_refine: int = 2,
        ldi_points: int = 9,
        lqr_candidate: bool = True,
        decrease_margin: float = 0.05,
        verify_budget: int = 400_000,
    ):
        if certifier not in MODES:
            raise ValueError(f"unknown certifier mode {certifier!r}; use one of {MODES}")
        check_solver(solver)
        check_solver(fallback_solver, "fallback_solver", allow_none=True)
        if shape not in SHAPES:
            raise ValueError(f"unknown shape {shape!r}; use one of {SHAPES}")
        if secant not in SECANTS:
            raise ValueError(f"unknown secant {secant!r}; use one of {SECANTS}")
        for key, val, least in (
            ("region_candidates", region_candidates, 1),
            ("region_refine", region_refine, 0),
            ("ldi_points", ldi_points, 3),
        ):
            check_count(key, val, least)
        if not isinstance(lqr_candidate, (bool, np.bool_)):
            raise ValueError(f"lqr_candidate must be a bool, got {lqr_candidate!r}")
        if (
            isinstance(decrease_margin, (bool, np.bool_))
            or not isinstance(decrease_margin, (int, float, np.integer, np.floating))
            or not 0.0 <= decrease_margin < 1.0
        ):
            raise ValueError(f"decrease_margin must be a number in [0, 1), got {decrease_margin!r}")
        check_count("verify_budget", verify_budget)
        self._store_params(locals())
        self._models = weakref.WeakKeyDictionary()

    # -- the SDP ---------------------------------------------------------------------
    def _model(self, system) -> _SystemModel:
        key = (self.shape, int(self.ldi_points), self.secant)
        per = self._models.setdefault(system, {})
        if key not in per:
            per[key] = _SystemModel(system, *key)
        return per[key]

    def solve_sdp(self, system, K, r, margin: float = 0.0):
        """P (original coordinates) of the SDP at region scale r, with its size and status.

        ``margin`` > 0: the strict form, ``A_k^T P A_k <= (1 - margin) P`` at every vertex.

        Returns
        -------
        P : array (n, n)
        info : dict
            ``status`` (ok / inaccurate), ``message``, ``alpha`` (the SDP's ellipsoid size
            in its shape), ``solve_time``.

        Raises
        ------
        EstimationError
            Infeasible or failed solve.
        """
        model = self._model(system)
        prog = model.strict_program if margin > 0 else model.program
        if margin > 0:
            prog.margin.value = float(margin)
        m = system.n_inputs
        F = -np.linalg.solve(model.U, np.asarray(K, float)) @ model.S  # scaled, normalized
        Ds = [np.diag(d) for d in itertools.product((0.0, 1.0), repeat=m)]
        k = 0
        for Ad, Bd in model.ldi(r):
            for D in Ds:
                prog.Acl[k].value = Ad + Bd @ D @ F
                prog.N[k].value = Bd @ (np.eye(m) - D)
                k += 1
        prog.bound.value = model.bound(r)
        t0 = time.perf_counter()
        status, message = solve_status(prog.problem, self.solver, self.fallback_solver)
        Qy = prog.Q.value
        if Qy is None or not np.all(np.isfinite(Qy)):
            raise EstimationError(f"SDP returned no solution ({message})")
        Qy = 0.5 * (Qy + Qy.T)
        w = np.linalg.eigvalsh(Qy)
        if w[0] <= 1e-12 * max(w[-1], 1e-300):
            raise EstimationError(f"SDP solution Q is singular (eigenvalues {w.tolist()}; {message})")
        Py = np.linalg.inv(Qy)
        P = model.Sinv @ Py @ model.Sinv
        return 0.5 * (P + P.T), dict(
            status=status, message=message, alpha=prog.size(), solve_time=time.perf_counter() - t0
        )

    def margin_of(self, system, K) -> float:
        """The strict candidate's decrease margin at gain K: ``decrease_margin`` times
        ``1 - rho^2``, rho the spectral radius of the ZOH closed loop ``A - B K`` (the
        largest margin any quadratic V could have for the linearization itself is below
        ``1 - rho^2``), so the margin scales with the loop's own contraction per step."""
        Ad, Bd = system.discretization
        rho = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ np.asarray(K, float)))))
        return float(self.decrease_margin) * max(1.0 - rho * rho, 0.0)

    # -- estimation ------------------------------------------------------------------
    #: Verified mode: the most candidates (in decreasing grid-mode count) given a proof,
    #: besides the strict candidate's (see :meth:`_verified_choice`).
    VERIFY_CANDIDATES = 3

    def _search_mode(self):
        """The certifier mode that ranks the candidates: the requested one, except
        ``"verified"``, whose candidates are ranked in grid mode (one proof per
        candidate would cost 5-7 proofs)."""
        return "grid" if self.certifier == "verified" else self.certifier

    def _certify(self, system, loop, grid, P, mode=None):
        V = quadratic_form(P)
        mode = self._search_mode() if mode is None else mode
        return certify_lyapunov(V, loop.step, grid, mode=mode, gradient=V.gradient, budget=self.verify_budget), None

    def _verify(self, system, loop, grid, ranked, beat=None):
        """Verified mode: prove the grid-best candidate; while the best proof so far (or
        ``beat``, a proved record (P, certificate, key, grid count) to beat) is smaller
        than the next candidate's grid count (a proved level never exceeds the grid level
        of the same V, so only such a candidate can prove more), prove that one too, up to
        ``VERIFY_CANDIDATES`` proofs. ``ranked``: (grid count, P, key) in decreasing
        count. Returns the best proved record (``beat`` when none proves more; None when
        nothing was proved) and the number of proofs."""
        best, proofs = beat, 0
        for count, P, key in ranked:
            if proofs >= self.VERIFY_CANDIDATES or (best is not None and count <= int(best[1].inside.sum())):
                break
            cert, _ = self._certify(system, loop, grid, P, mode="verified")
            # a refutation at the origin costs no cell bounds: it does not count
            proofs += str(cert.limited_by) != "origin"
            if best is None or int(cert.inside.sum()) > int(best[1].inside.sum()):
                best = (P, cert, key, count)
        return best, proofs

    def _verified_choice(self, system, loop, grid, found, beat=None):
        """Verified mode on the candidates of :meth:`_search`: the proofs of the run
        without the strict candidate (``decrease_margin=0``: the SDP candidates and the
        LQR ellipsoid, its grid-mode choice first, :meth:`_verify`) and, in addition, the
        strict candidate's. The grid-mode choice goes first: when it is the strict
        candidate, its proof is the one the margin-free proofs must beat (a candidate
        they skip has a grid count no larger, so it could not prove more); otherwise the
        strict candidate is proved last, when its grid count exceeds the largest proved
        count. Either way the proved count is the larger of the margin-free run's and
        the strict candidate's, so never lower than without the strict candidate, at
        most one proof more. ``beat``: a proved record (P, certificate, key, grid count)
        to beat, or None (the caller's proofs: candidates that cannot beat it are not
        proved).

        Returns
        -------
        (P, cert, key, grid_count) or None, proofs
            The best proved record (``beat`` when nothing proves more; None when nothing
            was proved): its P and proof, its key (a region scale, ``"strict"`` or
            ``"lqr"``) and its grid-mode count; and the number of proofs made.
        """
        ranked = [(v[0], v[1], r) for r, v in found["ok"].items()]
        if found["cert_lqr"] is not None:
            ranked.append((int(found["cert_lqr"].inside.sum()), found["P_lqr"], "lqr"))
        # the margin-free grid-mode choice first (ties as the search broke them), then by count
        first = found["best"] if found["plain"] == "sdp" else found["plain"]
        ranked.sort(key=lambda t: (t[2] != first, -t[0]))
        strict = found["strict"]
        strict = [] if strict is None else [(strict[0], strict[1], "strict")]
        # the grid-mode choice's group is proved first, the other must beat it
        first, second = (strict, ranked) if found["candidate"] == "strict" else (ranked, strict)
        best, proofs = self._verify(system, loop, grid, first, beat)
        best, more = self._verify(system, loop, grid, second, best)
        return best, proofs + more

    def _search(self, system, loop, grid):
        """The candidates, certified in the search mode (:meth:`_search_mode`), and the
        search-mode choice among them.

        Returns
        -------
        dict
            ``ok`` (region scale -> (count, P, info, (cert, None)) of the solved SDPs),
            ``tried``, ``errors``, ``best`` (the best region scale, NaN when none
            solved), ``strict`` ((count, P, info, (cert, None)) or None), ``delta``,
            ``P_lqr`` / ``cert_lqr`` (None without ``lqr_candidate``), ``plain`` (the
            choice without the strict candidate: ``"sdp"`` or ``"lqr"``), and the
            choice: ``candidate``, ``P``, ``cert``, ``info``.
        """
        n_c, n_ref = int(self.region_candidates), int(self.region_refine)
        if not self._model(system).active.any():  # linear but for saturation: r is moot
            n_c, n_ref = 1, 0
        rs = [float(r) for r in np.linspace(1.0 / n_c, 1.0, n_c)]
        tried = {}
        errors, breakdowns = [], []

        def evaluate(r):
            if r in tried:
                return tried[r]
            try:
                P, info = self.solve_sdp(system, loop.K, r)
            except EstimationError as exc:
                errors.append(f"r={r:.3g}: {exc}")
                breakdowns.append(isinstance(exc, SolverBreakdown))
                tried[r] = None
                return None
            cert = self._certify(system, loop, grid, P)
            tried[r] = (int(cert[0].inside.sum()), P, info, cert)
            return tried[r]

        for r in rs:
            evaluate(r)
        step = 0.5 / n_c
        for _ in range(n_ref):
            ok = {r: v for r, v in tried.items() if v is not None}
            if not ok:
                break
            best = max(ok, key=lambda r: (ok[r][0], ok[r][2]["alpha"]))
            for r in (best - step, best + step):
                if 0.0 < r <= 1.0:
                    evaluate(float(r))
            step *= 0.5
        ok = {r: v for r, v in tried.items() if v is not None}
        failed = "quadratic_sdp: no region scale gave a solution: " + "; ".join(errors)
        if not ok and (not self.lqr_candidate or all(breakdowns)):
            raise EstimationError(failed)
        if ok:
            best = max(ok, key=lambda r: (ok[r][0], ok[r][2]["alpha"]))
            count, P, info, (cert, _) = ok[best]
        else:  # the LMIs have no (nonsingular) solution at this gain: the LQR candidate only
            best, count, P, cert = float("nan"), -1, None, None
            info = dict(status=Status.OK, message=failed + "; reported the LQR-cost ellipsoid", alpha=float("nan"))
        sdp_count = count
        candidate = "sdp"
        strict, delta = None, 0.0
        if self.decrease_margin > 0 and ok:
            # the strict SDP at the best region scale: one more candidate, certified the same way
            delta = self.margin_of(system, loop.K)
            try:
                P_s, info_s = self.solve_sdp(system, loop.K, best, margin=delta)
                cert_s = self._certify(system, loop, grid, P_s)
                strict = (int(cert_s[0].inside.sum()), P_s, info_s, cert_s)
            except EstimationError as exc:
                info = dict(info, message=f"{info['message']}; strict (margin {delta:.3g}): {exc}")
            if strict is not None and strict[0] > count:
                count, P, info, (cert, _) = strict
                candidate = "strict"
        cert_lqr = P_lqr = None
        plain = "sdp"
        if self.lqr_candidate:
            # the LQR-cost ellipsoid, certified the same way: never less than `quadratic`
            P_lqr = strict_cost_matrix(system, loop.K)[0]
            cert_lqr, _ = self._certify(system, loop, grid, P_lqr)
            if int(cert_lqr.inside.sum()) > sdp_count:
                plain = "lqr"
            if int(cert_lqr.inside.sum()) > count:
                P, cert, candidate = P_lqr, cert_lqr, "lqr"
        return dict(
            ok=ok,
            tried=tried,
            errors=errors,
            best=best,
            strict=strict,
            delta=delta,
            P_lqr=P_lqr,
            cert_lqr=cert_lqr,
            plain=plain,
            candidate=candidate,
            P=P,
            cert=cert,
            info=info,
        )

    def _estimate(self, system, loop, grid):
        found = self._search(system, loop, grid)
        ok, best, strict, delta = found["ok"], found["best"], found["strict"], found["delta"]
        candidate, P, cert, info = found["candidate"], found["P"], found["cert"], found["info"]
        proofs = 0
        if self.certifier == "verified":
            (P, cert, key, _), proofs = self._verified_choice(system, loop, grid, found)
            candidate = key if key in ("lqr", "strict") else "sdp"
            if candidate == "sdp":
                best, info = key, ok[key][2]
            elif candidate == "strict":
                info = strict[2]
        V = quadratic_form(P)
        diagnostics = {
            **cert.diagnostics(),
            "candidate": candidate,
            "sdp_level": 1.0,
            "sdp_alpha": info["alpha"],
            "region_scale": float(best),
            "level_over_sdp_level": float(cert.level),
            "n_solves": len(found["tried"]) + (strict is not None),
            "n_failed_solves": len(found["errors"]),
            "decrease_margin": float(delta) if candidate == "strict" else 0.0,
            "lambda_max_P": float(np.linalg.eigvalsh(P)[-1]),
        }
        if cert.verified is not None:
            diagnostics["proofs"] = proofs
        return self.make_estimate(
            system,
            loop.K,
            grid,
            inside=cert.inside,
            level=float(cert.level),
            lyapunov=V,
            status=info["status"],
            message=info["message"],
            diagnostics=diagnostics,
        )
