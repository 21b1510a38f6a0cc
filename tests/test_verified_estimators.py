"""Verified mode of quadratic_sdp and sos: proved levels against grid levels, the sos
enclosures against sampling, and an independent audit of every proved set by simulation
on a finer integrator."""

import numpy as np
import pytest

import roacompare as rc
from roacompare import plugin
from roacompare.compare import invariance, sample_inside

cp = pytest.importorskip("cvxpy")
from roacompare.estimators._poly import Poly, monomials  # noqa: E402
from roacompare.estimators.sos import _PolyLyapunov  # noqa: E402

RNG = np.random.default_rng(7)
#: Coarser than the default 251 per axis, for test speed (21 for the 3-state aircraft).
POINTS = {"pendulum_a": 101, "pendulum_b": 101, "vehicle_steering": 101, "aircraft_pitch": 21, "van_der_pol": 101}
_CACHE = {}


def _estimates(estimator, name):
    """Grid-mode and verified estimates of ``estimator`` at K_LQR (cached per module)."""
    key = (estimator, name)
    if key not in _CACHE:
        s = rc.get_system(name)
        K = rc.lqr_gain(s)
        grid = rc.StateGrid(s, POINTS[name])
        grid_est = rc.get_estimator(estimator, certifier="grid").estimate(s, K, grid)
        ver = rc.get_estimator(estimator, certifier="verified").estimate(s, K, grid)
        _CACHE[key] = (s, K, grid, grid_est, ver)
    return _CACHE[key]


def test_sos_upper_enclosures_are_those_of_enclose():
    """enclose_upper gives enclose's upper bounds bit for bit (narrow, mid and wide boxes,
    where only the lower bounds are refined), and the origin's component -- on the grid
    and for arbitrary states -- is the same with the hook as without it."""
    from roacompare.verify import origin_component as _origin_component

    for n in (2, 3):
        basis = monomials(n, 2, 4)
        V = _PolyLyapunov(Poly.from_coefs(basis, RNG.normal(size=len(basis))), RNG.uniform(0.3, 3.0, n))
        c = RNG.uniform(-2, 2, (600, n))
        w = RNG.uniform(0, 1, (600, n)) * RNG.choice([0.0, 1e-10, 1e-3, 0.1, 1.0], (600, 1))
        vlo, vhi = V.enclose(c - w, c + w)
        assert np.array_equal(V.enclose_upper(c - w, c + w), vhi)
        assert np.any(vlo > V._enclose(c - w, c + w, False)[0])  # the refinement it skips

    class Without:
        """The same V without the hook."""

        def __init__(self, V):
            self.V, self.enclose = V, V.enclose

        def __call__(self, x):
            return self.V(x)

    s, K, grid, _, ver = _estimates("sos", "aircraft_pitch")
    V, level = ver.lyapunov, ver.level
    below = V(grid.points) < level
    keep, member = _origin_component(V, grid, level, below)
    keep0, member0 = _origin_component(Without(V), grid, level, below)
    assert keep.sum() > 0 and np.array_equal(keep, keep0)
    lo, hi = s.domain
    x = lo + (hi - lo) * RNG.uniform(0, 1, (3000, s.n_states))
    assert member(x).any() and np.array_equal(member(x), member0(x))


