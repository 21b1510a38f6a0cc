# Over the ~600-line guide (1230 lines): one estimator whose programs (the V search, the
# multiplier search, the level bisection, the verified-mode hooks) share the Gram-basis and
# closed-loop-model bookkeeping. Issue 37 (SOS at its best) rewrites the V search; the split
# into a package (model, programs, search) belongs with that change, not before it.
"""``sos``: polynomial Lyapunov function from sum-of-squares programs (Gram matrices, cvxpy).

The SOS programs shape V on a polynomial model of the closed loop; the shared certifier
sizes the final set on the true closed loop, like every other estimator's.
"""

from __future__ import annotations

import itertools
import re
import time
import weakref

import numpy as np

from roacompare.plugin import (
    MODES,
    EstimationError,
    Interval,
    ModeHandoff,
    RoaEstimator,
    Status,
    bisect_widest,
    certify_lyapunov,
    check_count,
    check_solver,
    is_positive_definite,
    mat_vec,
    quadratic_form,
    rk4_held,
    solve_status,
    strict_cost_matrix,
)

from ._poly import MonomialIndex, Poly, PolyEnclosure, box_moments, gram_map, monomials, product_gram_map, product_map
from .sdp import QuadraticSdpEstimator

__all__ = [
    "SosEstimator",
    "closed_loop_model",
    "is_odd_symmetric",
    "polynomial_level",
    "DECREASES",
    "INITIALS",
    "SYMMETRIES",
]

DECREASES = ("continuous", "discrete", "best")
INITIALS = ("quadratic_sdp", "lqr")
SYMMETRIES = ("auto", "none")
#: V - POSITIVITY * |y|^2 must be SOS (domain-scaled coordinates y).
POSITIVITY = 1e-4


class _NoLevel(EstimationError):
    """The level program solved, but certifies no positive level for this V."""


# --------------------------------------------------------------------------------------
# Polynomial model of the closed loop
# --------------------------------------------------------------------------------------


def _regions(m):
    """Saturation regions: one of "lin", "hi", "lo" per input (3^m regions)."""
    return list(itertools.product(("lin", "hi", "lo"), repeat=m))


def _mirror(region):
    """The region seen from -y: saturated high and low swap."""
    return tuple({"hi": "lo", "lo": "hi"}.get(k, k) for k in region)


def _kept_regions(m, symmetric):
    """All regions, or one of each mirror pair (the first saturated input high)."""
    regions = _regions(m)
    if not symmetric:
        return regions
    return [r for r in regions if next((k for k in r if k != "lin"), "hi") == "hi"]


def _parity_blocks(basis, symmetric):
    """Gram bases: the whole basis, or its even- and odd-degree monomials.

    An even polynomial is SOS iff it has a Gram matrix that is block diagonal in these
    two blocks (average a Gram matrix of p(y) with that of p(-y)); so the split is exact.
    """
    if not symmetric:
        return [basis]
    par = basis.sum(axis=1) % 2
    return [basis[par == k] for k in (0, 1) if np.any(par == k)]


def _even(basis, symmetric):
    return basis[basis.sum(axis=1) % 2 == 0] if symmetric else basis


def is_odd_symmetric(system, *, taylor_order: int = 5, discrete: bool = False, rtol: float = 1e-12) -> bool:
    """Whether the closed loop's polynomial model is odd, ``F(-y) = -F(y)``, for any gain.

    True when the domain box is symmetric about the origin, the linear region's model
    has only odd monomials and each saturated region's model is the mirror image of its
    mirror region's (``F_lo(y) = -F_hi(-y)``), checked on the models of a probe gain
    (u = -K x is odd in x for every K, so the property is the dynamics'). The pendulums,
    the steering model, the aircraft and Van der Pol all are.
    """
    lo, hi = system.domain
    if not np.allclose(lo, -hi, rtol=rtol, atol=0.0):
        return False
    probe = np.linspace(0.7, 1.3, system.n_inputs * system.n_states).reshape(system.n_inputs, system.n_states)
    models = {
        r: closed_loop_model(system, probe, r, taylor_order, discrete=discrete) for r in _regions(system.n_inputs)
    }
    for r, F in models.items():
        G = models[_mirror(r)]
        for p, q in zip(F, G):
            # q(y) must equal -p(-y): coefficient -(-1)^|e| c_e of p
            flipped = Poly(p.exps, -p.coefs * (-1.0) ** p.exps.sum(axis=1), nvars=p.nvars) if len(p.coefs) else p
            diff = (q - flipped).exact()
            scale = max(p.max_abs_coef(), q.max_abs_coef(), 1e-300)
            if diff.exps.shape[0] and diff.max_abs_coef() > rtol * scale:
                return False
    return True


def _jets(system, order):
    """State jets X = scale * y (1, n) as an object array, and the list of y variables."""
    n = system.n_states
    y = Poly.variables(n, order)
    X = np.empty((1, n), dtype=object)
    for i in range(n):
        X[0, i] = float(system.scale[i]) * y[i]
    return X, y


def _inputs(system, K, region, X):
    m = system.n_inputs
    U = np.empty((1, m), dtype=object)
    for j, kind in enumerate(region):
        if kind == "lin":
            U[0, j] = -sum(float(K[j, i]) * X[0, i] for i in range(system.n_states))
        else:
            U[0, j] = float(system.u_max[j]) * (1.0 if kind == "hi" else -1.0) + 0.0 * X[0, 0]
    return U


def _taylor(system, X, U):
    """``f`` evaluated on Taylor jets, or an EstimationError naming what the polynomial
    model does not support (a function without a Taylor rule, a comparison, abs...)."""
    try:
        return system.f(X, U)
    except (TypeError, AttributeError) as exc:
        text = str(exc)
        hit = re.search(r"no callable (\w+) method", text)
        what = (
            f"the function np.{hit.group(1)}"
            if hit
            else (
                "a comparison or branch on the state (np.clip, np.where, abs, ...)"
                if "not supported between" in text or "abs()" in text
                else f"an operation ({text})"
            )
        )
        raise EstimationError(
            f"the dynamics of {system.name!r} use {what}, which the polynomial (Taylor) model does not support "
            f"(supported: + - * /, integer powers, sin, cos, tan, exp, arctan)"
        ) from None


def _model_order(system, order):
    """Taylor order actually used: for polynomial dynamics, high enough to be exact."""
    return max(order, 9) if system.polynomial else order


