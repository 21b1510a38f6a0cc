"""roacompare.interval and the network's enclosures built on it: every enclosure holds the
exact value at every point of its box.

Property-based (hypothesis): random boxes, random points inside them, and the exact value
at the point, in rationals (:class:`fractions.Fraction`) where the operation is rational
and in 160-bit arithmetic (mpmath) where it is not (with mpmath missing, the float64 value
stands in). The same properties hold the centre-radius primitives and, for random small
tanh networks (``estimators/neural/network.py``), the enclosures of V, grad V and the
Hessian of V against the network evaluated in 160 bits. Example-based tests of the
module (moved from ``test_verified.py``) follow.
"""

import importlib.util
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from roacompare.interval import (
    ETA,
    REL,
    STEP,
    Dual,
    Interval,
    bisect_widest,
    cr_delta,
    cr_from_bounds,
    cr_matmul,
    cr_mul,
    cr_to_bounds,
    cr_widen,
    is_positive_definite,
    mat_mul,
    mat_transpose,
    mat_vec,
    next_down,
    next_up,
    quadratic_range,
    step_down,
    step_up,
    widen_down,
    widen_up,
)

HAS_MPMATH = importlib.util.find_spec("mpmath") is not None
HAS_TORCH = importlib.util.find_spec("torch") is not None
if HAS_MPMATH:
    import mpmath

    MP = mpmath.MPContext()  # a context of our own: 160 bits, whoever else uses mpmath
    MP.prec = 160

needs_torch = pytest.mark.skipif(not HAS_TORCH, reason="the neural estimator needs torch")

FAST = settings(max_examples=150, deadline=None)
SLOW = settings(max_examples=40, deadline=None)


def _q(x) -> Fraction:
    return Fraction(float(x))


def _holds(iv: Interval, exact) -> bool:
    """``lo <= exact <= hi`` for a 0-d or 1-element Interval and an exact (Fraction,
    mpf or float) value."""
    lo, hi = float(np.ravel(iv.lo)[0]), float(np.ravel(iv.hi)[0])
    if isinstance(exact, Fraction):
        return (lo == -math.inf or Fraction(lo) <= exact) and (hi == math.inf or exact <= Fraction(hi))
    return lo <= exact <= hi


# -- strategies ---------------------------------------------------------------------------


def _reals(bound):
    return st.floats(-bound, bound, allow_nan=False, allow_infinity=False)


@st.composite
def box_point(draw, elements=None):
    """(lo, p, hi) floats with lo <= p <= hi, p at an end one time in three each (where a
    bound that misses its rounding shows)."""
    elements = _reals(1e6) if elements is None else elements
    lo, p, hi = sorted(draw(st.lists(elements, min_size=3, max_size=3)))
    return lo, draw(st.sampled_from([lo, p, hi])), hi


@st.composite
def boxes_points(draw, n, bound=10.0):
    """n boxes and a point in each: three arrays (n,), lo <= p <= hi."""
    triples = [draw(box_point(_reals(bound))) for _ in range(n)]
    return tuple(np.array(v, dtype=float) for v in zip(*triples))


# -- the rounding primitives ------------------------------------------------------------


@FAST
@given(_reals(1e300) | st.floats(-1e-300, 1e-300))
def test_outward_steps_move_far_enough(x):
    """next_*: one ulp; step_*: at least one ulp (any real rounding to x lies inside);
    widen_*: REL relative, so every real within 4 ulps of x lies inside."""
    q, ulp = Fraction(x), Fraction(float(np.spacing(abs(x))))
    assert next_down(x) < x < next_up(x)
    assert step_down(x) <= np.nextafter(x, -np.inf) and step_up(x) >= np.nextafter(x, np.inf)
    assert Fraction(float(widen_down(x))) <= q - 4 * ulp and Fraction(float(widen_up(x))) >= q + 4 * ulp
    assert REL == 2.0**-48 and STEP == 2.0**-51