def test_sos_enclosures_contain_sampled_values():
    """enclose / gradient_enclose / hessian_enclose of V(x) = p(x / scale) hold every
    sampled value (finite differences for the Hessian) on random boxes, points and zero
    widths included; grad V(0) is exactly 0."""
    for n in (2, 3):
        basis = monomials(n, 2, 4)
        V = _PolyLyapunov(Poly.from_coefs(basis, RNG.normal(size=len(basis))), RNG.uniform(0.3, 3.0, n))
        m = 800
        c = RNG.uniform(-2, 2, (m, n))
        w = RNG.uniform(0, 1, (m, n)) * RNG.choice([0.0, 1e-9, 1e-3, 0.1, 1.0], (m, 1))
        lo, hi = c - w, c + w
        vlo, vhi = V.enclose(lo, hi)
        glo, ghi = V.gradient_enclose(lo, hi)
        hlo, hhi = V.hessian_enclose(lo, hi)
        t = RNG.uniform(0, 1, (60, m, n))
        t[0], t[1] = 0.0, 1.0
        x = lo + t * (hi - lo)
        v = V(x)
        tol = 1e-12 * (1 + np.abs(v))  # the float evaluation of the samples rounds too
        assert np.all((vlo <= v + tol) & (v - tol <= vhi))
        g = V.gradient(x)
        tol = 1e-12 * (1 + np.abs(g))
        assert np.all((glo <= g + tol) & (g - tol <= ghi))
        e = 1e-6
        for j in range(n):
            ej = np.zeros(n)
            ej[j] = e
            fd = (V.gradient(x[:5] + ej) - V.gradient(x[:5] - ej)) / (2 * e)
            slack = 1e-5 * (1 + np.abs(fd))
            assert np.all((hlo[..., :, j] - slack <= fd) & (fd <= hhi[..., :, j] + slack))
        # tight on small boxes (the centred / second-order forms): close to the sampled
        # range, and far tighter than the natural interval extension
        from roacompare.interval import Interval

        small = (w.max(1) <= 1e-3) & (w.max(1) > 0)
        naive = V.poly.enclose(Interval(lo, hi) / V.scale)
        width = vhi - vlo
        assert np.all(width <= naive.hi - naive.lo + 1e-12 * (1 + np.abs(naive.hi)))
        assert np.median((width / (v.max(0) - v.min(0) + 1e-300))[small]) < 1.3
        assert np.median((width / (naive.hi - naive.lo))[small]) < 0.7
        z = np.zeros((1, n))
        gz = V.gradient_enclose(z, z)
        assert np.all(gz[0] == 0) and np.all(gz[1] == 0)


@pytest.mark.parametrize("estimator", ["quadratic_sdp", "sos"])
def test_proved_level_on_pendulum_a(estimator):
    s, K, grid, grid_est, ver = _estimates(estimator, "pendulum_a")
    d = ver.diagnostics
    assert ver.ok and d["verified"] is True
    assert d["grid_level"] == pytest.approx(grid_est.level, rel=1e-12)  # the same V was chosen
    target = 0.9 if estimator == "quadratic_sdp" else 0.8
    assert target * d["grid_level"] <= ver.level <= d["grid_level"]
    assert d["proofs"] >= 1 and d["cells_evaluated"] > 0
    assert not (ver.inside & ~grid_est.inside).any()


def _audit(est, system, K, n=100_000, steps=10, seed=0):
    """Simulate with RK4 at tau/10 (input held over tau): how many states of the proved
    set leave it ({V < c}) or the domain, checked after every step."""
    x = sample_inside(est, system, n, seed=seed, tries=200, oversample=4)
    assert len(x) == n
    left_set, left_domain, _ = invariance(system, K, est.lyapunov, est.level, x, steps=steps, substeps=10)
    return int(left_set.sum()), int(left_domain.sum())


@pytest.mark.parametrize("name", ["pendulum_a", "pendulum_b", "vehicle_steering", "aircraft_pitch", "van_der_pol"])
@pytest.mark.parametrize("estimator", ["quadratic_sdp", "sos"])
def test_audit_of_the_proved_sets(estimator, name):
    s, K, grid, grid_est, ver = _estimates(estimator, name)
    d = ver.diagnostics
    if estimator == "quadratic_sdp" and name == "aircraft_pitch":
        # the non-strict SDP's P has a decrease that is only semidefinite on the true RK4
        # loop (refuted at the origin); the strict candidate, or the regularized LQR
        # ellipsoid, is proved
        assert d["candidate"] in ("strict", "lqr")
    assert ver.ok and d["verified"] is True and ver.level > 0, (name, d)
    assert ver.level <= d["grid_level"]
    # within the grid-mode set of the same V (the verified mode may prove a runner-up
    # candidate, whose set is not the grid-mode estimate's)
    same_v_grid = ver.lyapunov(grid.points) < d["grid_level"]
    assert ver.count > 0 and not (ver.inside & ~same_v_grid).any()
    # the mask and the membership of arbitrary states agree on the grid points
    assert np.array_equal(ver.contains(grid.points), ver.inside)
    assert _audit(ver, s, K) == (0, 0)


