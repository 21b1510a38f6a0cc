# Over the ~600-line guide on purpose: one concept, enclosures under one rounding argument.
# Interval, Dual and the centre-radius form share the outward-rounding steps and the
# elementary functions' range logic (periodic extrema, monotone pieces); split, those
# would be public across modules or argued twice.
"""Rigorous interval arithmetic on numpy arrays, with forward-mode derivatives.

Two array types run a system's own vectorized numpy code (``system.f(x, u)``, the
closed loop's ``step``) unchanged, through ``__array_ufunc__`` / ``__array_function__``:

:class:`Interval`
    arrays of lower and upper bounds (``lo``, ``hi``, same shape). Every operation
    returns bounds that enclose the exact real result for every real input inside the
    operands' bounds.
:class:`Dual`
    a value :class:`Interval` ``v`` (shape S) and a derivative :class:`Interval` ``d``
    (shape S + (k,)): enclosures of a function and of its k partial derivatives over a
    box (the Jacobian enclosure of a mean-value form). :meth:`Dual.variables` seeds the
    identity.

Supported: ``+ - * /``, unary minus, ``**`` with integer exponents, ``@`` with a
constant matrix on the right, ``np.sin cos tan tanh exp arctan sqrt square abs``,
``np.minimum maximum clip`` (saturation: the derivative enclosure is [0, 1] where the
clip may switch inside the box), ``np.stack broadcast_arrays broadcast_to sum where
concatenate``, indexing. Anything else raises :class:`TypeError` naming the function,
so a system using it fails loudly instead of being enclosed wrongly.

Rounding. Every rounding error of the module's arithmetic is covered by one of the
public outward steps below, each with its own argument, so that a new enclosure (here or
in an estimator) reuses an argument instead of making one up:

:func:`next_down`, :func:`next_up`
    one ulp (``np.nextafter``): ``+ - * /`` and ``sqrt`` are correctly rounded in IEEE
    754, so the real result lies within half an ulp of the computed one.
:func:`widen_down`, :func:`widen_up`
    ``REL = 2**-48`` (16 ulps) relative plus the smallest normal number (underflow): the
    transcendental functions of numpy are accurate to a few ulps (glibc: < 1 ulp; SVML
    builds: < 4 ulps), and so are integer powers.
:func:`step_down`, :func:`step_up`
    ``STEP = 2**-51`` (two ulps) relative plus ``ETA = 2**-960``: at least one ulp, for a
    correctly rounded result, in two flops and no branch (the centre-radius conversions).

Constants (Python floats, numpy arrays) are taken as exact: they define the function
being enclosed. A bound that is exactly 0 because an operand is exactly the point 0
stays exactly 0 (0 * x, 0 + 0, sin 0 are exact), so a map with ``f(0) = 0`` evaluated
on the point 0 gives exactly the point 0: the certifier checks the equilibrium that way.

Centre-radius form. A pair of float arrays ``(c, r)``, ``r >= 0``, stands for the real
intervals ``[c - r, c + r]`` (c and r exact as stored): the form of long vectorized
computations such as a network's layers (:func:`cr_matmul` is one BLAS product for the
centres and one for the radii, where an endpoint :class:`Interval` product is a rounded
sum per output; ``docs/certifier_arithmetic.md``). A centre is computed in
round-to-nearest and its radius is widened once for every rounding of the result
(:func:`cr_widen`): a result that is a sum of K terms t, each a product of at most five
stored numbers, summed in any order, FMA or not, has a centre within ``(K + 4) u sum |t|``
of the exact one (u = 2**-53; Higham, *Accuracy and Stability of Numerical Algorithms*,
sec. 3.1), and the computed radius (sums and products of non-negative numbers) is at
least the exact one times ``1 - (K + 4) u``. The widened radius ``(r + delta m) (1 +
delta) + ETA``, m the computed ``sum |t|``, covers both when ``delta >= 2 (K + 8) u``
(:func:`cr_delta` gives such a delta, a power of two so that ``delta m`` is exact, for
K up to 32 k + 504 terms), and ``ETA = 2**-960`` covers the underflows: an operation
below the normal range errs by at most 2**-1075 absolute, which the factors applied
afterwards scale, and ETA leaves 2**115 for their product times the number of
operations. Products of pairs (:func:`cr_mul`) leave the widening to the caller, who
knows K.

This module knows nothing of systems, gains or estimators.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

__all__ = [
    "Interval",
    "Dual",
    "REL",
    "STEP",
    "ETA",
    "next_down",
    "next_up",
    "widen_down",
    "widen_up",
    "step_down",
    "step_up",
    "cr_from_bounds",
    "cr_to_bounds",
    "cr_mul",
    "cr_matmul",
    "cr_widen",
    "cr_delta",
    "mat_mul",
    "mat_vec",
    "mat_transpose",
    "quadratic_range",
    "is_positive_definite",
    "bisect_widest",
]

_PI = np.pi
_TWO_PI = 2 * np.pi


# ======================================================================================
# Rounding primitives (see the module docstring for their arguments)
# ======================================================================================

#: Relative outward widening of results accurate to a few ulps (16 ulps).
REL = 2.0**-48
#: Relative outward step of :func:`step_down` / :func:`step_up` (two ulps).
STEP = 2.0**-51
#: Absolute floor of the steps and widenings of the centre-radius form: above the
#: underflow error (at most 2**-1075 an operation) of any computation it covers.
ETA = 2.0**-960
_U = 2.0**-53
_TINY = np.finfo(float).tiny
_MAX = np.finfo(float).max


def next_down(x):
    """The float one ulp below ``x``: a lower bound of a correctly rounded result ``x``."""
    return np.nextafter(x, -np.inf)


def next_up(x):
    """The float one ulp above ``x``: an upper bound of a correctly rounded result ``x``."""
    return np.nextafter(x, np.inf)


def widen_down(x):
    """A lower bound of a real value whose float evaluation ``x`` is accurate to a few
    ulps: ``x - (REL |x| + tiny)``, tiny the smallest normal number."""
    # an overflowed lower bound (+inf: the real value exceeds the largest float) widens
    # from the largest float, not to inf - inf = NaN
    m = np.minimum(x, _MAX)
    return m - (np.abs(m) * REL + _TINY)


def widen_up(x):
    """An upper bound of a real value whose float evaluation ``x`` is accurate to a few
    ulps: ``x + (REL |x| + tiny)``."""
    m = np.maximum(x, -_MAX)
    return m + (np.abs(m) * REL + _TINY)


def step_down(x):
    """A number at or below every real whose round-to-nearest is the finite ``x``:
    ``x - (STEP |x| + ETA)``, at least one ulp below ``x``."""
    return x - (np.abs(x) * STEP + ETA)


def step_up(x):
    """A number at or above every real whose round-to-nearest is the finite ``x``:
    ``x + (STEP |x| + ETA)``."""
    return x + (np.abs(x) * STEP + ETA)


def cr_from_bounds(lo, hi):
    """The centre-radius pair of the intervals ``[lo, hi]``.

    Returns
    -------
    c : ndarray
        The rounded midpoints.
    r : ndarray
        Radii reaching past both ends (the larger half-width stepped up by STEP and ETA).
    """
    c = 0.5 * (lo + hi)
    r = np.maximum(hi - c, c - lo)
    r *= 1.0 + STEP
    r += ETA
    return c, r


def cr_to_bounds(c, r):
    """Bounds ``(lo, hi)`` of the intervals of a centre-radius pair, stepped outward."""
    return step_down(c - r), step_up(c + r)


def cr_mul(ac, ar, bc, br, out=None):
    """The product of two centre-radius pairs, before widening.

    The real products lie within ``|ac| br + ar (|bc| + br)`` of ``ac bc``; both are
    computed in round-to-nearest, and the caller widens the radius of the result it
    builds from them with :func:`cr_widen` (``|ac bc|`` counts towards its m).

    Parameters
    ----------
    ac, ar, bc, br : ndarray
        Centres and radii of the factors (broadcast together).
    out : tuple of two ndarray, optional
        Arrays for the centre and the radius; ``(bc, br)`` computes in place.

    Returns
    -------
    c, r : ndarray
        The centre and the radius of the product.
    """
    r = np.abs(bc)
    r += br
    r *= ar
    if out is None:
        r += np.abs(ac) * br
        return ac * bc, r
    oc, orad = out
    np.multiply(np.abs(ac), br, out=orad)
    orad += r
    np.multiply(ac, bc, out=oc)
    return oc, orad


def cr_widen(r, m, delta, overwrite=False):
    """The radius ``r`` of a computed centre-radius result widened for its rounding.

    Parameters
    ----------
    r : ndarray
        The computed radius.
    m : ndarray
        The computed sum of the absolute values of the centre's terms.
    delta : float
        A widening of :func:`cr_delta` for the result's number of terms.
    overwrite : bool, optional
        Compute in place: the result in ``r``, ``m`` spent as scratch.

    Returns
    -------
    ndarray
        ``(r + delta m) (1 + delta) + ETA``: at least the exact radius plus the centre's
        error (the module docstring).
    """
    if overwrite:
        m *= delta
        r += m
        out = r
    else:
        out = r + delta * m
    out *= 1.0 + delta
    out += ETA
    return out


def cr_matmul(c, r, W, delta, abs_W=None):
    """Centre-radius rows times a constant matrix, widened.

    The radius is ``((|c| delta + r) |W|) (1 + delta) + ETA``: :func:`cr_widen` of
    ``r |W|`` with ``m = |c| |W|``, both in one product (``|W|`` is exact). The rows are
    multiplied as one (rows, k) matrix whatever the leading shape, so a row's rounding is
    that of the whole call.

    Parameters
    ----------
    c, r : ndarray (..., k)
        Centres and radii of the rows.
    W : ndarray (k, m)
        The matrix, exact as stored.
    delta : float
        At least :func:`cr_delta` (k).
    abs_W : ndarray (k, m), optional
        ``|W|``, when the caller keeps it.

    Returns
    -------
    c, r : ndarray (..., m)
        The centres and the widened radii of the products.
    """
    k = c.shape[-1]
    shape = c.shape[:-1] + (W.shape[-1],)
    centre = (c.reshape(-1, k) @ W).reshape(shape)
    t = np.abs(c)
    t *= delta
    t += r
    radius = (t.reshape(-1, k) @ (np.abs(W) if abs_W is None else abs_W)).reshape(shape)
    radius *= 1.0 + delta
    radius += ETA
    return centre, radius


def cr_delta(k: int) -> float:
    """The relative widening of :func:`cr_widen` for results of up to 32 k + 504 terms.

    A power of two (so that ``delta m`` is exact), at least ``64 (k + 16) u`` (u =
    2**-53: twice the ``(K + 8) u`` the module docstring asks for K = 32 k + 504 terms)
    and at least 2**-40 (the value for k up to 112).
    """
    return max(2.0**-40, 2.0 ** math.ceil(math.log2(64 * (k + 16) * _U)))


def _bounds(x):
    """(lo, hi) of an Interval or of an exact constant."""
    if isinstance(x, Interval):
        return x.lo, x.hi
    if isinstance(x, Dual):
        raise TypeError("internal: Dual where an Interval was expected")
    a = np.asarray(x, dtype=float)
    return a, a


def _zero(lo, hi):
    return (lo == 0) & (hi == 0)


def _keep0(rounded, raw, exact):
    """``rounded`` except where the result is exact (an operand exactly the point 0)."""
    if exact is None:
        return rounded
    return np.where(exact, raw, rounded)


class _Dispatch:
    """numpy protocol plumbing shared by :class:`Interval` and :class:`Dual`."""

    __array_priority__ = 1000
    _UFUNCS: dict = {}
    _FUNCS: dict = {}

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if type(self) is Interval and any(isinstance(a, Dual) for a in inputs):
            return NotImplemented
        impl = self._UFUNCS.get(ufunc)
        if method != "__call__" or impl is None or kwargs.get("out") is not None:
            raise TypeError(
                f"{type(self).__name__} arithmetic does not support numpy.{ufunc.__name__}"
                f"{'' if method == '__call__' else '.' + method}"
            )
        return impl(*inputs)

    def __array_function__(self, func, types, args, kwargs):
        if type(self) is Interval and Dual in types:
            return NotImplemented
        impl = self._FUNCS.get(func)
        if impl is None:
            raise TypeError(f"{type(self).__name__} arithmetic does not support numpy.{func.__name__}")
        return impl(*args, **kwargs)

    # Python operators -> the ufunc tables (an Interval defers to a Dual operand)
    def _op(self, ufunc, *args):
        if type(self) is Interval and any(isinstance(a, Dual) for a in args):
            return NotImplemented
        return self._UFUNCS[ufunc](*args)

    def __add__(self, o):
        return self._op(np.add, self, o)

    def __radd__(self, o):
        return self._op(np.add, o, self)

    def __sub__(self, o):
        return self._op(np.subtract, self, o)

    def __rsub__(self, o):
        return self._op(np.subtract, o, self)

    def __mul__(self, o):
        return self._op(np.multiply, self, o)

    def __rmul__(self, o):
        return self._op(np.multiply, o, self)

    def __truediv__(self, o):
        return self._op(np.true_divide, self, o)

    def __rtruediv__(self, o):
        return self._op(np.true_divide, o, self)

    def __neg__(self):
        return self._op(np.negative, self)

    def __pos__(self):
        return self

    def __pow__(self, p):
        return self._op(np.power, self, p)

    def __matmul__(self, o):
        return self._op(np.matmul, self, o)

    def __rmatmul__(self, o):
        return self._op(np.matmul, o, self)

    def __bool__(self):
        raise TypeError(f"the truth value of an {type(self).__name__} is undecided")

    def _cmp(self, o):
        raise TypeError(
            f"comparisons of {type(self).__name__} arrays are undecided; "
            "write the model with np.minimum / np.maximum / np.clip"
        )

    __lt__ = __le__ = __gt__ = __ge__ = _cmp

    def clip(self, a_min=None, a_max=None):
        return self._FUNCS[np.clip](self, a_min, a_max)

    def sum(self, axis=None):
        return self._FUNCS[np.sum](self, axis=axis)


# ======================================================================================
# Interval
# ======================================================================================


class Interval(_Dispatch):
    """Arrays of real intervals ``[lo, hi]`` (see the module docstring).

    Parameters
    ----------
    lo, hi : array_like
        Bounds (``hi`` defaults to ``lo``: a point), broadcast to one shape.
    """

    __slots__ = ("lo", "hi")

    def __init__(self, lo, hi=None):
        lo = np.asarray(lo, dtype=float)
        hi = lo if hi is None else np.asarray(hi, dtype=float)
        if lo.shape != hi.shape:
            lo, hi = np.broadcast_arrays(lo, hi)
        self.lo, self.hi = lo, hi

    shape = property(lambda self: self.lo.shape)
    ndim = property(lambda self: self.lo.ndim)
    size = property(lambda self: self.lo.size)

    def __len__(self):
        return len(self.lo)

    def __getitem__(self, key):
        return Interval(self.lo[key], self.hi[key])

    def reshape(self, *shape):
        return Interval(self.lo.reshape(*shape), self.hi.reshape(*shape))

    @property
    def mid(self):
        return 0.5 * (self.lo + self.hi)

    @property
    def mag(self):
        """``max |x|`` over the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def contains(self, x) -> np.ndarray:
        x = np.asarray(x, float)
        return (self.lo <= x) & (x <= self.hi)

    def __repr__(self):
        return f"Interval(lo={self.lo!r}, hi={self.hi!r})"