@FAST
@given(box_point(_reals(1e300) | st.floats(-1e-300, 1e-300)))
def test_centre_radius_conversions_enclose(t):
    lo, _, hi = t
    c, r = cr_from_bounds(np.float64(lo), np.float64(hi))
    assert _q(c) - _q(r) <= Fraction(lo) and Fraction(hi) <= _q(c) + _q(r)
    blo, bhi = cr_to_bounds(c, r)
    assert _q(blo) <= _q(c) - _q(r) and _q(c) + _q(r) <= _q(bhi)


@st.composite
def cr_pairs(draw, shape, bound=1e3):
    """Centre-radius arrays (c, r) of ``shape`` and an exact point of each interval
    (a Fraction array: c + t r, t a rational in [-1, 1])."""
    size = int(np.prod(shape))
    c = np.array(draw(st.lists(_reals(bound), min_size=size, max_size=size)), float).reshape(shape)
    widths = st.sampled_from([0.0, 1e-300, 1e-12, 1e-3, 1.0])
    r = np.array(draw(st.lists(widths, min_size=size, max_size=size)), float).reshape(shape)
    r *= np.abs(c) + 1.0
    t = [Fraction(draw(st.integers(-8, 8)), 8) for _ in range(size)]
    pts = np.array([Fraction(ci) + ti * Fraction(ri) for ci, ri, ti in zip(c.ravel(), r.ravel(), t)], object)
    return c, r, pts.reshape(shape)


def _within(c, r, exact) -> bool:
    return all(abs(e - Fraction(ci)) <= Fraction(ri) for ci, ri, e in zip(np.ravel(c), np.ravel(r), np.ravel(exact)))


@FAST
@given(cr_pairs((4,)), cr_pairs((4,)))
def test_centre_radius_product_and_sum_enclose(a, b):
    """The sum of four products of pairs, its radius widened once (cr_delta of 4 terms),
    holds the exact sum of the products at every point of the pairs."""
    (ac, ar, ap), (bc, br, bp) = a, b
    pc, pr = cr_mul(ac, ar, bc, br)
    c, m = pc.sum(), np.abs(pc).sum()
    r = cr_widen(pr.sum(), m, cr_delta(4))
    assert _within(c, r, sum(ap * bp))
    # in place, the same numbers
    oc, orad = bc.copy(), br.copy()
    cr_mul(ac, ar, oc, orad, out=(oc, orad))
    assert np.array_equal(oc, pc) and np.array_equal(orad, pr)
    assert (
        cr_widen(pr.copy(), np.abs(pc), 0.5**40, overwrite=True).tolist() == cr_widen(pr, np.abs(pc), 0.5**40).tolist()
    )


@FAST
@given(st.integers(1, 4), st.integers(1, 3), st.integers(1, 3), st.data())
def test_centre_radius_matmul_encloses(k, m, rows, data):
    """Rows of pairs times a constant matrix, widened: the exact products of every point."""
    c, r, pts = data.draw(cr_pairs((rows, k)))
    W = np.array(data.draw(st.lists(_reals(10.0), min_size=k * m, max_size=k * m)), float).reshape(k, m)
    oc, orad = cr_matmul(c, r, W, cr_delta(k))
    exact = pts.dot(np.array([[Fraction(w) for w in row] for row in W], object))
    assert oc.shape == orad.shape == (rows, m) and _within(oc, orad, exact)


# -- Interval arithmetic -------------------------------------------------------------------

BINARY = {"add": np.add, "subtract": np.subtract, "multiply": np.multiply, "divide": np.true_divide}
EXACT_BINARY = {
    "add": lambda a, b: a + b,
    "subtract": lambda a, b: a - b,
    "multiply": lambda a, b: a * b,
    "divide": lambda a, b: a / b,
}


@pytest.mark.parametrize("name", sorted(BINARY))
@FAST
@given(box_point(_reals(1e150)), box_point(_reals(1e150)), st.sampled_from(["both", "left", "right"]))
def test_binary_operations_enclose(name, a, b, form):
    """Interval op Interval, and with an exact constant (the point) on either side."""
    (alo, ap, ahi), (blo, bp, bhi) = a, b
    assume(not (name == "divide" and bp == 0.0))
    op = BINARY[name]
    A, B = Interval(alo, ahi), Interval(blo, bhi)
    if form == "left":
        A = ap
    elif form == "right":
        B = bp
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):  # unbounded quotients
        r = op(A, B)
    assert _holds(r, EXACT_BINARY[name](Fraction(ap), Fraction(bp)))