def closed_loop_model(system, K, region, order, *, discrete=False):
    """Polynomial model of the closed loop in one saturation region, domain-scaled.

    Parameters
    ----------
    system : ControlSystem
    K : array (m, n)
    region : tuple of {"lin", "hi", "lo"}
        Per input: linear (u = -K x), saturated high (u = u_max) or low (u = -u_max).
    order : int
        Taylor order at the origin (exact for polynomial dynamics of at most this degree;
        for ``system.polynomial`` the order is raised to 9 so the model is exact).
    discrete : bool
        False: ``ydot = f(S y, u) / s``. True: one RK4 step of tau with the input held,
        in Taylor arithmetic truncated at the continuous model's degree (or ``order``
        if larger).

    Returns
    -------
    list of Poly
        n polynomials in the scaled state y = x / scale.
    """
    s = system.scale
    X, y = _jets(system, _model_order(system, order))
    U = _inputs(system, K, region, X)
    F = _taylor(system, X, U)
    cont = [(F[0, i] / float(s[i])).exact() for i in range(system.n_states)]
    if not discrete:
        return cont
    # RK4 of a polynomial has degree deg(f)^4: truncate at the continuous model's degree
    X, y = _jets(system, max(order, max(p.degree for p in cont)))
    U = _inputs(system, K, region, X)
    Xn = rk4_held(lambda x, u: _taylor(system, x, u), X, U, system.tau)
    return [(Xn[0, i] / float(s[i])).exact() for i in range(system.n_states)]


# --------------------------------------------------------------------------------------
# The two SOS programs (built once per system and settings, DPP)
# --------------------------------------------------------------------------------------


def _gram(blocks):
    """vec(G_b) of a new PSD Gram variable G_b per block (column-major, as gram_map)."""
    import cvxpy as cp

    return [cp.vec(cp.Variable((len(b),) * 2, PSD=True), order="F") for b in blocks]


def _sos_equal(expr, blocks, index, rows):
    """``expr == z^T G z`` with one PSD block per Gram basis, on the target rows ``rows``."""
    vecs = _gram(blocks)
    rhs = sum(gram_map(b, index)[rows] @ v for b, v in zip(blocks, vecs))
    return expr[rows] == rhs


def _minus_multipliers(expr, blocks, n_terms):
    """Subtract one S-procedure term M_b vec(S_b), S_b PSD, per multiplier Gram block b;
    the M_b are parameters set per gain. Returns (expression, [M_b])."""
    import cvxpy as cp

    Ms = []
    vecs = _gram(blocks)
    for b, v in zip(blocks, vecs):
        M = cp.Parameter((n_terms, len(b) ** 2))
        expr = expr - M @ v
        Ms.append(M)
    return expr, Ms