def _i_add(a, b):
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    lo, hi = alo + blo, ahi + bhi
    # a float sum is 0 only when it is exact
    return Interval(np.where(lo == 0, 0.0, next_down(lo)), np.where(hi == 0, 0.0, next_up(hi)))


def _i_neg(a):
    lo, hi = _bounds(a)
    return Interval(-hi, -lo)


def _i_sub(a, b):
    return _i_add(a, _i_neg(b))


def _i_mul(a, b):
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    exact = _zero(alo, ahi) | _zero(blo, bhi)
    if not isinstance(b, Interval) or not isinstance(a, Interval):
        c, (lo_, hi_) = (
            (np.asarray(b, float), (alo, ahi)) if not isinstance(b, Interval) else (np.asarray(a, float), (blo, bhi))
        )
        p, q = lo_ * c, hi_ * c
        lo, hi = np.minimum(p, q), np.maximum(p, q)
    else:
        p1, p2, p3, p4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
        lo = np.minimum(np.minimum(p1, p2), np.minimum(p3, p4))
        hi = np.maximum(np.maximum(p1, p2), np.maximum(p3, p4))
    with np.errstate(invalid="ignore"):
        lo = np.where(np.isnan(lo), -np.inf, lo)  # 0 * inf
        hi = np.where(np.isnan(hi), np.inf, hi)
    return Interval(_keep0(next_down(lo), lo, exact), _keep0(next_up(hi), hi, exact))