@FAST
@given(box_point(_reals(1e100)), box_point(_reals(1e100)), st.integers(0, 2))
def test_minimum_maximum_clip_abs_neg_enclose(a, b, which):
    (alo, ap, ahi), (blo, bp, bhi) = a, b
    A, B = Interval(alo, ahi), Interval(blo, bhi)
    assert _holds(np.minimum(A, B), min(ap, bp)) and _holds(np.maximum(A, B), max(ap, bp))
    lim = sorted((blo, bhi))
    clip = [np.clip(A, *lim), np.clip(A, lim[0], None), np.clip(A, None, lim[1])][which]
    exact = [min(max(ap, lim[0]), lim[1]), max(ap, lim[0]), min(ap, lim[1])][which]
    assert _holds(clip, exact) and _holds(np.abs(A), abs(ap)) and _holds(-A, -ap)


@pytest.mark.parametrize("k", [-3, -2, -1, 0, 1, 2, 3, 4, 5])
@FAST
@given(box_point(_reals(1e20)))
def test_integer_powers_enclose(k, t):
    lo, p, hi = t
    assume(not (k < 0 and p == 0.0))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):  # unbounded inverses
        r = Interval(lo, hi) ** k
    assert _holds(r, Fraction(p) ** k)
    if k == 2:
        assert _holds(np.square(Interval(lo, hi)), Fraction(p) ** 2)


@FAST
@given(box_point(st.floats(0.0, 1e300)))
def test_sqrt_encloses(t):
    lo, p, hi = t
    r = np.sqrt(Interval(lo, hi))
    assert Fraction(float(r.lo[()])) ** 2 <= Fraction(p) <= Fraction(float(r.hi[()])) ** 2 and r.lo >= 0


if HAS_MPMATH:
    MP_UNARY = {
        "sin": MP.sin,
        "cos": MP.cos,
        "tan": MP.tan,
        "tanh": MP.tanh,
        "exp": MP.exp,
        "arctan": MP.atan,
    }
else:  # the float64 value stands in
    MP_UNARY = {}
UNARY_NP = {"sin": np.sin, "cos": np.cos, "tan": np.tan, "tanh": np.tanh, "exp": np.exp, "arctan": np.arctan}
UNARY_RANGE = {"sin": 1e6, "cos": 1e6, "tan": 1e3, "tanh": 50.0, "exp": 700.0, "arctan": 1e10}


def _exact(name, p):
    if HAS_MPMATH:
        return MP_UNARY[name](MP.mpf(p))
    return float(UNARY_NP[name](p))


@pytest.mark.parametrize("name", sorted(UNARY_NP))
@FAST
@given(st.data())
def test_elementary_functions_enclose(name, data):
    """Their extrema inside the box included (sin, cos peak at interior points; tan's
    poles make it unbounded)."""
    lo, p, hi = data.draw(box_point(_reals(UNARY_RANGE[name])))
    r = UNARY_NP[name](Interval(lo, hi))
    assert _holds(r, _exact(name, p)), (lo, p, hi, r)


@FAST
@given(boxes_points(3, bound=4.0), st.sampled_from([0.0, 1.0, 0.25]))
def test_mat_vec_mul_matmul_sum_enclose(bp, c):
    """Products with interval and constant matrices and sums, against rational
    arithmetic at the points."""
    lo, p, hi = bp
    X = Interval(lo, hi)
    M = np.array([[1.5, -0.3], [c, 2.0], [-1.0, 0.1]])
    Mq = np.array([[Fraction(v) for v in row] for row in M], object)
    pq = np.array([Fraction(v) for v in p], object)
    xm = X @ M
    assert all(_holds(xm[j], v) for j, v in enumerate(pq.dot(Mq)))
    assert _holds(np.sum(X), sum(pq))
    A = Interval(np.stack([lo, lo[::-1]]), np.stack([hi, hi[::-1]]))  # (2, 3)
    Aq = np.stack([pq, pq[::-1]])
    av = mat_vec(A, X)
    assert all(_holds(av[i], v) for i, v in enumerate(Aq.dot(pq)))
    AB = mat_mul(A, mat_transpose(A))
    exact = Aq.dot(Aq.T)
    assert all(_holds(AB[i, j], exact[i, j]) for i in range(2) for j in range(2))
    assert np.array_equal(mat_transpose(A).lo, A.lo.T)


