"""sos: polynomial helper, closed-loop models, levels against independent computations,
ordering against quadratic_sdp, soundness, failures, conformance."""

import numpy as np
import pytest

import roacompare as rc
from roacompare.testing import assert_sound, cubic_system, parametrize_with_checks

cp = pytest.importorskip("cvxpy")

from roacompare.estimators._poly import MonomialIndex, Poly, gram_map, monomials, product_gram_map  # noqa: E402
from roacompare.estimators.sos import SosEstimator, closed_loop_model, is_odd_symmetric  # noqa: E402


# ----------------------------------------------------------------------------- helper
def test_taylor_arithmetic_matches_series():
    (t,) = Poly.variables(1, order=9)
    x = np.linspace(-0.3, 0.3, 7)[:, None]
    for fn, ref in ((np.sin, np.sin), (np.cos, np.cos), (np.tan, np.tan), (np.arctan, np.arctan), (np.exp, np.exp)):
        p = fn(np.array([0.4 + t], dtype=object))[0]  # expansion about 0.4, not 0
        assert np.allclose(p(x), ref(0.4 + x[:, 0]), atol=1e-7), fn.__name__
    p = 1.0 / (2.0 + t)
    assert np.allclose(p(x), 1.0 / (2.0 + x[:, 0]), atol=1e-7)


def test_exact_arithmetic_and_gram_map():
    y1, y2 = Poly.variables(2)
    p = (y1 + 2 * y2) ** 3 - y1 * y2 + 0.5
    pts = np.random.default_rng(0).normal(size=(20, 2))
    assert np.allclose(p(pts), (pts[:, 0] + 2 * pts[:, 1]) ** 3 - pts[:, 0] * pts[:, 1] + 0.5)
    assert np.allclose(p.diff(1)(pts), 6 * (pts[:, 0] + 2 * pts[:, 1]) ** 2 - pts[:, 0])
    z = monomials(2, 0, 2)
    target = MonomialIndex(monomials(2, 0, 4))
    G = np.random.default_rng(1).normal(size=(len(z), len(z)))
    G = G + G.T
    coefs = gram_map(z, target) @ G.ravel()
    zv = np.stack([Poly(e[None], [1.0])(pts) for e in z], axis=1)
    assert np.allclose(Poly.from_coefs(target.basis, coefs)(pts), np.einsum("ni,ij,nj->n", zv, G, zv))
    g = 1.0 - y1 * y1
    target = MonomialIndex(monomials(2, 0, 6))
    coefs = product_gram_map(g, z, target) @ G.ravel()
    assert np.allclose(Poly.from_coefs(target.basis, coefs)(pts), g(pts) * np.einsum("ni,ij,nj->n", zv, G, zv))


def test_models_exact_for_polynomial_and_taylor_otherwise():
    rng = np.random.default_rng(2)
    vdp = rc.get_system("van_der_pol")
    K = np.array([[0.7, -0.3]])
    y = rng.uniform(-1, 1, (30, 2))
    x = y * vdp.scale
    model = closed_loop_model(vdp, K, ("lin",), 5)
    f = vdp.f(x, x @ -K.T) / vdp.scale
    assert np.allclose(np.stack([p(y) for p in model], axis=1), f, atol=1e-12)
    hi = closed_loop_model(vdp, K, ("hi",), 5)
    f = vdp.f(x, np.full((30, 1), vdp.u_max[0])) / vdp.scale
    assert np.allclose(np.stack([p(y) for p in hi], axis=1), f, atol=1e-12)
    # pendulum: the order-5 Taylor error of sin is its r^7 term (ratio 2^7 per halving)
    pen = rc.get_system("pendulum_a")
    K = rc.lqr_gain(pen)
    model = closed_loop_model(pen, K, ("lin",), 5)
    errs = []
    for r in (0.2, 0.1):
        yy = np.array([[r, 0.0]])
        f = pen.f(yy * pen.scale, (yy * pen.scale) @ -K.T) / pen.scale
        errs.append(abs(model[1](yy)[0] - f[0, 1]))
    assert 100 < errs[0] / errs[1] < 160


