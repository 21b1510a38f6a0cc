"""Small multivariate polynomial algebra for the SOS and SDP estimators.

Two jobs, one class:

* exact polynomial arithmetic (products, powers, derivatives, substitution, evaluation
  on batches of states) for building SOS programs;
* truncated Taylor arithmetic ("jets"): a :class:`Poly` with a truncation ``order``
  drops every term above that total degree, and implements ``sin``, ``cos``, ``exp``,
  ``tan``, ``arctan`` and division by power series. A system's vectorized right-hand
  side ``f(x, u)`` evaluated on a numpy object array of such polynomials (numpy calls
  ``element.sin()`` for ``np.sin`` on object arrays) returns its Taylor polynomial at
  the origin, exactly to the stated order, with no symbolic package.

It also builds the linear maps of the Gram-matrix formulation (coefficients of
``z^T G z``, of ``q * lambda`` and of ``g * z^T S z`` on a fixed monomial list).

This module knows nothing of systems, gains or estimators.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
import scipy.sparse as sp

from roacompare.plugin import Interval

__all__ = [
    "Poly",
    "PolyEnclosure",
    "monomials",
    "MonomialIndex",
    "gram_map",
    "product_map",
    "product_gram_map",
    "box_moments",
]


def _combine(exps: np.ndarray, coefs: np.ndarray):
    """Sum coefficients of equal exponents; drop exact zeros; rows in lexicographic order."""
    if exps.shape[0] == 0:
        return exps, coefs
    uniq, inv = np.unique(exps, axis=0, return_inverse=True)
    c = np.bincount(inv.ravel(), weights=coefs, minlength=uniq.shape[0])
    keep = c != 0.0
    return uniq[keep], c[keep]


def _min_order(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return min(a, b)


class Poly:
    """A real polynomial in ``nvars`` variables, optionally truncated at total degree ``order``.

    Parameters
    ----------
    exps : int array (k, nvars)
        Exponents of the terms.
    coefs : float array (k,)
        Coefficients.
    order : int or None
        Truncation order: terms of higher total degree are dropped after every
        operation (Taylor arithmetic). None: exact arithmetic.
    """

    __slots__ = ("exps", "coefs", "nvars", "order")

    def __init__(self, exps, coefs, order: int | None = None, *, nvars: int | None = None):
        exps = np.asarray(exps, dtype=np.int64)
        coefs = np.asarray(coefs, dtype=float)
        if exps.ndim != 2:
            if nvars is None:
                raise ValueError("exps must be (k, nvars)")
            exps = exps.reshape(-1, nvars)
        if coefs.shape != (exps.shape[0],):
            raise ValueError(f"coefs {coefs.shape} do not match exps {exps.shape}")
        if order is not None and exps.shape[0]:
            keep = exps.sum(axis=1) <= order
            exps, coefs = exps[keep], coefs[keep]
        self.exps, self.coefs = _combine(exps, coefs)
        self.nvars = int(exps.shape[1])
        self.order = order

    # -- constructors -----------------------------------------------------------
    @classmethod
    def constant(cls, c: float, nvars: int, order: int | None = None) -> Poly:
        return cls(np.zeros((1, nvars), np.int64), [float(c)], order)

    @classmethod
    def variables(cls, nvars: int, order: int | None = None) -> list[Poly]:
        eye = np.eye(nvars, dtype=np.int64)
        return [cls(eye[i : i + 1], [1.0], order) for i in range(nvars)]

    @classmethod
    def from_coefs(cls, basis: np.ndarray, coefs, order: int | None = None) -> Poly:
        """The polynomial ``sum_j coefs[j] x^basis[j]``."""
        return cls(np.asarray(basis), np.asarray(coefs, float), order)

    def _like(self, exps, coefs, order=None) -> Poly:
        return Poly(exps, coefs, order, nvars=self.nvars)

    def _lift(self, other) -> Poly:
        if isinstance(other, Poly):
            if other.nvars != self.nvars:
                raise ValueError(f"polynomials in {self.nvars} and {other.nvars} variables")
            return other
        if isinstance(other, numbers.Real) or (isinstance(other, np.ndarray) and other.ndim == 0):
            return Poly.constant(float(other), self.nvars, self.order)
        return NotImplemented

    # -- inspection -------------------------------------------------------------
    @property
    def degree(self) -> int:
        """Total degree (-1 for the zero polynomial)."""
        return int(self.exps.sum(axis=1).max()) if self.exps.shape[0] else -1

    @property
    def min_degree(self) -> int:
        """Lowest total degree of a nonzero term (-1 for the zero polynomial)."""
        return int(self.exps.sum(axis=1).min()) if self.exps.shape[0] else -1

    @property
    def constant_term(self) -> float:
        hit = np.flatnonzero(~self.exps.any(axis=1))
        return float(self.coefs[hit[0]]) if hit.size else 0.0

    def coefficients(self, basis: np.ndarray) -> np.ndarray:
        """Coefficients on the monomial list ``basis`` (k, nvars); raises if a term is missing."""
        idx = MonomialIndex(basis)
        rows = idx.find(self.exps)
        if np.any(rows < 0):
            missing = self.exps[rows < 0][:3].tolist()
            raise ValueError(f"polynomial has terms outside the basis, e.g. {missing}")
        out = np.zeros(len(basis))
        out[rows] = self.coefs
        return out

    def truncate(self, order: int | None) -> Poly:
        return self._like(self.exps, self.coefs, order)

    def exact(self) -> Poly:
        """The same polynomial with truncation switched off."""
        return self._like(self.exps, self.coefs, None)

    def max_abs_coef(self) -> float:
        return float(np.abs(self.coefs).max()) if self.coefs.size else 0.0

    def __repr__(self) -> str:
        terms = [f"{c:+.6g}*x^{tuple(e)}" for e, c in zip(self.exps.tolist(), self.coefs)]
        return f"Poly({' '.join(terms) or '0'}, order={self.order})"

    # -- arithmetic -------------------------------------------------------------
    def __add__(self, other):
        other = self._lift(other)
        if other is NotImplemented:
            return other
        return self._like(
            np.vstack([self.exps, other.exps]),
            np.concatenate([self.coefs, other.coefs]),
            _min_order(self.order, other.order),
        )

    __radd__ = __add__

    def __neg__(self):
        return self._like(self.exps, -self.coefs, self.order)

    def __pos__(self):
        return self

    def __sub__(self, other):
        other = self._lift(other)
        if other is NotImplemented:
            return other
        return self + (-other)

    def __rsub__(self, other):
        other = self._lift(other)
        if other is NotImplemented:
            return other
        return other + (-self)

    def __mul__(self, other):
        other = self._lift(other)
        if other is NotImplemented:
            return other
        order = _min_order(self.order, other.order)
        if self.exps.shape[0] == 0 or other.exps.shape[0] == 0:
            return self._like(np.zeros((0, self.nvars), np.int64), np.zeros(0), order)
        e = (self.exps[:, None, :] + other.exps[None, :, :]).reshape(-1, self.nvars)
        c = np.outer(self.coefs, other.coefs).ravel()
        if order is not None:
            keep = e.sum(axis=1) <= order
            e, c = e[keep], c[keep]
        return self._like(e, c, order)

    __rmul__ = __mul__

    def __pow__(self, k):
        if not (isinstance(k, numbers.Integral) and k >= 0):
            if isinstance(k, numbers.Real) and float(k).is_integer() and k >= 0:
                k = int(k)
            else:
                raise ValueError(f"only non-negative integer powers of a polynomial, got {k!r}")
        result = Poly.constant(1.0, self.nvars, self.order)
        base = self
        while k:
            if k & 1:
                result = result * base
            k >>= 1
            if k:
                base = base * base
        return result

    def __truediv__(self, other):
        if isinstance(other, Poly):
            return self * other.reciprocal()
        if isinstance(other, numbers.Real) or (isinstance(other, np.ndarray) and other.ndim == 0):
            return self._like(self.exps, self.coefs / float(other), self.order)
        return NotImplemented

    def __rtruediv__(self, other):
        other = self._lift(other)
        if other is NotImplemented:
            return other
        return other * self.reciprocal()

    # -- power series (Taylor arithmetic) ----------------------------------------
    def _split(self, what: str):
        a0 = self.constant_term
        h = self - a0
        if h.exps.shape[0] and self.order is None:
            raise ValueError(f"{what} of a non-constant polynomial needs a truncation order")
        return a0, h

    def _series(self, h: Poly, coefs) -> Poly:
        """sum_k coefs[k] h^k for a polynomial h without constant term, up to the order."""
        out = Poly.constant(coefs[0], self.nvars, self.order)
        if h.exps.shape[0] == 0:
            return out
        hk = Poly.constant(1.0, self.nvars, self.order)
        for k in range(1, len(coefs)):
            hk = hk * h
            if hk.exps.shape[0] == 0:
                break
            if coefs[k] != 0.0:
                out = out + coefs[k] * hk
        return out

    def _nterms(self) -> int:
        return (self.order if self.order is not None else 0) + 1

    def reciprocal(self) -> Poly:
        a0, h = self._split("1/p")
        if a0 == 0.0:
            raise ZeroDivisionError("reciprocal of a polynomial without constant term")
        # 1/(a0 + h) = (1/a0) sum_k (-h/a0)^k
        return self._series(h, [(1.0 / a0) * (-1.0 / a0) ** k for k in range(self._nterms())])

    def sin(self) -> Poly:
        a0, h = self._split("sin")
        s, c = math.sin(a0), math.cos(a0)
        # derivatives of sin at a0 cycle through s, c, -s, -c
        cyc = (s, c, -s, -c)
        return self._series(h, [cyc[k % 4] / math.factorial(k) for k in range(self._nterms())])

    def cos(self) -> Poly:
        a0, h = self._split("cos")
        s, c = math.sin(a0), math.cos(a0)
        cyc = (c, -s, -c, s)
        return self._series(h, [cyc[k % 4] / math.factorial(k) for k in range(self._nterms())])

    def exp(self) -> Poly:
        a0, h = self._split("exp")
        e = math.exp(a0)
        return self._series(h, [e / math.factorial(k) for k in range(self._nterms())])

    def tan(self) -> Poly:
        return self.sin() * self.cos().reciprocal()

    def arctan(self) -> Poly:
        a0, h = self._split("arctan")
        # arctan(a) - arctan(a0) = arctan(h / (1 + a0 a)); the argument has no constant term.
        z = h * (1.0 + a0 * self).reciprocal() if a0 != 0.0 else h
        coefs = [0.0] + [((-1.0) ** ((k - 1) // 2) / k if k % 2 else 0.0) for k in range(1, self._nterms())]
        return self._series(z, coefs) + math.atan(a0)

    # -- calculus and composition ----------------------------------------------
    def diff(self, i: int) -> Poly:
        e = self.exps.copy()
        c = self.coefs * e[:, i]
        e[:, i] = np.maximum(e[:, i] - 1, 0)
        return self._like(e, c, self.order)

    def grad(self) -> list[Poly]:
        return [self.diff(i) for i in range(self.nvars)]

    def substitute(self, polys) -> Poly:
        """``p(q_1, ..., q_nvars)`` for polynomials ``q_i`` (all in the same variables)."""
        polys = list(polys)
        if len(polys) != self.nvars:
            raise ValueError(f"need {self.nvars} polynomials, got {len(polys)}")
        nv = polys[0].nvars
        order = None
        for q in polys:
            order = _min_order(order, q.order)
        maxe = self.exps.max(axis=0) if self.exps.shape[0] else np.zeros(self.nvars, int)
        powers = []
        for i, q in enumerate(polys):
            pw = [Poly.constant(1.0, nv, order)]
            for _ in range(int(maxe[i])):
                pw.append(pw[-1] * q)
            powers.append(pw)
        out = Poly.constant(0.0, nv, order)
        for e, c in zip(self.exps, self.coefs):
            term = Poly.constant(c, nv, order)
            for i, k in enumerate(e):
                if k:
                    term = term * powers[i][k]
            out = out + term
        return out

    def __call__(self, x) -> np.ndarray:
        """Evaluate at states ``x`` (..., nvars); returns (...,)."""
        x = np.asarray(x, dtype=float)
        lead = x.shape[:-1]
        if self.exps.shape[0] == 0:
            return np.zeros(lead)
        return (self.terms(x.reshape(-1, self.nvars)) @ self.coefs).reshape(lead)

    def enclose(self, Y):
        """Rigorous enclosure of the polynomial over interval states ``Y``
        (:class:`roacompare.interval.Interval` (..., nvars)): an Interval (...,). See
        :class:`PolyEnclosure` (which encloses several polynomials at once)."""
        return PolyEnclosure([self]).enclose(Y)[0]

    def terms(self, x) -> np.ndarray:
        """Values ``(M, k)`` of the k monomials ``x^exps`` at states ``x`` (M, nvars): the
        polynomial is ``terms(x) @ coefs``, so a caller evaluating many polynomials with
        the same exponents at the same states can keep this matrix."""
        x2 = np.asarray(x, dtype=float).reshape(-1, self.nvars)
        maxe = int(self.exps.max()) if self.exps.size else 0
        terms = np.ones((x2.shape[0], self.exps.shape[0]))
        for i in range(self.nvars):
            pw = x2[:, i : i + 1] ** np.arange(maxe + 1)
            terms *= pw[:, self.exps[:, i]]
        return terms


_TINY = np.finfo(float).tiny
_U = 2.0**-53


def _mm(a, b):
    """``a @ b`` for a tall (M, K) and a small (K, P): numpy's plain loop, several times
    faster than BLAS on these shapes."""
    return np.einsum("mk,kp->mp", a, b, optimize=False)


class PolyEnclosure:
    """Rigorous enclosures of several polynomials (same variables) over interval boxes,
    sharing the monomial values.

    The natural interval extension in plain float arithmetic, widened once with an a
    priori error bound (u = 2^-53):

    * each monomial ``y^e`` over the box: the exact ranges of the powers ``Y_i^e``
      (monotone for odd e, through 0 for even e) and of their product (min and max of
      the endpoint products), by repeated multiplication: at most ``deg`` roundings, so
      every computed endpoint lies within ``1.01 deg u mag`` of the exact one, ``mag``
      the product of the factors' magnitudes (plus the smallest normal number, for
      underflow);
    * each polynomial ``sum_j c_j m_j``: ``lo = m_lo @ c+ + m_hi @ c-`` and ``hi``
      likewise (a matrix product), widened by ``1.01 (K + 2) u |m| @ |c|`` (the error
      bound of a K-term dot product in any summation order) plus the monomials' own
      errors ``@ |c|``, then one ulp outward.

    A monomial with a factor that is exactly the point 0 is exactly 0 with no error, so
    a polynomial without constant term is exactly 0 at the point 0 (the verified
    certifier checks ``grad V(0) = 0`` exactly). The coefficients are exact: they define
    the polynomials.
    """

    def __init__(self, polys):
        polys = list(polys)
        self.nvars = polys[0].nvars
        exps = [p.exps for p in polys if p.exps.shape[0]]
        self.exps = np.unique(np.vstack(exps), axis=0) if exps else np.zeros((0, self.nvars), np.int64)
        K = self.exps.shape[0]
        C = np.zeros((K, len(polys)))
        if K:
            index = MonomialIndex(self.exps)
            for j, p in enumerate(polys):
                if p.exps.shape[0]:
                    C[index.find(p.exps), j] = p.coefs
        self.C = C
        self.Cpos, self.Cneg, self.Cabs = np.maximum(C, 0.0), np.minimum(C, 0.0), np.abs(C)
        self.degree = int(self.exps.sum(axis=1).max()) if K else 0

    def _monomials(self, ylo, yhi):
        """Computed endpoints (M, K) of the monomials' ranges and their error bounds."""
        M, K = ylo.shape[0], self.exps.shape[0]
        point = np.array_equal(ylo, yhi)
        tlo = np.ones((M, K))
        thi = tlo if point else np.ones((M, K))
        exact0 = None
        for i in range(self.nvars):
            col = self.exps[:, i]
            emax = int(col.max())
            if emax == 0:
                continue
            a, b = ylo[:, i], yhi[:, i]
            zero = (a == 0) & (b == 0)
            if zero.any():
                z = (col > 0)[None, :] & zero[:, None]
                exact0 = z if exact0 is None else exact0 | z
            if point:  # a point: plain powers and products
                flo = np.ones((M, emax + 1))
                for e in range(1, emax + 1):
                    flo[:, e] = flo[:, e - 1] * a
                tlo = tlo * flo[:, col]
                thi = tlo
                continue
            amin = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(np.abs(a), np.abs(b)))
            amax = np.maximum(np.abs(a), np.abs(b))
            flo, fhi = np.ones((M, emax + 1)), np.ones((M, emax + 1))
            pa, pb, pmin, pmax = (np.ones(M) for _ in range(4))
            for e in range(1, emax + 1):
                pa, pb, pmin, pmax = pa * a, pb * b, pmin * amin, pmax * amax
                if e % 2:  # odd: monotone
                    flo[:, e], fhi[:, e] = pa, pb
                else:  # even: through 0 where the interval holds 0
                    flo[:, e], fhi[:, e] = pmin, pmax
            Flo, Fhi = flo[:, col], fhi[:, col]
            p1, p2, p3, p4 = tlo * Flo, tlo * Fhi, thi * Flo, thi * Fhi
            tlo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
            thi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
        # |computed endpoint - exact| <= 1.01 deg u mag (module notes); the computed
        # magnitude is within a factor 1 + deg u of mag, hence 1.02
        mag = np.abs(tlo) if point else np.maximum(np.abs(tlo), np.abs(thi))
        err = 1.02 * (self.degree + 1) * _U * mag + _TINY
        if exact0 is not None:
            err = np.where(exact0, 0.0, err)
            tlo = np.where(exact0, 0.0, tlo)
            thi = tlo if point else np.where(exact0, 0.0, thi)
        return tlo, thi, err

    def enclose(self, Y):
        """The polynomials over ``Y`` (Interval (..., nvars)): a list of Intervals (...,)."""
        lead = Y.shape[:-1]
        P = self.C.shape[1]
        if self.exps.shape[0] == 0:
            return [Interval(np.zeros(lead)) for _ in range(P)]
        ylo = np.asarray(Y.lo, float).reshape(-1, self.nvars)
        yhi = np.asarray(Y.hi, float).reshape(-1, self.nvars)
        with np.errstate(invalid="ignore", over="ignore", under="ignore"):
            mlo, mhi, merr = self._monomials(ylo, yhi)
            lo = _mm(mlo, self.Cpos) + _mm(mhi, self.Cneg)
            hi = _mm(mhi, self.Cpos) + _mm(mlo, self.Cneg)
            K = self.exps.shape[0]
            err = _mm(1.01 * (K + 2) * _U * np.maximum(np.abs(mlo), np.abs(mhi)) + merr, self.Cabs)
            err = err * (1.0 + 4 * _U)
            lo = np.where(err > 0, np.nextafter(lo - err, -np.inf), lo)
            hi = np.where(err > 0, np.nextafter(hi + err, np.inf), hi)
            lo = np.where(np.isnan(lo), -np.inf, lo)
            hi = np.where(np.isnan(hi), np.inf, hi)
        return [Interval(lo[:, j].reshape(lead), hi[:, j].reshape(lead)) for j in range(P)]