# -- Dual: derivative enclosures ----------------------------------------------------------

if HAS_MPMATH:
    MP_DERIVATIVE = {
        "sin": MP.cos,
        "cos": lambda x: -MP.sin(x),
        "tan": lambda x: MP.sec(x) ** 2,
        "tanh": lambda x: MP.sech(x) ** 2,
        "exp": MP.exp,
        "arctan": lambda x: 1 / (1 + x * x),
    }


@pytest.mark.skipif(not HAS_MPMATH, reason="the exact derivatives are mpmath's")
@pytest.mark.parametrize("name", sorted(UNARY_NP))
@FAST
@given(st.data())
def test_dual_derivatives_of_elementary_functions_enclose(name, data):
    lo, p, hi = data.draw(box_point(_reals(min(UNARY_RANGE[name], 100.0))))
    d = UNARY_NP[name](Dual.variables([[lo]], [[hi]]))
    x = MP.mpf(p)
    assert _holds(d.v, MP_UNARY[name](x))
    assert _holds(d.d, MP_DERIVATIVE[name](x)), (lo, p, hi, d)


@pytest.mark.parametrize("k", [-2, 0, 1, 2, 3, 4])
@FAST
@given(box_point(_reals(1e3)))
def test_dual_powers_enclose(k, t):
    lo, p, hi = t
    assume(not (k < 0 and p == 0.0))
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):  # unbounded inverses
        d = Dual.variables([[lo]], [[hi]]) ** k
    assert _holds(d.v, Fraction(p) ** k)
    assert _holds(d.d, k * Fraction(p) ** (k - 1) if k else Fraction(0))


@FAST
@given(box_point(st.floats(0.0, 1e6)))
def test_dual_sqrt_encloses(t):
    lo, p, hi = t
    assume(p > 0)
    d = np.sqrt(Dual.variables([[lo]], [[hi]]))
    glo, ghi = float(d.d.lo[0, 0, 0]), float(d.d.hi[0, 0, 0])
    # glo <= 1 / (2 sqrt(p)) <= ghi, squared: rational
    assert glo <= 0 or Fraction(glo) ** 2 * 4 * Fraction(p) <= 1
    assert ghi == math.inf or Fraction(ghi) ** 2 * 4 * Fraction(p) >= 1


@FAST
@given(boxes_points(2, bound=3.0), st.sampled_from([0.0, -0.5, 2.0]))
def test_dual_gradient_of_a_composite_encloses(bp, c):
    """f(x, y) = sin(x) y + x^3 / (1 + y^2) - tanh(x - y) / 2 + [x, y] @ [c, 1], by the
    sum, product, quotient and chain rules, against its gradient written out."""
    lo, p, hi = bp
    X = Dual.variables(lo[None], hi[None])
    x, y = X[:, 0], X[:, 1]
    f = np.sin(x) * y + x**3 / (y**2 + 1.0) - np.tanh(x - y) * 0.5 + X @ np.array([c, 1.0])
    if HAS_MPMATH:
        px, py, cc = MP.mpf(p[0]), MP.mpf(p[1]), MP.mpf(c)
        sech2 = MP.sech(px - py) ** 2
        val = MP.sin(px) * py + px**3 / (1 + py**2) - MP.tanh(px - py) / 2 + cc * px + py
        gx = MP.cos(px) * py + 3 * px**2 / (1 + py**2) - sech2 / 2 + cc
        gy = MP.sin(px) - 2 * px**3 * py / (1 + py**2) ** 2 + sech2 / 2 + 1
    else:
        px, py = p
        sech2 = 1 - np.tanh(px - py) ** 2
        val = np.sin(px) * py + px**3 / (1 + py**2) - np.tanh(px - py) / 2 + c * px + py
        gx = np.cos(px) * py + 3 * px**2 / (1 + py**2) - sech2 / 2 + c
        gy = np.sin(px) - 2 * px**3 * py / (1 + py**2) ** 2 + sech2 / 2 + 1
    assert _holds(f.v, val) and _holds(f.d[..., 0], gx) and _holds(f.d[..., 1], gy)