class _Structure:
    """Bases, degrees, constant maps and the two parametrized programs.

    With ``symmetric`` (an odd closed-loop model, :func:`is_odd_symmetric`) V, the
    multipliers of the linear region and the certificate polynomials are even: V keeps
    only even-degree monomials, the Gram matrices split into even and odd blocks, the
    mirror regions (saturated low) are implied by the kept ones (substitute -y) and
    dropped. By convexity and symmetry of the programs (symmetrize any solution) the
    reduced programs have the same optimum as the full ones.
    """

    def __init__(self, system, degree, taylor_order, multiplier_degree, discrete, model_degree, symmetric=False):
        import cvxpy as cp

        n, m = system.n_states, system.n_inputs
        self.n, self.m = n, m
        self.discrete = discrete
        self.symmetric = sym = bool(symmetric)
        v = degree // 2
        self.degree = degree
        self.vbasis = _even(monomials(n, 2, degree), sym)  # V has no constant or linear terms
        nv = len(self.vbasis)
        self.dd = dd = degree - 1 + model_degree  # degree of the decrease polynomial
        dl = multiplier_degree + ((dd + multiplier_degree) % 2)
        self.D = D = max(dd + dl, degree + 2)
        if (D - degree) % 2:
            D += 1
            self.D = D
        self.d = (D - degree) // 2
        self.lam_deg = D - dd
        self.dec_basis = monomials(n, 0, dd)
        self.target = monomials(n, 0, D)
        self.tindex = MonomialIndex(self.target)
        nT = len(self.target)
        self.regions = _kept_regions(m, sym)
        y = Poly.variables(n)
        self.y = y
        yy = sum((yi * yi for yi in y), Poly.constant(0.0, n))
        self.xxd = yy**self.d
        self.c_xxd = self.xxd.coefficients(self.target)
        self.Cxx = product_map(self.xxd, self.vbasis, self.tindex)
        # Gram bases: without the constant monomial where the polynomial vanishes at 0;
        # an all-linear region of a symmetric model has even polynomials only
        self.main_blocks, self.sig_blocks, self.lam_basis, self.rows = {}, {}, {}, {}
        even_rows = np.flatnonzero(self.target.sum(axis=1) % 2 == 0)
        for r in self.regions:
            lin_all = all(k == "lin" for k in r)
            even = sym and lin_all
            self.main_blocks[r] = _parity_blocks(monomials(n, 1 if lin_all else 0, D // 2), even)
            self.sig_blocks[r] = []
            for j, kind in enumerate(r):
                dg = 2 if kind == "lin" else 1
                for b in _parity_blocks(monomials(n, 1 if lin_all else 0, (D - dg) // 2), even):
                    self.sig_blocks[r].append((j, b))
            self.lam_basis[r] = _even(monomials(n, 0, self.lam_deg), even)
            self.rows[r] = even_rows if even else np.arange(nT)

        # ---- level program: V fixed, maximize rho -------------------------------------
        self.L_rho = cp.Variable()
        self.L_cV = cp.Parameter(nT)
        self.L_cap = cp.Parameter(nonneg=True)
        self.L_lam, self.L_Ml, self.L_Ms = {}, {}, {}
        cons = [self.L_rho <= self.L_cap]
        for r in self.regions:
            lam = cp.Variable(len(self.lam_basis[r]))
            Ml = cp.Parameter((nT, len(self.lam_basis[r])))
            expr, Ms = _minus_multipliers(
                self.L_cV - self.L_rho * self.c_xxd + Ml @ lam, [b for _, b in self.sig_blocks[r]], nT
            )
            cons.append(_sos_equal(expr, self.main_blocks[r], self.tindex, self.rows[r]))
            self.L_lam[r], self.L_Ml[r], self.L_Ms[r] = lam, Ml, Ms
        self.level = cp.Problem(cp.Maximize(self.L_rho), cons)

        # ---- V program: multipliers lambda fixed, level 1, minimize int_box V -------------
        lo, hi = system.domain
        ylo, yhi = lo / system.scale, hi / system.scale
        self.V_c = c = cp.Variable(nv)
        self.V_L, self.V_Ms = {}, {}
        cons = []
        for r in self.regions:
            L = cp.Parameter((nT, nv))
            expr, Ms = _minus_multipliers(self.Cxx @ c - self.c_xxd + L @ c, [b for _, b in self.sig_blocks[r]], nT)
            cons.append(_sos_equal(expr, self.main_blocks[r], self.tindex, self.rows[r]))
            self.V_L[r], self.V_Ms[r] = L, Ms
        # positivity: V - eps |y|^2 SOS
        t0 = monomials(n, 0, degree)
        i0 = MonomialIndex(t0)
        r0 = np.flatnonzero(t0.sum(axis=1) % 2 == 0) if sym else np.arange(len(t0))
        E0 = product_map(Poly.constant(1.0, n), self.vbasis, i0)
        cons.append(
            _sos_equal(E0 @ c - POSITIVITY * yy.coefficients(t0), _parity_blocks(monomials(n, 1, v), sym), i0, r0)
        )
        # containment of {V < 1} in the domain: outside slab i, V >= 1 (the slab's
        # polynomial is even when the box is symmetric, so the multiplier is too)
        one = Poly.constant(1.0, n).coefficients(t0)
        for i in range(n):
            q = (y[i] - float(ylo[i])) * (y[i] - float(yhi[i]))  # >= 0 outside the slab
            expr = E0 @ c - one
            tblocks = _parity_blocks(monomials(n, 0, v - 1), sym)
            for b, t in zip(tblocks, _gram(tblocks)):
                expr = expr - product_gram_map(q, b, i0) @ t
            cons.append(_sos_equal(expr, _parity_blocks(monomials(n, 0, v), sym), i0, r0))
        self.moments = box_moments(self.vbasis, ylo, yhi)
        self.moments = self.moments / np.abs(self.moments).max()
        self.vstep = cp.Problem(cp.Minimize(self.moments @ c), cons)
        for prob in (self.level, self.vstep):
            if not prob.is_dpp():  # pragma: no cover - a programming error
                raise RuntimeError("SOS program is not DPP")


class _GainData:
    """Everything that depends on the gain: region models, decrease maps, S-procedure maps."""

    def __init__(self, st: _Structure, system, K, taylor_order, models=None):
        """``models``: the region models of this gain when already built (they do not
        depend on the degree of V); a dict that receives them otherwise."""
        models = {} if models is None else models
        for r in st.regions:
            if r not in models:
                models[r] = closed_loop_model(system, K, r, taylor_order, discrete=st.discrete)
        self.models = {r: models[r] for r in st.regions}
        tau = system.tau
        self.D = {}
        for r, fr in self.models.items():
            cols = []
            if st.discrete:
                phi = [p.truncate(st.dd) for p in fr]
                maxe = st.vbasis.max(axis=0)
                powers = []
                for i in range(st.n):
                    pw = [Poly.constant(1.0, st.n, st.dd)]
                    for _ in range(int(maxe[i])):
                        pw.append(pw[-1] * phi[i])
                    powers.append(pw)
            for e in st.vbasis:
                mono = Poly(e[None, :], [1.0])
                if st.discrete:
                    comp = Poly.constant(1.0, st.n, st.dd)
                    for i, k in enumerate(e):
                        if k:
                            comp = comp * powers[i][k]
                    dec = (comp.exact() - mono) / tau
                else:
                    dec = sum((mono.diff(i) * fr[i] for i in range(st.n)), Poly.constant(0.0, st.n))
                cols.append(dec.coefficients(st.dec_basis) if dec.exps.shape[0] else np.zeros(len(st.dec_basis)))
            self.D[r] = np.stack(cols, axis=1)  # (n_dec, nv)
        KS = np.asarray(K, float) * system.scale[None, :] / system.u_max[:, None]  # w = KS y
        yv = st.y
        w = [sum((float(KS[j, i]) * yv[i] for i in range(st.n)), Poly.constant(0.0, st.n)) for j in range(st.m)]
        self.Ms = {}
        for r in st.regions:
            mats = []
            for j, b in st.sig_blocks[r]:
                kind = r[j]
                if kind == "lin":
                    g = 1.0 - w[j] * w[j]
                elif kind == "hi":  # u = -K x >= u_max
                    g = -w[j] - 1.0
                else:
                    g = w[j] - 1.0
                mats.append(product_gram_map(g, b, st.tindex))
            self.Ms[r] = mats


class SosEstimator(RoaEstimator):
    """Polynomial Lyapunov function of even degree from SOS programs.

    What it certifies: ``{x : V(x) < c}`` with V a polynomial of the chosen degree and c
    from the shared certifier (:func:`roacompare.certify`) on the true closed loop,
    exactly like every other Lyapunov estimator. The SOS programs choose V.

    Model (domain-scaled coordinates ``y = x / scale``): in each saturation region
    (per input: linear ``u = -K x``, saturated high, saturated low; ``3^m`` regions)
    the closed loop is a polynomial: the dynamics themselves when they are polynomial
    (exact), otherwise their Taylor polynomial at the origin of order ``taylor_order``
    (computed by truncated Taylor arithmetic on the system's own ``f``). The region is
    imposed by the S-procedure: ``1 - (k_j y)^2 >= 0`` (normalized), ``-k_j y - 1 >= 0``
    or ``k_j y - 1 >= 0``, each with an SOS multiplier.

    Level (single SOS program, no bisection; the formulation of Drake's
    ``RegionOfAttraction``, extended by regions): with V fixed, maximize rho subject to
    ``(y'y)^d (V - rho) + lambda_r(y) dV_r(y) - sum_j s_rj(y) g_rj(y)`` SOS for every
    region r, lambda_r free, s_rj SOS. Where the decrease dV_r vanishes inside region
    r, V >= rho; so dV < 0 on ``{V < rho} \\ {0}`` of the model. dV is ``grad V . f``
    (``decrease="continuous"``) or ``(V(Phi(y)) - V(y)) / tau`` with Phi the model's RK4
    step truncated at the model degree (``"discrete"``).

    V (the V-multiplier alternation, ``iterations`` rounds): with the multipliers
    lambda_r of the last level program fixed and rho = 1, minimize the integral of V
    over the domain box subject to the same region conditions (now linear in V),
    ``V - 1e-4 |y|^2`` SOS, and ``{V < 1}`` inside the domain (``V - 1 - t_i(y) (y_i -
    lo_i)(y_i - hi_i)`` SOS per axis). The previous V scaled by its level is feasible,
    so a round never loses the model level; each new V gets a new level program.
    The start is the quadratic V of ``quadratic_sdp`` (``initial="quadratic_sdp"``) or
    of the LQR cost (``"lqr"``). With the degree continuation (default) the alternation
    runs at degree 2, 4, ... up to ``degree``, each degree starting from the best V so
    far. Every iterate is certified on the true closed loop and the one certifying the
    most grid points is returned (so the answer never gets worse than the starting
    quadratic's, nor than a lower degree's). When the level program proves no positive level for
    the starting V (a decrease that is only semidefinite near the origin, as for many
    aircraft gains), the starting V's certificate is reported, ``sos_level`` NaN and
    the message saying so; a solver failure is a failed estimate.

    Verified mode (``certifier="verified"``): the search is the grid mode's; the best
    records by grid count are proved at each degree of the continuation, from
    ``degree`` down, and then the start: with ``initial="quadratic_sdp"`` the proofs
    ``quadratic_sdp`` itself makes in verified mode (this estimator's solvers and
    ``verify_budget``, its other hyperparameters default), otherwise the starting V's
    (:meth:`_verify_all`). The largest proved set is reported, so the promise holds for
    the proved sets too: never smaller than ``quadratic_sdp``'s verified estimate (or
    the starting V's proof), nor than the verified estimate of a lower degree. Diagnostic
    ``proved_candidate``: ``"sos"`` for a record of the SOS programs, else the
    ``quadratic_sdp`` candidate proved (``"sdp"``, ``"strict"``, ``"lqr"``), whose
    quadratic form is then the estimate's V; ``proofs``: the proofs made (at most
    ``VERIFY_CANDIDATES`` per degree, besides ``quadratic_sdp``'s).

    Assumptions: ``f(0, 0) = 0``; for non-polynomial dynamics the SOS conditions hold
    for the Taylor model only, and for ``"discrete"`` for the truncated RK4 model; the
    SOS level (``sos_level``, recorded) is a design quantity. Soundness rests on the
    shared certifier.

    Parameters
    ----------
    degree : int
        Even degree of V (2, 4, 6, ...).
    taylor_order : int
        Order of the Taylor model of non-polynomial dynamics (polynomial dynamics are
        used exactly).
    decrease : {"continuous", "discrete", "best"}
        Decrease condition of the SOS programs; ``"best"`` runs both and keeps the one
        certifying more grid points on the true closed loop.
    iterations : int
        Rounds of the V-multiplier alternation (0: only the level of the initial V).
    initial : {"quadratic_sdp", "lqr"}
        Starting quadratic V.
    multiplier_degree : int
        Degree of the free multipliers lambda_r (raised by one when parity requires).
    certifier : {"grid", "lipschitz", "clipped"}
        Mode of :func:`roacompare.certify`.
    solver : {"CLARABEL", "SCS"}
        cvxpy solver.
    fallback_solver : {"SCS", "CLARABEL"} or None
        Tried when ``solver`` errs or returns a non-optimal status.
    symmetry : {"auto", "none"}
        ``"auto"``: when the closed-loop model is odd (:func:`is_odd_symmetric`; all the
        built-in benchmarks) solve the symmetry-reduced programs (even V, block-diagonal
        Gram matrices, mirror regions dropped), which have the same optimum at about
        half the cost. ``"none"``: always the full programs. Recorded as ``symmetric``.
    continuation : bool
        Degree continuation: solve the alternation at degree 2, then 4, ..., up to
        ``degree``, each degree started from the best certified V of the degrees below
        (feasible for the higher-degree programs with zero higher coefficients), and
        report the best certified iterate over all of them. So raising the degree never
        shrinks the set at the same gain (degree 4 reports at least what degree 2 does, in
        verified mode too), at the cost of the lower-degree programs (about +25 % time at degree 4).
        Diagnostics: ``degree_of_best`` (the degree whose program produced the reported
        V; the V may have lower degree), ``best_so_far`` (the best count after each
        degree, ``"2:15930 4:18209"``). False: degree ``degree`` only, from the quadratic.
    verify_budget : int
        Verified mode: the most boxes whose decrease bound is evaluated per proof
        (:func:`roacompare.certify_lyapunov`'s ``budget``) before an unproved box lowers
        the level (an unfinished proof is a smaller level, never a claim). Coarse grids
        of 3-state systems need the most; a smaller budget trades level for time.
    """

    name = "sos"
    certified = True
    requires_polynomial = False  # builds its own polynomial model
    required_modules = ("cvxpy", "clarabel")
    supports_batch = False
    stochastic = False
    certifier_modes = MODES

    def __init__(
        self,
        *,
        degree: int = 4,
        taylor_order: int = 5,
        decrease: str = "continuous",
        iterations: int = 2,
        initial: str = "quadratic_sdp",
        multiplier_degree: int = 2,
        certifier: str = "grid",
        solver: str = "CLARABEL",
        fallback_solver: str | None = "SCS",
        symmetry: str = "auto",
        continuation: bool = True,
        verify_budget: int = 400_000,
    ):
        for key, val, least in (
            ("degree", degree, 2),
            ("taylor_order", taylor_order, 1),
            ("iterations", iterations, 0),
            ("multiplier_degree", multiplier_degree, 0),
        ):
            check_count(key, val, least)
        if degree % 2:
            raise ValueError(
                f"degree must be even (a Lyapunov function of odd degree cannot be positive definite), got {degree!r}"
            )
        if decrease not in DECREASES:
            raise ValueError(f"unknown decrease {decrease!r}; use one of {DECREASES}")
        if initial not in INITIALS:
            raise ValueError(f"unknown initial {initial!r}; use one of {INITIALS}")
        if symmetry not in SYMMETRIES:
            raise ValueError(f"unknown symmetry {symmetry!r}; use one of {SYMMETRIES}")
        check_solver(solver)
        check_solver(fallback_solver, "fallback_solver", allow_none=True)
        if not isinstance(continuation, (bool, np.bool_)):
            raise ValueError(f"continuation must be a bool, got {continuation!r}")
        check_count("verify_budget", verify_budget)
        self._store_params(locals())
        self._structures = weakref.WeakKeyDictionary()
        self._sdp = None
        self._sdp_settings = None

    # -- building blocks -------------------------------------------------------------
    def _structure(self, system, discrete: bool, degree: int) -> _Structure:
        key = (int(degree), int(self.taylor_order), int(self.multiplier_degree), discrete, self.symmetry)
        per = self._structures.setdefault(system, {})
        if key not in per:
            symmetric = self.symmetry == "auto" and is_odd_symmetric(
                system, taylor_order=int(self.taylor_order), discrete=discrete
            )
            # model degree from a probe gain (the degree does not depend on the gain)
            probe = np.ones((system.n_inputs, system.n_states))
            mdeg = max(
                p.degree
                for r in _regions(system.n_inputs)
                for p in closed_loop_model(system, probe, r, int(self.taylor_order), discrete=discrete)
            )
            per[key] = _Structure(
                system,
                int(degree),
                int(self.taylor_order),
                int(self.multiplier_degree),
                discrete,
                max(mdeg, 1),
                symmetric,
            )
        return per[key]

    def _start_estimator(self) -> QuadraticSdpEstimator:
        """The ``quadratic_sdp`` of the start, in the search mode (the verified mode proves
        its candidates later), with this estimator's solvers and ``verify_budget``."""
        settings = (self._search_mode(), self.solver, self.fallback_solver, self.verify_budget)
        if self._sdp is None or self._sdp_settings != settings:
            self._sdp = QuadraticSdpEstimator(
                certifier=settings[0],
                solver=self.solver,
                fallback_solver=self.fallback_solver,
                verify_budget=self.verify_budget,
            )
            self._sdp_settings = settings
        return self._sdp

    def _initial_P(self, system, loop, grid):
        """The starting P, its name (``"quadratic_sdp"`` or ``"lqr"``) and the search of
        ``quadratic_sdp`` it came from (None for the LQR start), whose candidates the
        verified mode proves as ``quadratic_sdp`` does (:meth:`_verify_all`)."""
        if self.initial == "quadratic_sdp":
            try:
                found = self._start_estimator()._search(system, loop, grid)
                # quadratic_sdp reports the LQR-cost ellipsoid where it certifies more
                # ("sdp" or its strict candidate: an SDP solution either way)
                return found["P"], "lqr" if found["candidate"] == "lqr" else "quadratic_sdp", found
            except EstimationError:
                pass
        return strict_cost_matrix(system, loop.K)[0], "lqr", None

    def _level(self, st, gd, coefs, cap):
        """Level program for V = coefs on st.vbasis, rho <= cap.

        Returns (rho, {region: lambda}, status, message)."""
        if not cap > 0:  # an alternation iterate can dip to <= 0 on the boundary numerically
            raise _NoLevel(f"V's minimum on the domain boundary is {cap:.3g}: not a Lyapunov candidate")
        V = Poly.from_coefs(st.vbasis, coefs)
        st.L_cV.value = (st.xxd * V).coefficients(st.target)
        st.L_cap.value = cap
        for r in st.regions:
            dec = Poly.from_coefs(st.dec_basis, gd.D[r] @ coefs)
            st.L_Ml[r].value = product_map(dec, st.lam_basis[r], st.tindex)
            for M, val in zip(st.L_Ms[r], gd.Ms[r]):
                M.value = val
        status, message = solve_status(st.level, self.solver, self.fallback_solver)
        rho = float(st.L_rho.value)
        if not np.isfinite(rho):
            raise EstimationError(f"SOS level program gave level {rho} ({message})")
        if rho <= 0:  # solved: the conditions prove no positive level for this V
            raise _NoLevel(f"SOS level program gave level {rho:.3g} ({message})")
        lams = {r: np.array(st.L_lam[r].value, float) for r in st.regions}
        return rho, lams, status, message

    def _vstep(self, st, gd, lams):
        for r in st.regions:
            lam = Poly.from_coefs(st.lam_basis[r], lams[r])
            st.V_L[r].value = product_map(lam, st.dec_basis, st.tindex) @ gd.D[r]
            for M, val in zip(st.V_Ms[r], gd.Ms[r]):
                M.value = val
        status, message = solve_status(st.vstep, self.solver, self.fallback_solver)
        c = st.V_c.value
        if c is None or not np.all(np.isfinite(c)):
            raise EstimationError(f"SOS V program returned no solution ({message})")
        return np.array(c, float), status, message

    def _search_mode(self):
        """The certifier mode that ranks the iterates: the requested one, except
        ``"verified"``, whose iterates are ranked in grid mode (see the class docstring)."""
        return "grid" if self.certifier == "verified" else self.certifier

    def _certify(self, system, loop, grid, st, coefs):
        V = _PolyLyapunov(Poly.from_coefs(st.vbasis, coefs), system.scale)
        on_grid = _GridTerms.of(self, grid).bind(V)
        return certify_lyapunov(on_grid, loop.step, grid, mode=self._search_mode(), gradient=V.gradient), V

    #: Verified mode: the most records (in decreasing grid-mode count) given a proof per
    #: degree of the continuation (see :meth:`_verify_all`).
    VERIFY_CANDIDATES = 2

    def _verify(self, system, loop, grid, ranked, best, proved):
        """Verified mode: prove the grid-best record; while the best proof so far (``best``,
        a proved record to beat, or None) is smaller than the next record's grid count (a
        proved level never exceeds the grid level of the same V, so only such a record
        can prove more), prove that one too, up to ``VERIFY_CANDIDATES`` proofs. The
        proved set is the connected component of ``{V < c}`` holding the origin, which
        the certifier front end reports for a V that is not declared convex
        (``cert.inside`` and ``cert.membership``, see :mod:`roacompare.certify`).
        ``proved``: proofs already made (:meth:`_proof_key` of V -> proof), reused and
        extended: the two chains of ``decrease="best"`` each open with their own copy of
        the starting V, proved once.

        Returns the best record with ``cert`` the proof and ``count`` the proved
        component's grid count, and the number of proofs made (a reused one counts
        toward ``VERIFY_CANDIDATES`` but is not made again)."""
        tried, made = 0, 0
        for rec in ranked:
            if tried >= self.VERIFY_CANDIDATES or (best is not None and rec["count"] <= best["count"]):
                break
            V = rec["V"]
            key = self._proof_key(V)
            cert = proved.get(key)
            if cert is None:
                cert = certify_lyapunov(
                    V,
                    loop.step,
                    grid,
                    mode="verified",
                    gradient=V.gradient,
                    values=rec["cert"].values,
                    budget=self.verify_budget,
                )
                proved[key] = cert
                made += str(cert.limited_by) != "origin"
            # a refutation at the origin costs no cell bounds: it does not count
            tried += str(cert.limited_by) != "origin"
            count = int(cert.inside.sum())
            if best is None or count > best["count"]:
                best = dict(rec, cert=cert, count=count, grid_count=rec["count"])
        return best, made

    @staticmethod
    def _proof_key(V):
        """What a proof of ``V`` is a function of: its polynomial and scaling (records of
        one gain share the grid and the closed loop)."""
        p = V.poly
        return (p.exps.tobytes(), p.coefs.tobytes(), p.exps.shape, V.scale.tobytes())

    def _verify_all(self, system, loop, grid, results, sdp_found):
        """Verified mode over the records of every degree and the start, keeping the
        promises of the class docstring for the proved sets: never smaller than the
        starting quadratic's, nor than a lower degree's.

        For each degree d of :meth:`_degrees`, from ``degree`` down, :meth:`_verify` on
        the records of the programs of degree <= d (those the run at degree d has),
        ranked as that run ranks them (the grid-mode choice first, then by grid count),
        to beat the best proof so far; then the start: with the ``quadratic_sdp`` start
        the proofs ``quadratic_sdp`` makes in verified mode on its own candidates,
        otherwise the starting V's. A record skipped for the best proof so far has a
        grid count no larger (so it could not prove more): the proved count is the
        largest of what the run at each degree and the start's ``quadratic_sdp`` would
        prove alone. At the top degree the proofs are exactly the run's without these
        additions, and a record is proved at most once: at most ``VERIFY_CANDIDATES``
        proofs per degree and the start's. Returns the proved record and the number of
        proofs made."""
        records = [r for res in results for r in res["pool"]]
        best, proofs, proved = None, 0, {}
        for d in reversed(self._degrees()):
            ranked = sorted((r for r in records if r["degree_of_best"] <= d), key=lambda r: -r["count"])
            best, made = self._verify(system, loop, grid, ranked, best, proved)
            proofs += made
        if sdp_found is None:  # the starting V (each pool opens with it)
            best, made = self._verify(system, loop, grid, [results[0]["pool"][0]], best, proved)
            return dict(best, proved_candidate="sos"), proofs + made
        beat = (None, best["cert"], None, None)
        start, made = self._start_estimator()._verified_choice(system, loop, grid, sdp_found, beat)
        if start is beat:
            return dict(best, proved_candidate="sos"), proofs + made
        P, cert, key, grid_count = start
        V = quadratic_form(P)
        V.degree = 2
        return dict(
            V=V,
            cert=cert,
            count=int(cert.inside.sum()),
            grid_count=grid_count,
            sos_level=float("nan"),
            sos_level_over_cap=float("nan"),
            iteration=0,
            degree_of_best=self._degrees()[0],
            proved_candidate=key if key in ("lqr", "strict") else "sdp",
        ), proofs + made

    # -- estimation ------------------------------------------------------------------
    def _estimate(self, system, loop, grid):
        # the verified mode searches as the grid mode does: one search per gain between them
        key = ModeHandoff.key(self, system, loop.K, grid)
        found = _SEARCHES.get(key, self.certifier)
        if found is None:
            found = self._search(system, loop, grid)
            _SEARCHES.put(key, self.certifier, found)
        results, start, sdp_found = found
        best = max(results, key=lambda res: res["count"])
        extra = {}
        if self.certifier == "verified":
            proved, proofs = self._verify_all(system, loop, grid, results, sdp_found)
            best = dict(
                best,
                **{
                    k: proved[k]
                    for k in proved
                    if k not in best
                    or k in ("cert", "V", "count", "sos_level", "sos_level_over_cap", "iteration", "degree_of_best")
                },
            )
            cert = proved["cert"]
            # grid points below the proved level that are not in the origin's component
            below = int(np.count_nonzero(cert.values < cert.level))
            extra = dict(
                proofs=proofs,
                grid_count=proved["grid_count"],
                proved_component=int(proved["count"]),
                other_components=below - int(proved["count"]),
            )
        cert = best["cert"]
        skip = ("cert", "V", "count", "status", "message", "pool", "grid_count")
        diagnostics = {k: v for k, v in best.items() if k not in skip}
        diagnostics.update(cert.diagnostics(), start=start, **extra)
        return self.make_estimate(
            system,
            loop.K,
            grid,
            inside=cert.inside,
            level=float(cert.level),
            lyapunov=best["V"],
            membership=cert.membership,
            status=best["status"],
            message=best["message"],
            diagnostics=diagnostics,
        )

    def _search(self, system, loop, grid):
        """The certified records of every decrease condition tried, the start's name and
        the ``quadratic_sdp`` search of the start (None for the LQR start)."""
        modes = {"continuous": (False,), "discrete": (True,), "best": (False, True)}[self.decrease]
        P, start, sdp_found = self._initial_P(system, loop, grid)
        results, errors = [], []
        for discrete in modes:
            try:
                results.append(self._run(system, loop, grid, P, discrete))
            except EstimationError as exc:
                errors.append(f"{'discrete' if discrete else 'continuous'}: {exc}")
        if not results:
            raise EstimationError("sos: " + "; ".join(errors))
        return results, start, sdp_found

    def _degrees(self):
        """Degrees of V solved in turn: 2, 4, ..., degree with the continuation."""
        d = int(self.degree)
        return tuple(range(2, d + 1, 2)) if self.continuation else (d,)

    def _run(self, system, loop, grid, P, discrete):
        """The alternation at each degree of :meth:`_degrees`, each started from the
        best certified V so far; the best certified iterate over all of them."""
        best, statuses, messages, errors = None, [], [], []
        models, t_model, chains, it_done = {}, 0.0, [], 0
        pool = []  # every certified record (the verified mode may prove a runner-up)
        for degree in self._degrees():
            st = self._structure(system, discrete, degree)
            t0 = time.perf_counter()
            gd = _GainData(st, system, loop.K, int(self.taylor_order), models)
            t_model += time.perf_counter() - t0
            coefs = _quadratic_coefs(st, system, P) if best is None else best["V"].poly.coefficients(st.vbasis)
            try:
                best, it_done = self._chain(system, loop, grid, st, gd, coefs, best, statuses, messages, pool)
            except EstimationError as exc:
                if len(self._degrees()) == 1:
                    raise
                errors.append(f"degree {degree}: {exc}")
                continue
            chains.append(f"{degree}:{best['count']}")
        if best is None:
            raise EstimationError("; ".join(errors))
        best = dict(best)
        best.update(
            decrease="discrete" if discrete else "continuous",
            iterations_run=it_done,
            model_time=t_model,
            gram_size=max(len(b) for bs in st.main_blocks.values() for b in bs),
            symmetric=st.symmetric,
            program_degree=st.D,
            model_degree=st.dd - st.degree + 1,
            model_exact=bool(system.polynomial),
            continuation=bool(self.continuation),
            best_so_far=" ".join(chains),
            pool=pool,
            status=Status.INACCURATE if Status.INACCURATE in statuses else Status.OK,
            message="; ".join(dict.fromkeys(messages + errors)),
        )
        return best

    def _chain(self, system, loop, grid, st, gd, coefs, start, statuses, messages, pool):
        """V-multiplier alternation at the degree of ``st`` from V = ``coefs``.

        ``start``: the certified record of that V (the previous degree's best), or None
        (the quadratic start). Returns the best certified record and the last iteration.
        """
        # the level is capped at V's minimum on the domain boundary (containment)
        bnd = grid.points[grid.boundary] / system.scale
        best = start
        it_done = 0
        for it in range(int(self.iterations) + 1):
            cap = float(Poly.from_coefs(st.vbasis, coefs)(bnd).min())
            try:
                rho, lams, status, message = self._level(st, gd, coefs, cap)
            except _NoLevel as exc:
                if it == 0 and start is None:
                    # The SOS conditions prove nothing for the starting V (typically a
                    # decrease that is only semidefinite near the origin): report the
                    # starting V's own certificate on the true closed loop.
                    cert, V = self._certify(system, loop, grid, st, coefs)
                    best = dict(
                        count=int(cert.inside.sum()),
                        cert=cert,
                        V=V,
                        sos_level=float("nan"),
                        sos_level_over_cap=float("nan"),
                        iteration=0,
                        degree_of_best=st.degree,
                        status=Status.OK,
                        message="",
                    )
                    pool.append(best)
                    messages.append(f"{exc}; reported the starting V's certificate")
                    statuses.append(Status.OK)
                else:
                    messages.append(f"degree {st.degree} iteration {it}: {exc}")
                break
            except EstimationError as exc:
                if it == 0 and start is None:
                    raise
                messages.append(f"degree {st.degree} iteration {it}: {exc}")
                break
            statuses.append(status)
            messages.append(message)
            if it > 0 or start is None:  # the previous degree's best is certified already
                cert, V = self._certify(system, loop, grid, st, coefs)
                count = int(cert.inside.sum())
                rec = dict(
                    count=count,
                    cert=cert,
                    V=V,
                    sos_level=rho,
                    sos_level_over_cap=rho / cap,
                    iteration=it,
                    degree_of_best=st.degree,
                    status=status,
                    message=message,
                )
                pool.append(rec)
                if best is None or count > best["count"]:
                    best = rec
            it_done = it
            if it == int(self.iterations):
                break
            try:
                new, status, message = self._vstep(st, gd, lams)
            except EstimationError as exc:
                messages.append(f"degree {st.degree} V step {it}: {exc}")
                break
            statuses.append(status)
            coefs = new
        return best, it_done


#: The searches of this process, handed between the grid and verified modes.
_SEARCHES = ModeHandoff()


def _quadratic_coefs(st, system, P):
    """Coefficients on ``st.vbasis`` of the quadratic V = x^T P x in scaled coordinates."""
    S = np.diag(system.scale)
    Py = S @ P @ S
    quad = {tuple(e): 0.0 for e in st.vbasis.tolist()}
    for i in range(st.n):
        for j in range(st.n):
            e = [0] * st.n
            e[i] += 1
            e[j] += 1
            quad[tuple(e)] += Py[i, j]
    return np.array([quad[tuple(e)] for e in st.vbasis.tolist()])


class _PolyLyapunov:
    """V(x) = p(x / scale) for states (..., n); also its gradient, and the rigorous
    enclosures over boxes the ``verified`` certifier needs (:mod:`roacompare.certify`).
    ``convex`` is True only for a positive definite quadratic form (see
    :func:`roacompare.certify.declares_convex`).

    Enclosures, over boxes ``[lo, hi]`` (M, n) of states, in interval arithmetic
    (:mod:`roacompare.interval`, outward rounding): Y = [lo, hi] / scale, then the
    polynomials in y (:meth:`Poly.enclose`) and the chain rule ``dV/dx_i = dp/dy_i /
    s_i``, ``d2V/dx_i dx_j = d2p/dy_i dy_j / s_i / s_j`` (each division rounded
    outward). The function proved about is the real p(x / s) with the float coefficients
    and scales as given.

    * :meth:`gradient_enclose`, :meth:`hessian_enclose`: the derivative polynomials on Y
      (the gradient also in the centred form ``g(y_c) + H(Y) (Y - y_c)``, intersected);
    * :meth:`enclose`: the intersection of the natural extension, the centred form
      ``p(y_c) + grad p(Y) . (Y - y_c)`` and the second-order form ``p(y_c) + grad
      p(y_c) . (Y - y_c) + 1/2 (Y - y_c)^T H(Y) (Y - y_c)`` (mean-value and Taylor
      theorems on the convex box); boxes wider than ``REFINE`` (in y) along some axis
      (the faces of the domain, for the containment bound) get a branch and bound on the
      lower bound, to a relative gap of ``REFINE_GAP``.
    """

    #: Boxes at most this wide (scaled units) get the natural extension only.
    NARROW = 1e-9
    #: Boxes wider than this (scaled units) get the lower-bound branch and bound.
    REFINE = 0.125
    #: Relative gap of that branch and bound (of the minimum's size, plus 1e-12).
    REFINE_GAP = 1e-5
    #: Most boxes (pieces) it evaluates per call.
    REFINE_BUDGET = 200_000

    def __init__(self, p: Poly, scale):
        self.poly = p
        self.scale = np.array(scale, float)
        self._grad = p.grad()
        n = p.nvars
        self._pairs = [(i, j) for i in range(n) for j in range(i, n)]
        hess = [self._grad[i].diff(j) for i, j in self._pairs]
        self._enc_v = PolyEnclosure([p])
        self._enc_g = PolyEnclosure([p] + self._grad)
        self._enc_h = PolyEnclosure([p] + self._grad + hess)
        self.convex = self._convex_quadratic()

    def _convex_quadratic(self) -> bool:
        """A quadratic form y^T H y / 2 with H positive definite is convex (the verified
        certifier then reports all of {V < c}); any other p is not declared convex."""
        p = self.poly
        if p.exps.shape[0] == 0 or np.any(p.exps.sum(axis=1) != 2):
            return False
        n = p.nvars
        H = np.zeros((n, n))
        for e, c in zip(p.exps, p.coefs):
            i = np.flatnonzero(e)
            if len(i) == 1:
                H[i[0], i[0]] += 2.0 * c
            else:
                H[i[0], i[1]] += c
                H[i[1], i[0]] += c
        return is_positive_definite(H)

    def __call__(self, x):
        return self.poly(np.asarray(x, float) / self.scale)

    def gradient(self, x):
        y = np.asarray(x, float) / self.scale
        return np.stack([g(y) for g in self._grad], axis=-1) / self.scale

    @property
    def degree(self) -> int:
        return self.poly.degree

    # -- rigorous enclosures over boxes (the verified certifier's hooks) ----------------
    def _y(self, lo, hi):
        return Interval(np.asarray(lo, float), np.asarray(hi, float)) / self.scale

    def _parts(self, Y, hessian=True):
        """p, grad p (Interval (M, n)) and, with ``hessian``, the Hessian of p (Interval
        (M, n, n), symmetric) over Y, from one evaluation of the shared monomials."""
        n = self.poly.nvars
        enc = self._enc_h if hessian else self._enc_g
        parts = enc.enclose(Y)
        val = parts[0]
        G = Interval(np.stack([q.lo for q in parts[1 : n + 1]], -1), np.stack([q.hi for q in parts[1 : n + 1]], -1))
        if not hessian:
            return val, G, None
        lead = Y.shape[:-1]
        lo, hi = np.empty(lead + (n, n)), np.empty(lead + (n, n))
        for q, (i, j) in zip(parts[n + 1 :], self._pairs):
            lo[..., i, j] = lo[..., j, i] = q.lo
            hi[..., i, j] = hi[..., j, i] = q.hi
        return val, G, Interval(lo, hi)

    @staticmethod
    def _mid(Y):
        return Interval(np.clip(0.5 * (Y.lo + Y.hi), Y.lo, Y.hi))

    def _y_enclose(self, Y):
        """Bounds (lo, hi) of p over Y: the intersection of three forms (class docstring),
        and an upper bound of p at the centre."""
        n = self.poly.nvars
        yc = self._mid(Y)
        dy = Y - yc
        pc, gc, _ = self._parts(yc, hessian=False)
        naive, G, H = self._parts(Y)
        first = pc
        second = pc
        quad = None
        for i in range(n):
            first = first + G[..., i] * dy[..., i]
            second = second + gc[..., i] * dy[..., i]
            for j in range(i, n):
                term = H[..., i, i] * (dy[..., i] ** 2) * 0.5 if i == j else H[..., i, j] * (dy[..., i] * dy[..., j])
                quad = term if quad is None else quad + term
        second = second + quad
        lo = np.maximum(np.maximum(naive.lo, first.lo), second.lo)
        hi = np.minimum(np.minimum(naive.hi, first.hi), second.hi)
        return lo, hi, pc.hi

    def enclose(self, lo, hi):
        """Rigorous ``(vlo, vhi)`` (M,) of V over boxes ``[lo, hi]`` (M, n).

        Boxes narrower than ``NARROW`` (scaled units) along every axis, points among
        them (the certifier's centres and their images), get the natural extension
        alone: there it is as tight as the forms, at a fraction of their cost."""
        return self._enclose(lo, hi, True)

    def enclose_upper(self, lo, hi):
        """The upper bounds of :meth:`enclose` alone, the same values, without the branch
        and bound that tightens the lower bounds of wide boxes (the certifier's component
        test asks for upper bounds only)."""
        return self._enclose(lo, hi, False)[1]

    def _enclose(self, lo, hi, lower):
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        Y = self._y(lo, hi)
        narrow = np.all(Y.hi - Y.lo <= self.NARROW, axis=-1)
        if narrow.all():
            v = self._enc_v.enclose(Y)[0]
            return v.lo, v.hi
        if narrow.any():
            vlo, vhi = np.empty(narrow.shape), np.empty(narrow.shape)
            v = self._enc_v.enclose(Interval(Y.lo[narrow], Y.hi[narrow]))[0]
            vlo[narrow], vhi[narrow] = v.lo, v.hi
            wide = ~narrow
            wlo, whi = self._enclose(lo[wide], hi[wide], lower)
            vlo[wide], vhi[wide] = wlo, whi
            return vlo, vhi
        vlo, vhi, _ = self._y_enclose(Y)
        big = np.flatnonzero(np.any(Y.hi - Y.lo > self.REFINE, axis=-1)) if lower else ()
        if len(big):
            vlo = vlo.copy()
            vlo[big] = self._refined_min(Y.lo[big], Y.hi[big])
        return vlo, vhi

    def _refined_min(self, ylo, yhi):
        """Rigorous lower bounds of p over wide boxes (scaled coordinates) by branch and
        bound: halve the widest axis of every piece whose lower bound is not within the
        gap of the best value found at a centre; pieces above that value are dropped
        (they cannot hold the minimum)."""
        owner = np.arange(len(ylo))
        best = np.full(len(ylo), np.inf)  # upper bounds of the minimum (values at centres)
        done = np.full(len(ylo), np.inf)  # lower bounds of finished pieces
        lo, hi = ylo, yhi
        spent = 0
        while len(lo):
            plo, _, cval = self._y_enclose(Interval(lo, hi))
            spent += len(lo)
            np.minimum.at(best, owner, cval)
            gap = self.REFINE_GAP * np.abs(best[owner]) + 1e-12
            alive = plo < best[owner] - gap  # the minimum may lie here and is not bounded well enough
            settled = ~alive & (plo <= best[owner])  # within the gap: a final bound
            np.minimum.at(done, owner[settled], plo[settled])
            if spent + 2 * alive.sum() > self.REFINE_BUDGET or not alive.any():
                np.minimum.at(done, owner[alive], plo[alive])
                break
            lo, hi = bisect_widest(lo[alive], hi[alive])
            owner = np.concatenate([owner[alive], owner[alive]])
        return done

    def gradient_enclose(self, lo, hi):
        """Rigorous bounds (M, n) of grad V over boxes ``[lo, hi]`` (M, n)."""
        Y = self._y(lo, hi)
        _, G, H = self._parts(Y)
        yc = self._mid(Y)
        Gc = self._parts(yc, hessian=False)[1] + mat_vec(H, Y - yc)
        G = Interval(np.maximum(G.lo, Gc.lo), np.minimum(G.hi, Gc.hi)) / self.scale
        return G.lo, G.hi

    def hessian_enclose(self, lo, hi):
        """Rigorous bounds (M, n, n) of the Hessian of V over boxes ``[lo, hi]`` (M, n)."""
        H = self._parts(self._y(lo, hi))[2] / self.scale / self.scale[:, None]
        return H.lo, H.hi


class _GridTerms:
    """The monomial values on one grid's points, kept per exponent set: every iterate of
    the alternation (and every degree) evaluates V on the whole grid, and the iterates
    share their monomials. Values are bit for bit those of ``Poly.__call__``."""

    _KEEP = 3  # exponent sets kept: one basis per degree of the continuation (2, 4, 6)

    def __init__(self, grid):
        self.points = grid.points
        self.y = None
        self.terms = {}

    @classmethod
    def of(cls, owner, grid):
        cached = getattr(owner, "_grid_terms", None)
        if cached is None or cached.points is not grid.points:
            cached = cls(grid)
            owner._grid_terms = cached
        return cached

    def bind(self, V: _PolyLyapunov):
        """V as a callable that answers from the kept monomials on the grid's points."""

        def call(x):
            if x is not self.points or V.poly.exps.shape[0] == 0:
                return V(x)
            key = V.poly.exps.tobytes()
            if key not in self.terms:
                if self.y is None:
                    self.y = np.asarray(self.points, float) / V.scale
                if len(self.terms) >= self._KEEP:
                    self.terms.pop(next(iter(self.terms)))
                self.terms[key] = V.poly.terms(self.y)
            return self.terms[key] @ V.poly.coefs

        return call


def polynomial_level(f, V, *, multiplier_degree: int = 2, solver: str = "CLARABEL"):
    """Largest rho with dV/dt < 0 on ``{V < rho} \\ {0}`` for a polynomial vector field,
    by the single SOS program the estimator uses per region (no saturation, no cap):
    maximize rho s.t. ``(y'y)^d (V - rho) + lambda(y) grad V . f`` SOS, lambda free.

    The formulation of Drake's ``RegionOfAttraction`` for a fixed V; the benchmark
    script runs both on the same problem.

    Parameters
    ----------
    f : list of Poly
        The vector field, n polynomials in n variables.
    V : Poly
        Lyapunov candidate (no constant or linear terms).

    Returns
    -------
    rho : float
    """
    import cvxpy as cp

    n = V.nvars
    vdot = sum((V.diff(i) * f[i] for i in range(n)), Poly.constant(0.0, n))
    dd = vdot.degree
    dl = multiplier_degree + ((dd + multiplier_degree) % 2)
    D = max(dd + dl, V.degree + 2)
    D += (D - V.degree) % 2
    d = (D - V.degree) // 2
    target = monomials(n, 0, D)
    index = MonomialIndex(target)
    y = Poly.variables(n)
    xxd = sum((yi * yi for yi in y), Poly.constant(0.0, n)) ** d
    lam_basis = monomials(n, 0, D - dd)
    z = monomials(n, 1, D // 2)
    rho = cp.Variable()
    lam = cp.Variable(len(lam_basis))
    G = cp.Variable((len(z), len(z)), PSD=True)
    lhs = (xxd * V).coefficients(target) - rho * xxd.coefficients(target) + product_map(vdot, lam_basis, index) @ lam
    prob = cp.Problem(cp.Maximize(rho), [lhs == gram_map(z, index) @ cp.vec(G, order="F")])
    solve_status(prob, solver, None)
    return float(rho.value)