# ------------------------------------------------------------------------------------
# Monomial bases and the linear maps of the Gram-matrix formulation
# ------------------------------------------------------------------------------------


def monomials(nvars: int, lo: int, hi: int) -> np.ndarray:
    """All exponents with ``lo <= total degree <= hi``, graded (by degree, then lexicographic).

    Returns an int array ``(k, nvars)``.
    """
    out = []
    for d in range(max(lo, 0), hi + 1):
        out.extend(_exps_of_degree(nvars, d))
    return np.array(out, dtype=np.int64).reshape(-1, nvars)


def _exps_of_degree(nvars, d):
    if nvars == 1:
        return [(d,)]
    res = []
    for first in range(d, -1, -1):
        for rest in _exps_of_degree(nvars - 1, d - first):
            res.append((first,) + rest)
    return res


class MonomialIndex:
    """Row lookup of exponent rows in a fixed monomial list, vectorized."""

    def __init__(self, basis: np.ndarray, max_exp: int = 64):
        basis = np.asarray(basis, dtype=np.int64)
        self.basis = basis
        self.radix = max_exp
        codes = self._codes(basis)
        self.order = np.argsort(codes)
        self.sorted = codes[self.order]
        if np.any(np.diff(self.sorted) == 0):
            raise ValueError("repeated monomials in the basis")

    def _codes(self, e):
        e = np.asarray(e, dtype=np.int64)
        if e.size and e.max() >= self.radix:
            raise ValueError(f"exponent above {self.radix - 1}")
        w = self.radix ** np.arange(e.shape[1], dtype=np.int64)
        return e @ w

    def find(self, e) -> np.ndarray:
        """Row of each exponent row of ``e`` in the basis, -1 where absent."""
        codes = self._codes(e)
        pos = np.searchsorted(self.sorted, codes)
        pos = np.minimum(pos, len(self.sorted) - 1)
        hit = self.sorted[pos] == codes
        return np.where(hit, self.order[pos], -1)

    def __len__(self):
        return len(self.basis)