# -- quadratic forms and boxes --------------------------------------------------------------


@st.composite
def symmetric(draw, n, definite):
    A = np.array(draw(st.lists(_reals(2.0), min_size=n * n, max_size=n * n)), float).reshape(n, n)
    P = A @ A.T + 0.1 * np.eye(n) if definite else A + A.T
    return 0.5 * (P + P.T)


@FAST
@given(st.integers(1, 3).flatmap(lambda n: st.tuples(symmetric(n, True) | symmetric(n, False), boxes_points(n))))
def test_quadratic_range_encloses(args):
    """x^T P x at the point, in rationals, within the bounds over its box (the exact
    face-minimum method for positive definite P, the natural extension otherwise)."""
    P, (lo, p, hi) = args
    vlo, vhi = quadratic_range(P, lo[None], hi[None])
    pq = np.array([Fraction(v) for v in p], object)
    Pq = np.array([[Fraction(v) for v in row] for row in P], object)
    exact = pq.dot(Pq).dot(pq)
    assert Fraction(float(vlo[0])) <= exact <= Fraction(float(vhi[0]))


@FAST
@given(symmetric(2, False))
def test_is_positive_definite_only_when_it_is(P):
    if is_positive_definite(P):
        (a, b), (_, d) = [[Fraction(v) for v in row] for row in P]
        assert a > 0 and a * d - b * b > 0


@FAST
@given(st.integers(1, 3).flatmap(boxes_points))
def test_bisected_halves_cover_the_box(bp):
    lo, p, hi = bp
    hlo, hhi = bisect_widest(lo[None], hi[None])
    assert np.all((hlo >= lo) & (hhi <= hi))
    assert any(np.all((hlo[i] <= p) & (p <= hhi[i])) for i in range(2))


# -- the network's enclosures (centre-radius, on the primitives above) -----------------------


def _mp_network(kernels, inv_scale, x):
    """V, grad V and the Hessian of V of the tanh network at x, in 160 bits: forward
    propagation of the units' values, Jacobians and second derivatives."""
    n = len(x)
    h = [MP.mpf(float(xi)) * MP.mpf(float(si)) for xi, si in zip(x, inv_scale)]
    J = [[MP.mpf(float(inv_scale[i])) if i == k else MP.mpf(0) for k in range(n)] for i in range(n)]
    T = [[[MP.mpf(0)] * n for _ in range(n)] for _ in range(n)]
    for W in kernels:
        W = [[MP.mpf(float(w)) for w in row] for row in W]
        a = [MP.fsum(w * hj for w, hj in zip(row, h)) for row in W]
        Ja = [[MP.fsum(row[j] * J[j][k] for j in range(len(h))) for k in range(n)] for row in W]
        Ta = [[[MP.fsum(row[j] * T[j][k][m] for j in range(len(h))) for m in range(n)] for k in range(n)] for row in W]
        y = [MP.tanh(ai) for ai in a]
        s1 = [1 - yi * yi for yi in y]
        s2 = [-2 * yi * s for yi, s in zip(y, s1)]
        h = y
        J = [[s1[i] * Ja[i][k] for k in range(n)] for i in range(len(y))]
        T = [
            [[s1[i] * Ta[i][k][m] + s2[i] * Ja[i][k] * Ja[i][m] for m in range(n)] for k in range(n)]
            for i in range(len(y))
        ]
    V = MP.fsum(hi * hi for hi in h)
    g = [2 * MP.fsum(h[i] * J[i][k] for i in range(len(h))) for k in range(n)]
    H = [
        [2 * MP.fsum(J[i][k] * J[i][m] + h[i] * T[i][k][m] for i in range(len(h))) for m in range(n)] for k in range(n)
    ]
    return V, g, H


_CONFIG = []


def _network(kernels, scale):
    from roacompare.estimators.neural.config import NeuralConfig
    from roacompare.estimators.neural.network import lyapunov_function
    from roacompare.registry import get_estimator

    if not _CONFIG:
        _CONFIG.append(NeuralConfig(**get_estimator("neural").get_params()))
    return lyapunov_function(kernels, _CONFIG[0], scale)