# ----------------------------------------------------------------------------- levels
def test_cubic_level_matches_closed_form():
    # x' = -x + x^3: dV/dt = V'(x) (x^3 - x) vanishes at x = +-1, so the exact level of any
    # V is min(V(1), V(-1)); the grid certifier stops at the grid points x = +-1 too.
    system = cubic_system()
    grid = rc.StateGrid(system, 61)
    for degree, initial, iterations in ((2, "lqr", 0), (4, "quadratic_sdp", 2)):
        est = SosEstimator(degree=degree, initial=initial, iterations=iterations).estimate(system, [[0.0]], grid)
        assert est.status == rc.Status.OK, est.message
        exact = float(est.lyapunov(np.array([[1.0], [-1.0]])).min())
        assert est.diagnostics["sos_level"] == pytest.approx(exact, rel=1e-4)
        assert est.level == pytest.approx(exact, rel=1e-9)
        x = grid.points[:, 0]
        assert np.array_equal(est.inside, np.abs(x) < 1 - 1e-9)


def test_polynomial_level_closed_form():
    from roacompare.estimators.sos import polynomial_level

    (x,) = Poly.variables(1)
    assert polynomial_level([-x + x * x * x], 2.0 * x * x) == pytest.approx(2.0, rel=1e-6)
    # x' = -x + x^3 with V = x^2 + x^4: V(1) = 2
    assert polynomial_level([-x + x * x * x], x * x + x**4) == pytest.approx(2.0, rel=1e-5)


def _exact_level(V, f, x_max, n_dir=720, n_rad=4000):
    """min of V where dV/dt first stops being negative along rays from the origin
    (a 1-D scan plus bisection on each ray), and min V on the domain boundary."""
    th = np.linspace(0, 2 * np.pi, n_dir, endpoint=False)
    d = np.stack([np.cos(th), np.sin(th)], axis=1)
    r = np.linspace(1e-3, x_max * np.sqrt(2), n_rad)
    pts = r[None, :, None] * d[:, None, :]
    flat = pts.reshape(-1, 2)
    vdot = np.sum(V.gradient(flat) * f(flat), axis=1).reshape(pts.shape[:2])
    inside_box = np.all(np.abs(pts) <= x_max, axis=2)
    levels = []
    for i in range(n_dir):
        bad = np.flatnonzero((vdot[i] >= 0) & inside_box[i])
        if not bad.size:
            continue
        lo, hi = r[bad[0] - 1], r[bad[0]]
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            p = mid * d[i : i + 1]
            if np.sum(V.gradient(p) * f(p)) >= 0:
                hi = mid
            else:
                lo = mid
        levels.append(V(hi * d[i : i + 1])[0])
    s = np.linspace(-x_max, x_max, 4001)
    edges = np.concatenate(
        [np.stack([s, np.full_like(s, sgn * x_max)], 1) for sgn in (-1, 1)]
        + [np.stack([np.full_like(s, sgn * x_max), s], 1) for sgn in (-1, 1)]
    )
    return min(levels) if levels else np.inf, V(edges).min()


@pytest.mark.parametrize("degree", [2, 4])
def test_van_der_pol_level_matches_ray_bisection(degree):
    system = rc.get_system("van_der_pol")
    grid = rc.StateGrid(system, 41)
    est = SosEstimator(degree=degree).estimate(system, np.zeros((1, 2)), grid)
    assert est.status == rc.Status.OK, est.message
    V = est.lyapunov

    def f(x):
        return system.f(x, np.zeros((len(x), 1)))

    decrease, boundary = _exact_level(V, f, 3.0)
    exact = min(decrease, boundary)
    sos = est.diagnostics["sos_level"]
    # sound on the exact polynomial model (never above), and tight (within 2 %)
    assert sos <= exact * (1 + 1e-4)
    assert sos >= 0.98 * exact
    # the grid certifier on the true loop confirms the model level; it may go up to the
    # next failing grid point (spacing 0.15 here), never far beyond
    assert 0.97 * exact <= est.level <= 1.15 * exact