def test_origin_box_is_proved_where_the_decrease_has_spread_eigenvalues():
    """The aircraft's decrease form at the origin has eigenvalues about -271, -0.068 and
    -0.0042 (sos, K_LQR): the negative-definiteness test of the interval matrix compared
    its radius with the smallest |eigenvalue| and proved a box of 1/128 grid spacing,
    where its congruence to about -I proves 1/4 (fewer cells around it to split). Every
    sampled state of the box decreases."""
    s, K, grid, _, ver = _estimates("sos", "aircraft_pitch")
    step = rc.ClosedLoop(s, K).step
    cert = rc.certify_lyapunov(ver.lyapunov, step, grid, mode="verified")
    assert cert.level == ver.level and cert.origin_box is not None
    lo, hi = cert.origin_box
    assert np.array_equal(lo, -hi) and np.all(hi >= 0.25 * np.asarray(grid.spacing))
    x = np.random.default_rng(3).uniform(-1.0, 1.0, (20_000, 3)) * hi
    x[:8] = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T * hi  # the corners
    V = ver.lyapunov
    assert np.all(V(step(x)) - V(x) < 0)


def test_strict_sdp_candidate_satisfies_its_margin():
    """decrease_margin: the strict SDP's P satisfies A_k^T P A_k <= (1 - delta) P at every
    LDI vertex (scaled coordinates, up to the solver's tolerance) where the non-strict
    optimum is only semidefinite somewhere; on aircraft_pitch in verified mode the
    non-strict P is refuted at the origin and a strict candidate is proved."""
    import itertools

    from roacompare.estimators.sdp import QuadraticSdpEstimator

    s = rc.get_system("aircraft_pitch")
    K = rc.lqr_gain(s)
    est = QuadraticSdpEstimator()
    delta = est.margin_of(s, K)
    Ad, Bd = s.discretization
    rho = np.abs(np.linalg.eigvals(Ad - Bd @ K)).max()
    assert delta == pytest.approx(0.05 * (1 - rho**2)) and delta > 0
    model = est._model(s)
    S = np.diag(s.scale)
    F = -np.linalg.solve(model.U, K) @ S

    def worst(P, margin):
        Py = S @ P @ S
        L = np.linalg.cholesky(Py)
        out = -np.inf
        for Ay, By in model.ldi(1.0):
            for d in itertools.product((0.0, 1.0), repeat=s.n_inputs):
                if not any(d):
                    continue  # the saturated vertices bound the auxiliary feedback, not -K x
                A = Ay + By @ np.diag(d) @ F
                G = np.linalg.solve(L, np.linalg.solve(L, (A.T @ Py @ A - (1 - margin) * Py).T).T)
                out = max(out, np.linalg.eigvalsh(0.5 * (G + G.T))[-1])
        return out

    P_s, _ = est.solve_sdp(s, K, 1.0, margin=delta)
    assert worst(P_s, delta) < 1e-6
    P0, _ = est.solve_sdp(s, K, 1.0)
    assert worst(P0, 0.0) > -delta / 10  # the non-strict optimum: some vertex nearly without decrease
    s, K, grid, grid_est, ver = _estimates("quadratic_sdp", "aircraft_pitch")
    assert ver.diagnostics["verified"] is True and ver.diagnostics["candidate"] == "strict"
    assert ver.diagnostics["decrease_margin"] == pytest.approx(delta)