@st.composite
def networks(draw, max_n=3, max_width=5, max_layers=2):
    """A random tanh network of the estimator's form (n states, non-decreasing widths),
    its domain scale, and (lo, p, hi) boxes (1, n) with a point inside."""
    n = draw(st.integers(1, max_n))
    widths = sorted(draw(st.lists(st.integers(n, max_width), min_size=1, max_size=max_layers)))
    seed = draw(st.integers(0, 2**32 - 1))
    gain = draw(st.sampled_from([0.3, 1.0, 3.0]))
    rng = np.random.default_rng(seed)
    dims = [n] + widths
    kernels = [gain * rng.normal(size=(b, a)) / np.sqrt(a) for a, b in zip(dims[:-1], dims[1:])]
    scale = rng.uniform(0.3, 3.0, n)
    centre = draw(st.sampled_from(["origin", "inside", "far"]))
    c = {"origin": 0.0, "inside": 0.8, "far": 3.0}[centre] * rng.uniform(-1, 1, n) * scale
    w = draw(st.sampled_from([0.0, 1e-9, 1e-4, 1e-2, 0.04])) * rng.uniform(0, 1, n) * scale
    lo, hi = c - w, c + w
    p = np.clip(lo + draw(st.sampled_from([0.0, 1.0, 0.5, 0.137])) * (hi - lo), lo, hi)
    return kernels, scale, lo[None], p, hi[None]


def _holds_mp(lo, hi, exact) -> bool:
    return float(lo) <= exact <= float(hi)


@pytest.mark.skipif(not (HAS_TORCH and HAS_MPMATH), reason="needs torch (the network) and mpmath (its exact values)")
@SLOW
@given(networks())
def test_network_enclosures_hold_the_exact_value_gradient_and_hessian(net):
    """Small boxes (the certifier's cells, the origin's box): V, grad V and the Hessian of
    V at the point, in 160 bits, lie in the enclosures of its box; the origin's are 0."""
    kernels, scale, lo, p, hi = net
    V = _network(kernels, scale)
    inv_scale = V.inv_scale.numpy()
    v, g, H = _mp_network(V.kernels, inv_scale, p)
    vlo, vhi = V.enclose(lo, hi)
    glo, ghi = V.gradient_enclose(lo, hi)
    Hlo, Hhi = V.hessian_enclose(lo, hi)
    n = len(p)
    assert _holds_mp(vlo[0], vhi[0], v), (vlo, vhi, v)
    assert all(_holds_mp(glo[0, k], ghi[0, k], g[k]) for k in range(n)), (glo, ghi, g)
    assert all(_holds_mp(Hlo[0, k, m], Hhi[0, k, m], H[k][m]) for k in range(n) for m in range(n)), (Hlo, Hhi, H)
    if np.all(lo == 0) and np.all(hi == 0):
        assert vlo[0] == vhi[0] == 0 and np.all(glo == 0) and np.all(ghi == 0)


@pytest.mark.skipif(not (HAS_TORCH and HAS_MPMATH), reason="needs torch (the network) and mpmath (its exact values)")
@settings(max_examples=15, deadline=None)
@given(networks(max_n=2, max_width=4), st.floats(0.1, 0.6), st.floats(0.0, 1.0))
def test_network_enclosure_of_wide_boxes_holds_the_exact_value(net, width, t):
    """Boxes wider than the enclosure evaluates directly (cut into pieces, the lower bound
    refined by branch and bound: the certifier's containment bound over a face)."""
    kernels, scale, lo, _, _ = net
    n = lo.shape[1]
    V = _network(kernels, scale)
    c = 0.5 * lo[0]
    lo, hi = (c - width * scale)[None], (c + width * scale)[None]
    p = np.clip(lo[0] + t * (hi[0] - lo[0]), lo[0], hi[0])
    vlo, vhi = V.enclose(lo, hi)
    v, g, _ = _mp_network(V.kernels, V.inv_scale.numpy(), p)
    assert _holds_mp(vlo[0], vhi[0], v)
    glo, ghi = V.gradient_enclose(lo, hi)
    assert all(_holds_mp(glo[0, k], ghi[0, k], g[k]) for k in range(n))