# ----------------------------------------------------------------------------- symmetry
def _quadratic_drift_f(x, u):
    return -x + x * x + u  # x' = x (x - 1) at u = 0: not odd


def test_symmetry_detection():
    for name in rc.available_systems():
        assert is_odd_symmetric(rc.get_system(name)), name
        assert is_odd_symmetric(rc.get_system(name), discrete=True), name
    cubic = cubic_system()
    assert is_odd_symmetric(cubic)
    shifted = rc.ControlSystem(**{**_fields(cubic), "domain": ([-1.5], [1.2])})
    assert not is_odd_symmetric(shifted)  # odd dynamics, asymmetric box
    assert not is_odd_symmetric(_quadratic_drift())


def _fields(system):
    import dataclasses

    return {f.name: getattr(system, f.name) for f in dataclasses.fields(system) if f.init}


def _quadratic_drift():
    return rc.ControlSystem(**{**_fields(cubic_system()), "name": "quadratic_drift", "f": _quadratic_drift_f})


def test_asymmetric_system_gets_the_full_programs():
    # x' = -x + x^2 on [-1.5, 1.5]: dV/dt = 2 p x^2 (x - 1) vanishes at x = 1 only, so the
    # level of V = p x^2 is V(1) = p (the boundary cap V(-1.5) is larger). An even
    # reduction would drop the odd coefficients of the certificate and get it wrong.
    system = _quadratic_drift()
    grid = rc.StateGrid(system, 61)
    est = SosEstimator(degree=2, initial="lqr", iterations=0).estimate(system, [[0.0]], grid)
    assert est.status == rc.Status.OK, est.message
    assert est.diagnostics["symmetric"] is False
    p = float(est.lyapunov(np.array([[1.0]]))[0])
    assert est.diagnostics["sos_level"] == pytest.approx(p, rel=1e-4)


def test_symmetry_reduction_keeps_the_optimum():
    # the reduced programs (even V, split Gram matrices, no mirror region) have the
    # optimum of the full ones: same level for the same V, same sets after alternation
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 61)
    K = rc.lqr_gain(system) * np.array([[0.9, 1.1]])
    res = {}
    for sym in ("auto", "none"):
        est = SosEstimator(symmetry=sym, iterations=0).estimate(system, K, grid)
        alt = SosEstimator(symmetry=sym).estimate(system, K, grid)
        res[sym] = est, alt
    (e_auto, a_auto), (e_none, a_none) = res["auto"], res["none"]
    assert e_auto.diagnostics["symmetric"] and not e_none.diagnostics["symmetric"]
    assert e_auto.diagnostics["sos_level"] == pytest.approx(e_none.diagnostics["sos_level"], rel=1e-5)
    assert np.array_equal(e_auto.inside, e_none.inside)
    assert abs(a_auto.count - a_none.count) <= 0.005 * a_none.count
    assert a_auto.count > e_auto.count  # the alternation still helps
    # the reduced V is even: V(-x) = V(x)
    x = np.random.default_rng(3).uniform(-1, 1, (50, 2)) * system.scale
    assert np.allclose(a_auto.lyapunov(x), a_auto.lyapunov(-x), rtol=1e-12)


# ----------------------------------------------------------------------------- pendulum
@pytest.fixture(scope="module")
def pendulum():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 101)
    K = rc.lqr_gain(system)
    sampling = rc.get_estimator("sampling").estimate(system, K, grid)
    sdp = rc.get_estimator("quadratic_sdp").estimate(system, K, grid)
    sos = rc.get_estimator("sos").estimate(system, K, grid)
    return system, grid, K, sampling, sdp, sos


def test_sos_beats_sdp_on_pendulum(pendulum):
    system, grid, K, sampling, sdp, sos = pendulum
    assert sos.status == rc.Status.OK, sos.message
    assert sos.lyapunov.degree == 4
    # strictly more, from an iterate of the alternation (not the quadratic start):
    # measured 29 % vs 21 % of the grid
    assert sos.count >= 1.2 * sdp.count
    assert sos.diagnostics["iteration"] >= 1
    assert not (sos.inside & ~sampling.inside).any()