def _i_div(a, b):
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    spans0 = (blo <= 0) & (bhi >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        q1, q2, q3, q4 = alo / blo, alo / bhi, ahi / blo, ahi / bhi
        lo = np.minimum(np.minimum(q1, q2), np.minimum(q3, q4))
        hi = np.maximum(np.maximum(q1, q2), np.maximum(q3, q4))
    lo = np.where(spans0 | np.isnan(lo), -np.inf, lo)
    hi = np.where(spans0 | np.isnan(hi), np.inf, hi)
    exact = _zero(alo, ahi) & ~spans0
    return Interval(_keep0(next_down(lo), lo, exact), _keep0(next_up(hi), hi, exact))


def _i_square(a):
    lo, hi = _bounds(a)
    l2, h2 = lo * lo, hi * hi
    mn = np.where(lo >= 0, l2, np.where(hi <= 0, h2, 0.0))
    mx = np.maximum(l2, h2)
    exact = _zero(lo, hi)
    return Interval(np.maximum(_keep0(next_down(mn), mn, exact | (mn == 0)), 0.0), _keep0(next_up(mx), mx, exact))


def _int_exponent(p):
    if isinstance(p, (Interval, Dual)):
        raise TypeError("interval powers need a constant integer exponent")
    if isinstance(p, numbers.Integral) or (isinstance(p, numbers.Real) and float(p).is_integer()):
        return int(p)
    raise TypeError(f"interval arithmetic supports integer exponents only, got {p!r}")


def _i_power(a, p):
    k = _int_exponent(p)
    if k < 0:
        return _i_div(1.0, _i_power(a, -k))
    if k == 0:
        return Interval(np.ones_like(_bounds(a)[0]))
    if k == 1:
        return a if isinstance(a, Interval) else Interval(a)
    if k == 2:
        return _i_square(a)
    lo, hi = _bounds(a)
    exact = _zero(lo, hi)
    if k % 2:  # odd: monotone (a lower bound that underflows to -0.0 is widened like any other)
        rlo, rhi = lo**k, hi**k
        exact_lo = exact
    else:  # even: the lower bound is exactly 0 where the interval holds 0
        m = np.maximum(np.abs(lo), np.abs(hi))
        holds0 = (lo <= 0) & (hi >= 0)
        rlo = np.where(holds0, 0.0, np.minimum(np.abs(lo), np.abs(hi)) ** k)
        rhi = m**k
        exact_lo = exact | holds0
    return Interval(_keep0(widen_down(rlo), rlo, exact_lo), _keep0(widen_up(rhi), rhi, exact))


def _monotone(fn, lower=-np.inf, upper=np.inf, odd=True):
    """An increasing elementary function, widened for its rounding."""

    def impl(a):
        lo, hi = _bounds(a)
        with np.errstate(over="ignore", invalid="ignore"):
            rlo, rhi = fn(lo), fn(hi)
        exact = _zero(lo, hi) if odd else None
        return Interval(
            np.maximum(_keep0(widen_down(rlo), rlo, exact), lower), np.minimum(_keep0(widen_up(rhi), rhi, exact), upper)
        )

    return impl


def _hits(lo, hi, phase, period):
    """True where [lo, hi] may contain phase + k * period (conservatively)."""
    t_lo = (lo - phase) / period
    t_hi = (hi - phase) / period
    # the quotients' rounding (and that of the stored phase and period) grows with |t|:
    # a few ulps of t, far above 1e-9 periods for arguments beyond about 1e7
    tol = 1e-9 + 16 * np.finfo(float).eps * np.maximum(np.abs(t_lo), np.abs(t_hi))
    return np.floor(t_hi + tol) >= np.ceil(t_lo - tol)


def _i_sin(a, shift=0.0):
    lo, hi = _bounds(a)
    fn = np.sin if shift == 0.0 else np.cos
    slo, shi = fn(lo), fn(hi)
    rlo, rhi = np.minimum(slo, shi), np.maximum(slo, shi)
    # sin peaks at pi/2 + 2 k pi, cos at 2 k pi (phase shifted by -pi/2)
    top = _PI / 2 - shift
    rhi = np.where(_hits(lo, hi, top, _TWO_PI), 1.0, widen_up(rhi))
    rlo = np.where(_hits(lo, hi, top - _PI, _TWO_PI), -1.0, widen_down(rlo))
    rlo, rhi = np.maximum(rlo, -1.0), np.minimum(rhi, 1.0)
    ex = _zero(lo, hi)
    if shift == 0.0:
        return Interval(np.where(ex, 0.0, rlo), np.where(ex, 0.0, rhi))
    return Interval(np.where(ex, 1.0, rlo), np.where(ex, 1.0, rhi))


def _i_cos(a):
    return _i_sin(a, shift=_PI / 2)


def _i_tan(a):
    lo, hi = _bounds(a)
    pole = _hits(lo, hi, _PI / 2, _PI) | (hi - lo >= _PI)
    base = _monotone(np.tan)(a)
    return Interval(np.where(pole, -np.inf, base.lo), np.where(pole, np.inf, base.hi))


def _i_sqrt(a):
    lo, hi = _bounds(a)
    with np.errstate(invalid="ignore"):
        rlo, rhi = np.sqrt(lo), np.sqrt(hi)  # NaN (undecided) where the interval reaches below 0
    return Interval(np.where(rlo == 0, 0.0, np.maximum(next_down(rlo), 0.0)), next_up(rhi))


def _i_abs(a):
    lo, hi = _bounds(a)
    mn = np.where(lo >= 0, lo, np.where(hi <= 0, -hi, 0.0))
    return Interval(mn, np.maximum(np.abs(lo), np.abs(hi)))


def _i_minimum(a, b):
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    return Interval(np.minimum(alo, blo), np.minimum(ahi, bhi))


def _i_maximum(a, b):
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    return Interval(np.maximum(alo, blo), np.maximum(ahi, bhi))


def _i_clip(a, a_min=None, a_max=None, **kw):
    if kw:
        raise TypeError(f"interval clip: unsupported arguments {sorted(kw)}")
    out = a if isinstance(a, Interval) else Interval(a)
    if a_max is not None:
        out = _i_minimum(out, a_max)
    if a_min is not None:
        out = _i_maximum(out, a_min)
    return out


def _sum_axis(parts):
    acc = parts[0]
    for p in parts[1:]:
        acc = acc + p
    return acc


def _sum_along(a, axis):
    """Sum of an Interval or Dual along one axis, by rounded additions."""
    ax = axis % a.ndim
    idx = [slice(None)] * a.ndim
    parts = []
    for j in range(a.shape[ax]):
        idx[ax] = j
        parts.append(a[tuple(idx)])
    return _sum_axis(parts)


def _matmul_const(a, b, stack):
    """``x @ M`` with x an Interval or Dual (..., n) and M a constant (n, m) or (n,)."""
    if isinstance(b, (Interval, Dual)):
        raise TypeError(f"{type(a).__name__} matmul supports {type(a).__name__} @ constant matrix only")
    M = np.asarray(b, float)
    vec = M.ndim == 1
    M2 = M[:, None] if vec else M
    cols = [_sum_axis([a[..., j] * M2[j, i] for j in range(M2.shape[0])]) for i in range(M2.shape[1])]
    return cols[0] if vec else stack(cols, axis=-1)


def _i_sum(a, axis=None, **kw):
    if kw:
        raise TypeError(f"interval sum: unsupported arguments {sorted(kw)}")
    a = a if isinstance(a, Interval) else Interval(a)
    if axis is None:
        a, axis = a.reshape(-1), 0
    return _sum_along(a, axis)


def _i_matmul(a, b):
    if not isinstance(a, Interval):
        raise TypeError("interval matmul supports Interval @ constant matrix only")
    return _matmul_const(a, b, _i_stack)


def _i_stack(arrays, axis=0, **kw):
    arrs = [x if isinstance(x, Interval) else Interval(x) for x in arrays]
    return Interval(np.stack([x.lo for x in arrs], axis=axis), np.stack([x.hi for x in arrs], axis=axis))


def _i_concatenate(arrays, axis=0, **kw):
    arrs = [x if isinstance(x, Interval) else Interval(x) for x in arrays]
    return Interval(np.concatenate([x.lo for x in arrs], axis=axis), np.concatenate([x.hi for x in arrs], axis=axis))


def _i_broadcast_to(a, shape, **kw):
    lo, hi = _bounds(a)
    return Interval(np.broadcast_to(lo, shape), np.broadcast_to(hi, shape))


def _i_broadcast_arrays(*arrays, **kw):
    shape = np.broadcast_shapes(*(np.shape(_bounds(x)[0]) for x in arrays))
    return [_i_broadcast_to(x, shape) for x in arrays]


def _i_where(cond, a, b):
    if isinstance(cond, (Interval, Dual)):
        raise TypeError("np.where on an interval condition is undecided")
    alo, ahi = _bounds(a)
    blo, bhi = _bounds(b)
    return Interval(np.where(cond, alo, blo), np.where(cond, ahi, bhi))


Interval._UFUNCS = {
    np.add: _i_add,
    np.subtract: _i_sub,
    np.multiply: _i_mul,
    np.true_divide: _i_div,
    np.negative: _i_neg,
    np.positive: lambda a: a,
    np.square: _i_square,
    np.power: _i_power,
    np.sin: _i_sin,
    np.cos: _i_cos,
    np.tan: _i_tan,
    np.tanh: _monotone(np.tanh, -1.0, 1.0),
    np.exp: _monotone(np.exp, 0.0, np.inf, odd=False),
    np.arctan: _monotone(np.arctan, -_PI / 2 - 1e-15, _PI / 2 + 1e-15),
    np.sqrt: _i_sqrt,
    np.absolute: _i_abs,
    np.minimum: _i_minimum,
    np.maximum: _i_maximum,
    np.matmul: _i_matmul,
}
Interval._FUNCS = {
    np.clip: _i_clip,
    np.sum: _i_sum,
    np.stack: _i_stack,
    np.concatenate: _i_concatenate,
    np.broadcast_to: _i_broadcast_to,
    np.broadcast_arrays: _i_broadcast_arrays,
    np.where: _i_where,
}


# ======================================================================================
# Dual: interval value and interval derivatives
# ======================================================================================


class Dual(_Dispatch):
    """An interval value ``v`` (shape S) with interval partial derivatives ``d`` (S + (k,)).

    Over a box, ``v`` encloses the function's range and ``d`` its gradient (generalized
    gradient where the function is only Lipschitz, e.g. at a saturation switch).
    """

    __slots__ = ("v", "d")

    def __init__(self, v: Interval, d: Interval):
        self.v, self.d = v, d

    @classmethod
    def variables(cls, lo, hi) -> Dual:
        """The identity over boxes ``[lo, hi]`` (M, n): derivatives ``d[..., i, j] = delta_ij``."""
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        n = lo.shape[-1]
        eye = np.broadcast_to(np.eye(n), lo.shape + (n,))
        return cls(Interval(lo, hi), Interval(eye))

    shape = property(lambda self: self.v.shape)
    ndim = property(lambda self: self.v.ndim)

    def __len__(self):
        return len(self.v)

    def __getitem__(self, key):
        k = key if isinstance(key, tuple) else (key,)
        return Dual(self.v[key], self.d[k + (slice(None),)])

    def __repr__(self):
        return f"Dual(v={self.v!r}, d={self.d!r})"


def _col(x):
    """An Interval or constant with a trailing axis for broadcasting against ``d``."""
    if isinstance(x, Interval):
        return Interval(x.lo[..., None], x.hi[..., None])
    return np.asarray(x, float)[..., None]


def _fit_d(d: Interval, shape) -> Interval:
    want = tuple(shape) + d.shape[-1:]
    return d if d.shape == want else _i_broadcast_to(d, want)


def _d_add(a, b, sign=1.0):
    if isinstance(a, Dual) and isinstance(b, Dual):
        v = a.v + b.v if sign > 0 else a.v - b.v
        return Dual(v, a.d + b.d if sign > 0 else a.d - b.d)
    if isinstance(a, Dual):
        v = a.v + b if sign > 0 else a.v - b
        return Dual(v, _fit_d(a.d, v.shape))
    v = a + b.v if sign > 0 else a - b.v
    return Dual(v, _fit_d(b.d if sign > 0 else -b.d, v.shape))


def _d_sub(a, b):
    return _d_add(a, b, -1.0)


def _d_neg(a):
    return Dual(-a.v, -a.d)


def _d_mul(a, b):
    if isinstance(a, Dual) and isinstance(b, Dual):
        return Dual(a.v * b.v, a.d * _col(b.v) + b.d * _col(a.v))
    if isinstance(b, Dual):
        a, b = b, a
    v = a.v * b
    return Dual(v, _fit_d(a.d * _col(b), v.shape))


def _d_div(a, b):
    if isinstance(b, Dual):
        q = a.v / b.v if isinstance(a, Dual) else a / b.v
        num = (a.d - _col(q) * b.d) if isinstance(a, Dual) else -(_col(q) * b.d)
        return Dual(q, num / _col(b.v))
    v = a.v / b
    return Dual(v, _fit_d(a.d / _col(b), v.shape))


def _chain(fv, dfv, a):
    """The Dual of f(a): value ``fv``, derivatives ``f'(a) * a.d`` with ``dfv`` enclosing f'."""
    return Dual(fv, a.d * _col(dfv))


def _d_unary(f, df):
    def impl(a):
        fv = f(a.v)
        return _chain(fv, df(a.v, fv), a)

    return impl


def _d_power(a, p):
    k = _int_exponent(p)
    if k == 0:
        return Dual(Interval(np.ones(a.shape)), Interval(np.zeros(a.d.shape)))
    return _chain(_i_power(a.v, k), _i_power(a.v, k - 1) * float(k), a)


def _clip_slope(v: Interval, a_min, a_max):
    """[1, 1] where the clip is inactive on the whole interval, [0, 0] where it is
    saturated on the whole interval, [0, 1] where it may switch."""
    lo, hi = v.lo, v.hi
    mn = -np.inf if a_min is None else np.asarray(a_min, float)
    mx = np.inf if a_max is None else np.asarray(a_max, float)
    inside = (lo > mn) & (hi < mx)
    outside = (hi < mn) | (lo > mx)
    slope_lo = np.where(inside, 1.0, 0.0)
    slope_hi = np.where(outside, 0.0, 1.0)
    return Interval(slope_lo, slope_hi)


def _d_clip(a, a_min=None, a_max=None, **kw):
    for lim in (a_min, a_max):
        if isinstance(lim, (Interval, Dual)):
            raise TypeError("Dual clip needs constant limits")
    return _chain(_i_clip(a.v, a_min, a_max), _clip_slope(a.v, a_min, a_max), a)


def _dual_and_constant(a, b):
    if isinstance(b, Dual):
        a, b = b, a
    if isinstance(b, Dual):
        raise TypeError("Dual minimum/maximum of two Duals is not supported")
    return a, b


def _d_minimum(a, b):
    a, b = _dual_and_constant(a, b)
    return _d_clip(a, None, b)


def _d_maximum(a, b):
    a, b = _dual_and_constant(a, b)
    return _d_clip(a, b, None)


def _d_matmul(a, b):
    if not isinstance(a, Dual):
        raise TypeError("Dual matmul supports Dual @ constant matrix only")
    return _matmul_const(a, b, _d_stack)


def _as_dual(x, k, shape=None):
    if isinstance(x, Dual):
        return x
    v = x if isinstance(x, Interval) else Interval(x)
    return Dual(v, Interval(np.zeros(v.shape + (k,))))


def _k_of(arrays):
    for x in arrays:
        if isinstance(x, Dual):
            return x.d.shape[-1]
    raise TypeError("internal: no Dual among the arguments")


def _d_stack(arrays, axis=0, **kw):
    k = _k_of(arrays)
    arrs = _d_broadcast_arrays(*[_as_dual(x, k) for x in arrays])
    ax = axis % (arrs[0].ndim + 1)
    return Dual(_i_stack([x.v for x in arrs], axis=ax), _i_stack([x.d for x in arrs], axis=ax))


def _d_concatenate(arrays, axis=0, **kw):
    k = _k_of(arrays)
    arrs = [_as_dual(x, k) for x in arrays]
    ax = axis % arrs[0].ndim
    return Dual(_i_concatenate([x.v for x in arrs], axis=ax), _i_concatenate([x.d for x in arrs], axis=ax))


def _d_broadcast_to(a, shape, **kw):
    shape = tuple(shape)
    return Dual(_i_broadcast_to(a.v, shape), _fit_d(a.d, shape))


def _d_broadcast_arrays(*arrays, **kw):
    k = _k_of(arrays)
    shape = np.broadcast_shapes(*(x.shape if isinstance(x, (Dual, Interval)) else np.shape(x) for x in arrays))
    return [_d_broadcast_to(_as_dual(x, k), shape) for x in arrays]


def _d_sum(a, axis=None, **kw):
    if axis is None:
        raise TypeError("Dual sum needs an axis")
    return _sum_along(a, axis)


def _d_where(cond, a, b):
    k = _k_of([a, b])
    a, b = _as_dual(a, k), _as_dual(b, k)
    c = np.asarray(cond)
    return Dual(_i_where(c, a.v, b.v), _i_where(c[..., None], a.d, b.d))


Dual._UFUNCS = {
    np.add: _d_add,
    np.subtract: _d_sub,
    np.multiply: _d_mul,
    np.true_divide: _d_div,
    np.negative: _d_neg,
    np.positive: lambda a: a,
    np.power: _d_power,
    np.square: _d_unary(_i_square, lambda v, fv: v * 2.0),
    np.sin: _d_unary(_i_sin, lambda v, fv: _i_cos(v)),
    np.cos: _d_unary(_i_cos, lambda v, fv: -_i_sin(v)),
    np.tan: _d_unary(_i_tan, lambda v, fv: _i_square(fv) + 1.0),
    np.tanh: _d_unary(Interval._UFUNCS[np.tanh], lambda v, fv: 1.0 - _i_square(fv)),
    np.exp: _d_unary(Interval._UFUNCS[np.exp], lambda v, fv: fv),
    np.arctan: _d_unary(Interval._UFUNCS[np.arctan], lambda v, fv: 1.0 / (_i_square(v) + 1.0)),
    np.sqrt: _d_unary(_i_sqrt, lambda v, fv: 0.5 / fv),
    np.minimum: _d_minimum,
    np.maximum: _d_maximum,
    np.matmul: _d_matmul,
}
Dual._FUNCS = {
    np.clip: _d_clip,
    np.sum: _d_sum,
    np.stack: _d_stack,
    np.concatenate: _d_concatenate,
    np.broadcast_to: _d_broadcast_to,
    np.broadcast_arrays: _d_broadcast_arrays,
    np.where: _d_where,
}


# ======================================================================================
# Small interval linear algebra (the certifier's mean-value and origin forms)
# ======================================================================================


def mat_vec(A: Interval, x: Interval) -> Interval:
    """``A x`` for interval matrices (..., n, m) and vectors (..., m): (..., n)."""
    m = A.shape[-1]
    return _sum_axis([A[..., j] * x[..., None, j] for j in range(m)])


def mat_transpose(A: Interval) -> Interval:
    """The transposes of interval matrices (..., n, m): (..., m, n)."""
    return Interval(np.swapaxes(A.lo, -1, -2), np.swapaxes(A.hi, -1, -2))


def mat_mul(A: Interval, B: Interval) -> Interval:
    """``A B`` for interval matrices (..., n, k) and (..., k, m)."""
    k = A.shape[-1]
    return _sum_axis([A[..., :, j : j + 1] * B[..., j : j + 1, :] for j in range(k)])


# ======================================================================================
# Quadratic forms: exact ranges over boxes
# ======================================================================================


def bisect_widest(lo, hi):
    """Each box ``[lo, hi]`` (M, n) halved along its widest axis: returns ``(lo, hi)`` of
    shape (2M, n), the M lower halves first, then the M upper halves (box i's halves are
    rows i and M + i; the midpoint is shared, so the halves cover the box)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axis = np.argmax(hi - lo, axis=-1)
    rows = np.arange(len(lo))
    mid = 0.5 * (lo[rows, axis] + hi[rows, axis])
    upper_lo, lower_hi = lo.copy(), hi.copy()
    lower_hi[rows, axis] = mid
    upper_lo[rows, axis] = mid
    return np.concatenate([lo, upper_lo]), np.concatenate([lower_hi, hi])


def _faces(n):
    """Every face type of an n-box: per axis 0 (free), -1 (at lo) or +1 (at hi)."""
    import itertools

    return list(itertools.product((0, -1, 1), repeat=n))


def quadratic_range(P, lo, hi):
    """Rigorous bounds of ``x^T P x`` over boxes ``[lo, hi]`` (M, n): ``(vlo, vhi)`` (M,).

    For positive definite P both bounds are the exact range up to rounding: the maximum
    of a convex function over a box is at a vertex, and the minimizer lies in the
    relative interior of some face, where it is the unconstrained minimizer restricted
    to that face (all 3^n faces are tried). The lower bound is made rigorous by
    convexity: ``V(x) >= V(x*) + grad V(x*) . (x - x*)`` for any x*, minimized over the
    box in interval arithmetic at the computed minimizer x*. For a P that is not
    positive definite the natural interval extension is returned (valid, not exact).
    P must be symmetric (ValueError otherwise: x^T P x is that of its symmetric part,
    whose rounding these bounds would not cover).
    """
    P = np.asarray(P, float)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or not np.array_equal(P, P.T):
        raise ValueError(
            f"quadratic_range needs a symmetric square P, got {P.tolist()!r}; pass its symmetric part (P + P.T) / 2"
        )
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    n = P.shape[0]
    if not _is_pd(P):
        X = Interval(lo, hi)
        terms = []
        for i in range(n):
            terms.append(_i_square(X[..., i]) * P[i, i])
            for j in range(i + 1, n):
                terms.append(X[..., i] * X[..., j] * (2.0 * P[i, j]))
        q = _sum_axis(terms)
        return q.lo, q.hi
    # upper bound: vertices
    vhi = np.full(lo.shape[:-1], -np.inf)
    for face in _faces(n):
        if 0 in face:
            continue
        x = np.where(np.array(face) > 0, hi, lo)
        vhi = np.maximum(vhi, _quad_point(P, x).hi)
    # lower bound: the minimizer over the faces, then the tangent-plane bound
    best = np.full(lo.shape[:-1], np.inf)
    xstar = np.clip(np.zeros_like(lo), lo, hi)
    for face in _faces(n):
        face = np.array(face)
        free = np.flatnonzero(face == 0)
        x = np.where(face > 0, hi, lo).copy()
        if len(free):
            fixed = np.flatnonzero(face != 0)
            Pff = P[np.ix_(free, free)]
            if len(fixed):
                x[..., free] = -np.linalg.solve(Pff, P[np.ix_(free, fixed)] @ x[..., fixed].T).T
            else:
                x[..., free] = 0.0
            ok = np.all((x[..., free] >= lo[..., free]) & (x[..., free] <= hi[..., free]), axis=-1)
        else:
            ok = np.ones(lo.shape[:-1], bool)
        val = np.where(ok, np.einsum("...i,ij,...j->...", x, P, x), np.inf)
        better = val < best
        best = np.where(better, val, best)
        xstar = np.where(better[..., None], x, xstar)
    g = mat_vec(Interval(2.0 * P), Interval(xstar))
    lin = _sum_axis([g[..., i] * (Interval(lo[..., i], hi[..., i]) - xstar[..., i]) for i in range(n)])
    vlo = (_quad_point(P, xstar) + lin).lo
    return np.maximum(vlo, 0.0), vhi


def _quad_point(P, x) -> Interval:
    X = Interval(x)
    PX = mat_vec(Interval(P), X)
    return _sum_axis([X[..., i] * PX[..., i] for i in range(P.shape[0])])


def is_positive_definite(P) -> bool:
    """True only when the real matrix P (as stored) is symmetric and positive definite:
    its smallest computed eigenvalue exceeds ``1e-12`` of the largest, a margin far above
    the backward error of the eigenvalue solver (a few ``n u |P|``). Then ``x^T P x`` is
    convex (the verified certifier's ``V.convex``)."""
    return _is_pd(np.asarray(P, float))


def _is_pd(P) -> bool:
    """P symmetric and positive definite with a margin far above rounding."""
    if not np.array_equal(P, P.T):
        return False
    w = np.linalg.eigvalsh(P)
    return bool(w[0] > 1e-12 * max(abs(w[-1]), 1e-300))