# -- example-based tests (vectorized: thousands of boxes at once) -----------------------------

RNG = np.random.default_rng(12)


def _boxes(m=4000, scale=3.0):
    c = RNG.uniform(-scale, scale, m)
    w = RNG.uniform(0, 1, m) * RNG.choice([0.0, 1e-9, 1e-3, 0.3, 2.0], m)
    return c - w, c + w


def _samples(lo, hi, k=40):
    t = RNG.uniform(0, 1, (k,) + lo.shape)
    t[0], t[1] = 0.0, 1.0  # the end points too
    return np.clip(lo + t * (hi - lo), lo, hi)


UNARY = {
    "sin": np.sin,
    "cos": np.cos,
    "tanh": np.tanh,
    "exp": np.exp,
    "arctan": np.arctan,
    "square": np.square,
    "abs": np.abs,
    "neg": lambda x: -x,
    "tan": lambda x: np.tan(0.45 * x),
    "sqrt": lambda x: np.sqrt(np.square(x) + 1.0),
    "cube": lambda x: x**3,
    "pow4": lambda x: x**4,
    "inverse": lambda x: 1.0 / (x * x + 0.5),
    "poly": lambda x: 0.3 * x * x - 2.0 * x + 1.0,
    "clip": lambda x: np.clip(2.0 * x, -1.0, 1.5),
    "minmax": lambda x: np.maximum(np.minimum(x, 1.0), -0.5),
}


@pytest.mark.parametrize("name", sorted(UNARY))
def test_interval_functions_enclose_sampled_values(name):
    fn = UNARY[name]
    lo, hi = _boxes()
    r = fn(Interval(lo, hi))
    v = fn(_samples(lo, hi))
    assert np.all((r.lo <= v) & (v <= r.hi)), name
    # point inputs give tight results (a few ulps), not [-inf, inf]
    p = fn(Interval(lo))
    assert np.all(p.hi - p.lo <= 1e-12 * (1 + np.abs(p.lo)))


@pytest.mark.parametrize("name", sorted(UNARY))
def test_dual_derivatives_enclose_sampled_derivatives(name):
    fn = UNARY[name]
    if name in ("clip", "minmax", "abs"):
        pytest.skip("not differentiable everywhere; clip's slope enclosure is tested on the closed loop")
    lo, hi = _boxes(1000, 2.0)
    d = fn(Dual.variables(lo[:, None], hi[:, None]))
    x = _samples(lo, hi, 10)
    e = 1e-6
    fd = (fn(x + e) - fn(x - e)) / (2 * e)
    slack = 1e-5 * (1 + np.abs(fd))
    assert np.all((d.d.lo[:, 0, 0] - slack <= fd) & (fd <= d.d.hi[:, 0, 0] + slack)), name
    assert np.all((d.v.lo <= fn(x)[..., None]) & (fn(x)[..., None] <= d.v.hi))