def test_sos_sound_in_simulation(pendulum):
    assert_sound(pendulum[5], pendulum[0], n=150, steps=2000)


@pytest.mark.parametrize("degree, decrease", [(2, "discrete"), (6, "continuous")])
def test_other_degrees_and_discrete_decrease(pendulum, degree, decrease):
    system, grid, K, sampling, sdp, _ = pendulum
    est = SosEstimator(degree=degree, decrease=decrease, iterations=1).estimate(system, K, grid)
    assert est.ok, est.message
    assert est.lyapunov.degree <= degree and est.diagnostics["decrease"] == decrease
    assert est.count >= sdp.count
    assert not (est.inside & ~sampling.inside).any()


def test_best_decrease_keeps_the_better(pendulum):
    system, grid, K, *_ = pendulum
    kw = dict(degree=2, iterations=1)
    both = SosEstimator(decrease="best", **kw).estimate(system, K, grid)
    one = [SosEstimator(decrease=d, **kw).estimate(system, K, grid).count for d in ("continuous", "discrete")]
    assert both.count == max(one)


def test_solver_failure_gives_failed_estimate(pendulum, monkeypatch):
    system, grid, K, *_ = pendulum

    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("simulated breakdown")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    est = SosEstimator(degree=2, iterations=0).estimate(system, K, grid)
    assert est.status == rc.Status.FAILED and est.count == 0 and not est.certified
    assert "simulated breakdown" in est.message


def test_no_positive_sos_level_reports_the_starting_certificate():
    # On many aircraft gains the starting V (quadratic_sdp's) decreases only
    # semidefinitely near the origin and the level program proves rho = 0: the estimate
    # is then the starting V's certificate on the true loop, never a failure below it.
    system = rc.get_system("aircraft_pitch")
    grid = rc.StateGrid(system, 15)
    K = np.array([[4.692, 38.065, 2.963]])
    sdp = rc.get_estimator("quadratic_sdp").estimate(system, K, grid)
    est = SosEstimator().estimate(system, K, grid)
    assert est.status == rc.Status.OK, est.message
    assert sdp.count > 0 and est.count >= sdp.count
    if np.isnan(est.diagnostics["sos_level"]):
        assert "starting V" in est.message and est.count == sdp.count


# ----------------------------------------------------------------------------- degrees
@pytest.mark.parametrize("name, factor", [("pendulum_a", (0.8, 1.2)), ("van_der_pol", (1.0, 1.0))])
def test_raising_the_degree_never_shrinks_the_set(name, factor):
    # the degree continuation: degree d starts from the best V of degrees 2 .. d-2 and
    # keeps the best certified iterate, so the counts are ordered at the same gain
    system = rc.get_system(name)
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system) * np.array([factor])
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    sdp = rc.get_estimator("quadratic_sdp").estimate(system, K, grid)
    est = {d: SosEstimator(degree=d, iterations=1).estimate(system, K, grid) for d in (2, 4, 6)}
    assert all(e.ok for e in est.values()), [e.message for e in est.values()]
    assert quad.count <= sdp.count <= est[2].count <= est[4].count <= est[6].count
    diag = {d: e.diagnostics for d, e in est.items()}
    assert diag[6]["continuation"] is True and diag[6]["degree_of_best"] in (2, 4, 6)
    # the degrees below run the same programs as the lower-degree estimators
    assert diag[6]["best_so_far"].startswith(diag[4]["best_so_far"] + " ")
    assert diag[4]["best_so_far"].startswith(diag[2]["best_so_far"] + " ")
    assert diag[6]["best_so_far"].endswith(f"6:{est[6].count}")
    assert est[6].lyapunov.degree <= 6