def _rows(index: MonomialIndex, e, what):
    rows = index.find(e)
    if np.any(rows < 0):
        raise ValueError(
            f"{what}: product has monomials outside the target basis (e.g. {np.asarray(e)[rows < 0][0].tolist()})"
        )
    return rows


def gram_map(basis: np.ndarray, target: MonomialIndex) -> sp.csr_matrix:
    """Sparse ``(len(target), k*k)`` map: ``vec(G) -> coefficients of z^T G z`` (z = x^basis)."""
    k = len(basis)
    e = (basis[:, None, :] + basis[None, :, :]).reshape(k * k, -1)
    rows = _rows(target, e, "gram_map")
    return sp.csr_matrix((np.ones(k * k), (rows, np.arange(k * k))), shape=(len(target), k * k))


def product_map(q: Poly, basis: np.ndarray, target: MonomialIndex) -> np.ndarray:
    """Dense ``(len(target), len(basis))`` map: coefficients ``c -> coefs of q * sum_j c_j x^basis_j``."""
    nb = len(basis)
    out = np.zeros((len(target), nb))
    if q.exps.shape[0] == 0:
        return out
    e = (q.exps[None, :, :] + basis[:, None, :]).reshape(-1, q.nvars)
    rows = _rows(target, e, "product_map").reshape(nb, -1)
    cols = np.repeat(np.arange(nb), q.exps.shape[0]).reshape(nb, -1)
    np.add.at(out, (rows, cols), np.broadcast_to(q.coefs, rows.shape))
    return out


def product_gram_map(g: Poly, basis: np.ndarray, target: MonomialIndex) -> np.ndarray:
    """Dense ``(len(target), k*k)`` map: ``vec(S) -> coefficients of g * z^T S z``."""
    k = len(basis)
    # product_map only indexes columns, so the repeated pair exponents (z_i z_j = z_j z_i)
    # are fine as a "basis" here.
    pair = (basis[:, None, :] + basis[None, :, :]).reshape(k * k, -1)
    return product_map(g, pair, target)


def box_moments(basis: np.ndarray, lo, hi) -> np.ndarray:
    """``int_box x^alpha dx`` for each exponent row alpha of ``basis`` (box ``[lo, hi]``)."""
    basis = np.asarray(basis, dtype=np.int64)
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    e1 = basis + 1
    return np.prod((hi**e1 - lo**e1) / e1, axis=1)