def test_binary_operations_and_rounding():
    alo, ahi = _boxes()
    blo, bhi = _boxes()
    A, B = Interval(alo, ahi), Interval(blo, bhi)
    a, b = _samples(alo, ahi), _samples(blo, bhi)
    for op in (np.add, np.subtract, np.multiply):
        r = op(A, B)
        assert np.all((r.lo <= op(a, b)) & (op(a, b) <= r.hi))
    away = np.abs(blo) > 0.5
    safe = Interval(np.where(away, blo, 0.5), np.where(away, np.maximum(bhi, blo), 1.0))
    safe = Interval(np.minimum(safe.lo, safe.hi), np.maximum(safe.lo, safe.hi))
    q = A / safe
    bs = np.clip(b, safe.lo, safe.hi)
    ok = np.sign(safe.lo) == np.sign(safe.hi)
    assert np.all(((q.lo <= a / bs) & (a / bs <= q.hi))[:, ok])
    # outward rounding: 0.1 + 0.2 in floats is not the real sum of the two floats, the
    # interval contains the real one
    s = Interval(0.1) + Interval(0.2)
    exact = Fraction(0.1) + Fraction(0.2)
    assert Fraction(float(s.lo)) <= exact <= Fraction(float(s.hi)) and s.lo < s.hi
    m = Interval(1.0 / 3.0) * 3.0
    exact = Fraction(1.0 / 3.0) * 3
    assert Fraction(float(m.lo)) <= exact <= Fraction(float(m.hi))
    # the point 0 stays exactly 0 through operations that map it to 0
    z = Interval(np.zeros(3))
    for r in (z * 7.3, np.sin(z) + np.tan(z) * 2.0, np.arctan(z) - np.tanh(z), z / 3.0):
        assert np.all(r.lo == 0) and np.all(r.hi == 0)
    # an odd power whose lower bound underflows stays below the real one (a cube of
    # -1e-200 is about -1e-600, below -0.0), and the point 0 still maps to exactly 0
    for k in (3, 5):
        c = Interval(-1e-200, 1e-3) ** k
        assert c.lo < 0 and Fraction(float(c.lo)) <= Fraction(-1e-200) ** k
        assert Fraction(float(c.hi)) >= Fraction(1e-3) ** k
        assert (Interval(0.0) ** k).lo == 0 and (Interval(0.0) ** k).hi == 0
    assert (Interval(-1e-200, 1e-3) ** 4).lo == 0
    # undecided or unsupported operations fail loudly
    with pytest.raises(TypeError, match="undecided"):
        bool(A > 0)
    with pytest.raises(TypeError, match="sinh"):
        np.sinh(A)
    # division by an interval containing 0 is unbounded, not wrong
    d = Interval(1.0) / Interval(-1.0, 1.0)
    assert d.lo == -np.inf and d.hi == np.inf


def test_quadratic_range_is_exact_and_rigorous():
    for n in (1, 2, 3):
        A = RNG.normal(size=(n, n))
        P = A @ A.T + 0.1 * np.eye(n)
        c = RNG.uniform(-2, 2, (300, n))
        w = RNG.uniform(0, 1, (300, n))
        lo, hi = c - w, c + w
        vlo, vhi = quadratic_range(P, lo, hi)
        x = _samples(lo, hi, 400)
        v = np.einsum("...i,ij,...j->...", x, P, x)
        tol = 1e-13 * (1 + np.abs(v).max(0))  # the float evaluation of v rounds too
        assert np.all((vlo <= v.min(0) + tol) & (v.max(0) - tol <= vhi))
        # exact: the sampled extremes come close to the bounds (vertices are sampled exactly
        # only for n = 1; the minimum over a face is approached by the samples)
        span = vhi - vlo + 1e-12
        assert np.median((v.min(0) - vlo) / span) < 0.05 and np.median((vhi - v.max(0)) / span) < 0.2
    with pytest.raises(ValueError, match="symmetric"):
        quadratic_range(np.array([[2.0, 1.0], [0.0, 2.0]]), np.ones((1, 2)), np.ones((1, 2)))


def test_interval_overflow_and_far_arguments():
    with np.errstate(all="ignore"):
        # an overflowing bound is the largest float, never NaN
        e = np.exp(Interval(710.0, 711.0))
        cube, neg = Interval(1e103, 2e103) ** 3, Interval(-2e103, -1e103) ** 3
    big = np.finfo(float).max
    assert big * 0.99 < e.lo < big and e.hi == np.inf
    assert big * 0.99 < cube.lo < big and -big < neg.hi < -big * 0.99
    # sin of an interval around a trough -pi/2 + 2 pi k, k = 1592012753 (checked at 300
    # bits): its lower bound is -1 (the quotient by 2 pi rounds by more than 1e-9 periods)
    r = np.sin(Interval(np.array([10002911136.921328]), np.array([10002911136.92133])))
    assert r.lo[0] == -1.0


def test_centre_radius_constants():
    # the widening of cr_delta is a power of two (so delta m is exact) and 2**-40 up to
    # k = 112; ETA lies far above any subnormal rounding and far below any real radius
    assert [math.log2(cr_delta(k)) for k in (1, 112, 113, 1000)] == [-40, -40, -39, -37]
    assert 2.0**-1074 < ETA < 1e-280