def test_without_continuation_only_the_asked_degree():
    system = rc.get_system("van_der_pol")
    grid = rc.StateGrid(system, 21)
    est = SosEstimator(degree=4, iterations=1, continuation=False).estimate(system, np.zeros((1, 2)), grid)
    assert est.ok and est.diagnostics["continuation"] is False
    assert est.diagnostics["best_so_far"] == f"4:{est.count}" and est.diagnostics["degree_of_best"] == 4


# ----------------------------------------------------------------------------- verified mode
@pytest.mark.parametrize(
    "name, K, points, degrees, candidate",
    [
        # degree 4's grid-best iterates prove 13 points: its degree-2 records and the start
        # must be proved too (degree 2 proves 227)
        ("vehicle_steering", [[0.32276134, 1.24800086]], 21, (2, 4), "sos"),
        # the iterates' decrease is only semidefinite at the origin, the start's quadratic_sdp
        # proves its strict candidate (55 points); on some CPUs (numpy's SIMD sin/cos differ
        # in the last bits) one iterate is proved too and ties with it: "sos" is kept then
        ("pendulum_b", [[13.37571839, 15.32136363]], 31, (2,), "strict"),
    ],
)
def test_verified_mode_keeps_the_promises(name, K, points, degrees, candidate):
    """In verified mode too the proved count is never below the starting quadratic_sdp's
    proved count, nor below a lower degree's."""
    system = rc.get_system(name)
    grid = rc.StateGrid(system, points)
    K = np.array(K)
    sdp = rc.get_estimator("quadratic_sdp", certifier="verified").estimate(system, K, grid)
    counts = [sdp.count]
    for d in degrees:
        est = SosEstimator(degree=d, certifier="verified").estimate(system, K, grid)
        assert est.ok and est.diagnostics["verified"] is True, est.message
        assert est.level <= est.diagnostics["grid_level"]
        assert np.array_equal(est.contains(grid.points), est.inside)
        counts.append(est.count)
    assert sdp.count > 0 and counts == sorted(counts), counts
    chosen = est.diagnostics["proved_candidate"]
    if chosen == "sos" and candidate != "sos":  # an iterate proved: the start must not beat it
        assert est.count >= sdp.count and est.lyapunov.degree == degrees[-1]
    else:
        assert chosen == candidate
    if chosen != "sos":  # the start's own proof: quadratic_sdp's V and set
        assert np.array_equal(est.inside, sdp.inside) and np.allclose(est.lyapunov.P, sdp.lyapunov.P)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(degree=3), "degree must be even"),
        (dict(degree=0), "degree must be an integer >= 2"),
        (dict(degree=4.0), "degree must be an integer"),
        (dict(decrease="both"), "unknown decrease"),
        (dict(initial="zero"), "unknown initial"),
        (dict(solver="MOSEK"), "unknown solver"),
        (dict(fallback_solver="OSQP"), "unknown fallback_solver"),
        (dict(iterations=-1), "iterations"),
        (dict(taylor_order=0), "taylor_order"),
        (dict(certifier="exact"), "unknown certifier"),
        (dict(symmetry="even"), "unknown symmetry"),
        (dict(continuation=1), "continuation must be a bool"),
    ],
)
def test_bad_hyperparameters(kwargs, word):
    with pytest.raises(ValueError, match=word):
        SosEstimator(**kwargs)


# the defaults run in tests/test_conformance.py; here a non-default setting
@parametrize_with_checks([SosEstimator(degree=2, decrease="discrete", initial="lqr", iterations=1)])
def test_conformance(estimator, check):
    check(estimator)


def test_unsupported_function_is_a_failed_estimate_naming_it():
    def f(x, u):
        return np.stack([x[..., 1], -np.sinh(x[..., 0]) - x[..., 1] + u[..., 0]], axis=-1)

    system = rc.ControlSystem("sinh_plant", f, ([-1.0, -1.0], [1.0, 1.0]), [2.0])
    est = rc.get_estimator("sos", initial="lqr").estimate(system, rc.lqr_gain(system), rc.StateGrid(system, 21))
    assert est.status == "failed" and est.count == 0
    assert "np.sinh" in est.message and "sinh_plant" in est.message