@pytest.mark.parametrize("estimator", ["quadratic", "quadratic_sdp", "sos"])
def test_verify_budget_bounds_the_proof(estimator):
    """verify_budget: a bad value is refused naming it; a small budget evaluates at most
    that many boxes beyond the grid's own cells and proves a smaller level (limited by the
    budget), never a larger one."""
    with pytest.raises(ValueError, match="verify_budget"):
        rc.get_estimator(estimator, verify_budget=0)
    with pytest.raises(ValueError, match="verify_budget"):
        rc.get_estimator(estimator, verify_budget=2.5)
    s = rc.get_system("aircraft_pitch")
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s, 13)
    full = rc.get_estimator(estimator, certifier="verified").estimate(s, K, grid)
    small = rc.get_estimator(estimator, certifier="verified", verify_budget=2000).estimate(s, K, grid)
    assert full.diagnostics["verified"] and full.diagnostics["cells_evaluated"] > 2000
    assert small.diagnostics["cells_evaluated"] <= 2000 + 12**3
    assert small.diagnostics["limited_by"] == "budget"
    assert small.level < full.level and not (small.inside & ~full.inside).any()


def test_sos_search_is_handed_between_grid_and_verified_modes(monkeypatch):
    """The verified mode searches as the grid mode does: a verified estimate after a
    grid-mode one on the same gain reuses its search (plugin.ModeHandoff), with the same
    result as searching again; the same mode again searches again."""
    from roacompare.estimators import sos as module

    calls = []
    search = module.SosEstimator._search
    monkeypatch.setattr(
        module.SosEstimator, "_search", lambda self, *a: calls.append(self.certifier) or search(self, *a)
    )
    monkeypatch.setattr(module, "_SEARCHES", plugin.ModeHandoff())
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s, 41)
    a = rc.get_estimator("sos", iterations=0).estimate(s, K, grid)
    b = rc.get_estimator("sos", iterations=0, certifier="verified").estimate(s, K, grid)
    assert calls == ["grid"] and b.diagnostics["grid_level"] == a.level
    again = rc.get_estimator("sos", iterations=0).estimate(s, K, grid)
    assert calls == ["grid", "grid"] and np.array_equal(again.inside, a.inside)
    # another hyperparameter is another search; the budget is not part of the search
    rc.get_estimator("sos", iterations=0, degree=2, certifier="verified").estimate(s, K, grid)
    assert calls == ["grid", "grid", "verified"]
    monkeypatch.setattr(module, "_SEARCHES", plugin.ModeHandoff())
    searched = rc.get_estimator("sos", iterations=0, certifier="verified", verify_budget=5000).estimate(s, K, grid)
    assert calls[-1] == "verified" and searched.diagnostics["grid_level"] == a.level


def test_mode_handoff():
    h = plugin.ModeHandoff(limit=2)
    s = rc.get_system("pendulum_a")
    grid = rc.StateGrid(s, 11)
    est = rc.get_estimator("quadratic")
    k1 = h.key(est, s, rc.lqr_gain(s), grid)
    assert k1 == h.key(rc.get_estimator("quadratic", certifier="verified"), s, rc.lqr_gain(s), grid)
    assert k1 != h.key(est, s, 2 * rc.lqr_gain(s), grid)
    assert k1 != h.key(est, rc.get_system("pendulum_a", mass=0.2), rc.lqr_gain(s), grid)
    assert k1 != h.key(rc.get_estimator("quadratic", regularize=0.0), s, rc.lqr_gain(s), grid)
    h.put(k1, "grid", "search")
    assert h.get(k1, "verified") == "search" and h.get(k1, "grid") is None and h.get(k1, "lipschitz") is None
    h.put(("other",), "lipschitz", 1)  # outside the two modes: not stored
    assert len(h) == 1
    h.put(("a",), "grid", 1)
    h.put(("b",), "grid", 2)
    assert len(h) == 2 and h.get(k1, "verified") is None
    h.clear()
    assert len(h) == 0
