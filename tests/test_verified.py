"""The verified certifier: enclosures and proofs audited by simulation (the interval
arithmetic itself: tests/test_interval.py)."""

import numpy as np
import pytest

import roacompare as rc
from roacompare import plugin
from roacompare.compare import invariance
from roacompare.interval import Dual, Interval
from roacompare.testing import cubic_system
from roacompare.verify import VerificationUnavailable

RNG = np.random.default_rng(12)


@pytest.mark.parametrize("name", rc.available_systems())
def test_closed_loop_enclosures_on_the_benchmarks(name):
    """loop.step runs unchanged on Interval and Dual states; values and Jacobians enclose
    sampled successors and finite-difference Jacobians, saturation switches included."""
    s = rc.get_system(name)
    loop = rc.ClosedLoop(s, rc.lqr_gain(s))
    lo, hi = s.domain
    n = s.n_states
    xc = RNG.uniform(lo, hi, (600, n))
    w = (hi - lo) / 100 * RNG.uniform(0, 1, (600, 1))
    dual = loop.step(Dual.variables(xc - w, xc + w))
    pts = xc + w * RNG.uniform(-1, 1, (20, 600, n))
    nxt = loop.step(pts)
    assert np.all((dual.v.lo <= nxt) & (nxt <= dual.v.hi))
    e = 1e-7 * (hi - lo)
    J = np.stack(
        [
            (loop.step(pts[0] + e[j] * np.eye(n)[j]) - loop.step(pts[0] - e[j] * np.eye(n)[j])) / (2 * e[j])
            for j in range(n)
        ],
        axis=-1,
    )
    # finite differences straddling a saturation switch are averages of the one-sided
    # slopes, still inside the enclosure's hull
    assert np.mean((dual.d.lo - 1e-5 <= J) & (J <= dual.d.hi + 1e-5)) == 1.0
    z = loop.step(Interval(np.zeros((1, n))))
    assert np.all(z.lo == 0) and np.all(z.hi == 0)  # the equilibrium, exactly


def test_quadratic_form_gradient_enclosure():
    """quadratic_form's gradient enclosure holds sampled gradients, box corners included
    (interval.quadratic_range, its value enclosure: tests/test_interval.py)."""
    for n in (1, 2, 3):
        A = RNG.normal(size=(n, n))
        P = A @ A.T + 0.1 * np.eye(n)
        c = RNG.uniform(-2, 2, (300, n))
        w = RNG.uniform(0, 1, (300, n))
        lo, hi = c - w, c + w
        t = RNG.uniform(0, 1, (50, 300, n))
        t[0], t[1] = 0.0, 1.0
        x = np.clip(lo + t * (hi - lo), lo, hi)
        V = plugin.quadratic_form(P)
        glo, ghi = V.gradient_enclose(lo, hi)
        gx = V.gradient(x)
        assert np.all((glo <= gx) & (gx <= ghi))


def _quadratic(name, points=None):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s, points)
    est = rc.get_estimator("quadratic", certifier="verified").estimate(s, K, grid)
    return s, K, grid, est


@pytest.mark.parametrize("name", ["pendulum_a", "pendulum_b", "vehicle_steering", "van_der_pol"])
def test_verified_level_is_proved_close_to_the_grid_level(name):
    s, K, grid, est = _quadratic(name)
    d = est.diagnostics
    assert est.ok and d["verified"] is True
    assert 0.9 * d["grid_level"] <= est.level <= d["grid_level"]
    assert d["cells_evaluated"] > 0 and d["verify_time"] > 0
    grid_est = rc.get_estimator("quadratic").estimate(s, K, grid)
    assert not (est.inside & ~grid_est.inside).any()


def test_aircraft_lqr_cost_is_refuted_and_the_regularized_v_is_proved():
    """The LQR-cost weight of aircraft_pitch is only semidefinite: on the true RK4 loop
    x^T (M^T P M - P) x has a positive eigenvalue (about +5e-11, along the angle of
    attack), so no level of the LQR cost decreases at every state; verified mode proves
    nothing for it (regularize=0) and says why, where grid mode reports a level its grid
    points happen to pass. The default V (strict_cost_matrix: the RK4 Jacobian's
    Lyapunov equation with a positive definite right-hand side) is proved close to its
    grid level."""
    s = rc.get_system("aircraft_pitch")
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s)
    lqr = rc.get_estimator("quadratic", certifier="verified", regularize=0.0).estimate(s, K, grid)
    assert lqr.ok and lqr.level == 0.0 and lqr.count == 0
    assert lqr.diagnostics["verified"] is False and lqr.diagnostics["limited_by"] == "origin"
    assert lqr.diagnostics["grid_level"] > 0 and lqr.diagnostics["regularized"] is False
    est = rc.get_estimator("quadratic", certifier="verified").estimate(s, K, grid)
    d = est.diagnostics
    assert est.ok and d["verified"] is True and d["regularized"] is True
    assert 0.9 * d["grid_level"] <= est.level <= d["grid_level"] and est.count > 0
    assert _audit(s, K, est.lyapunov, est.level) == (0, 0)


@pytest.mark.parametrize("e, definite", [(0.5, True), (0.7, True), (1.0, False), (1.5, False)])
def test_negative_definiteness_of_an_interval_matrix_with_spread_eigenvalues(e, definite):
    """[[-100, x], [x, -0.01]] for every |x| <= e: negative definite exactly when
    e^2 < 1 (the determinant 1 - x^2). The test on the matrix itself compares the radius
    with 0.01 and proves none of them; its congruence to a centre of -I proves those
    with e < 1/sqrt(2) (Weyl's bound with the radius' Frobenius norm, sqrt(2) e) and never
    one that holds an indefinite (or singular) matrix."""
    from roacompare.verify import _negative_definite, _weyl_negative

    C = np.array([[-100.0, 0.0], [0.0, -0.01]])
    R = np.array([[0.0, e], [e, 0.0]])
    S = Interval(C - R, C + R)
    assert not _weyl_negative(S)
    assert bool(_negative_definite(S)) is definite
    # stacked with a definite well-conditioned one: decided per matrix
    both = Interval(np.stack([C - R, -np.eye(2) - 0.1]), np.stack([C + R, -np.eye(2) + 0.1]))
    assert _negative_definite(both).tolist() == [definite, True]
    # a non-finite bound decides nothing
    assert not _negative_definite(Interval(np.where(R > 0, -np.inf, C - R), C + R))


def test_strict_cost_matrix():
    """Nonsingular Q + K^T R K: the LQR cost itself. Singular (the aircraft): the Lyapunov
    equation of the RK4 closed loop's Jacobian M at the origin with the documented
    positive definite right-hand side, so M^T P M - P is negative definite, where the
    LQR cost's is not."""
    from roacompare.lqr import strict_cost_matrix

    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    P, reg = strict_cost_matrix(s, K)
    assert not reg and np.array_equal(P, rc.cost_matrix(s, K))
    s = rc.get_system("aircraft_pitch")
    K = rc.lqr_gain(s)
    n = s.n_states
    loop = rc.ClosedLoop(s, K)
    M = loop.step(Dual.variables(np.zeros((1, n)), np.zeros((1, n)))).d  # the true step's Jacobian at 0
    M = 0.5 * (M.lo + M.hi)[0]
    P0 = rc.cost_matrix(s, K)
    assert np.linalg.eigvalsh(M.T @ P0 @ M - P0)[-1] > 0  # the LQR cost does not decrease strictly
    P, reg = strict_cost_matrix(s, K, 1e-2)
    assert reg
    S = np.diag(s.scale)
    W = s.Q + K.T @ s.R @ K
    lam = np.linalg.eigvalsh(S @ W @ S)[-1]
    rhs = W + 1e-2 * lam * np.diag(1 / s.scale**2)
    assert np.allclose(M.T @ P @ M - P, -rhs, rtol=0, atol=1e-9 * np.abs(P).max())
    assert np.linalg.eigvalsh(S @ (M.T @ P @ M - P) @ S)[-1] < -0.5e-2 * lam
    P_off, reg = strict_cost_matrix(s, K, 0.0)
    assert not reg and np.array_equal(P_off, P0)


def _audit(system, K, V, c, n=100_000, steps=15, seed=0):
    """States uniform in {V < c} (rejection from the domain box), simulated with RK4 at
    tau/10, input held over tau: how many leave the set or the domain."""
    rng = np.random.default_rng(seed)
    lo, hi = system.domain
    parts, total = [], 0
    while total < n:
        x = rng.uniform(lo, hi, (2 * n, system.n_states))
        x = x[V(x) < c]
        parts.append(x)
        total += len(x)
    left_set, left_domain, _ = invariance(system, K, V, c, np.concatenate(parts)[:n], steps=steps, substeps=10)
    return int(left_set.sum()), int(left_domain.sum())


@pytest.mark.parametrize("name", ["pendulum_a", "pendulum_b", "vehicle_steering", "van_der_pol"])
def test_audit_of_the_verified_set(name):  # aircraft_pitch: in the test above
    s, K, grid, est = _quadratic(name)
    assert _audit(s, K, est.lyapunov, est.level) == (0, 0)


def test_grid_mode_is_unsound_between_coarse_grid_points_and_verified_mode_is_not():
    s, K, grid, est = _quadratic("vehicle_steering", 41)
    c_grid = est.diagnostics["grid_level"]
    left_set, _ = _audit(s, K, est.lyapunov, c_grid)
    assert left_set > 0  # grid mode's set is left by states between its grid points
    assert est.level < c_grid
    assert _audit(s, K, est.lyapunov, est.level) == (0, 0)


def test_user_system_and_budget():
    """A plug-in system gets verification from its own numpy f; a small budget gives a
    smaller proved level, never a claim."""
    s = cubic_system()  # x' = -x + x^3 + u, K = 0: ROA (-1, 1)
    loop = rc.ClosedLoop(s, np.zeros((1, 1)))
    V = plugin.quadratic_form(np.eye(1))
    grid = rc.StateGrid(s)
    cert = rc.certify_lyapunov(V, loop.step, grid, mode="verified")
    assert cert.verified and 0.999 < float(cert.level) < 1.0
    small = rc.certify_lyapunov(V, loop.step, grid, mode="verified", budget=40)
    assert 0 <= float(small.level) < float(cert.level) and small.limited_by == "budget"
    assert small.cells_evaluated <= 40 + 2 * len(grid.points)


def test_missing_hooks_and_unsupported_dynamics_are_clear_errors():
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    loop = rc.ClosedLoop(s, K)
    grid = rc.StateGrid(s, 21)
    P = rc.cost_matrix(s, K)

    def plain(x):
        return np.sum((x @ P) * x, axis=-1)

    with pytest.raises(VerificationUnavailable, match=r"V\.enclose\(lo, hi\)"):
        rc.certify_lyapunov(plain, loop.step, grid, mode="verified")
    with pytest.raises(ValueError, match="hessian_enclose"):
        plain.enclose = plain.gradient_enclose = lambda lo, hi: None
        rc.certify_lyapunov(plain, loop.step, grid, mode="verified")
    odd = rc.ControlSystem(
        "sinh",
        lambda x, u: np.stack([np.sinh(x[..., 0]) - 2 * x[..., 0] + u[..., 0]], -1),
        ([-1.0], [1.0]),
        [1.0],
        gain_range=([[0.0]], [[1.0]]),
    )
    V = plugin.quadratic_form(np.eye(1))
    with pytest.raises(VerificationUnavailable, match="sinh"):
        rc.certify_lyapunov(V, rc.ClosedLoop(odd, np.zeros((1, 1))).step, rc.StateGrid(odd, 21), mode="verified")


class _TwoWells:
    """A non-convex V on the line: V' = x (x^2 - 1.5^2) (x^2 - 2.5^2), so V rises to a
    barrier at |x| = 1.5 (V = 6.96), falls into wells at |x| = 2.5 (V = 1.64) and rises
    again (V = 4.8 at the faces +-2.8 of the box): {V < c} for c in (1.64, 6.96) has
    three components, the origin's and the two wells. Enclosures by natural interval
    extension (rigorous, loose), the value also by the mean-value form."""

    A, B = 8.5, 14.0625  # 1.5^2 + 2.5^2, 1.5^2 * 2.5^2

    def _v(self, x):
        return x**6 * (1 / 6) - x**4 * (self.A / 4) + x**2 * (self.B / 2)

    def _g(self, x):
        return x**5 - x**3 * self.A + x * self.B

    def __call__(self, x):
        return self._v(np.asarray(x, float)[..., 0])

    def enclose(self, lo, hi):
        X = Interval(lo, hi)[..., 0]
        c = 0.5 * (X.lo + X.hi)
        naive = self._v(X)
        mv = self._v(Interval(c)) + self._g(X) * (X - c)
        return np.maximum(naive.lo, mv.lo), np.minimum(naive.hi, mv.hi)

    def gradient_enclose(self, lo, hi):
        g = self._g(Interval(lo, hi))
        return g.lo, g.hi

    def hessian_enclose(self, lo, hi):
        X = Interval(lo, hi)
        h = X**4 * 5.0 - X**2 * (3 * self.A) + self.B
        return h.lo[..., None], h.hi[..., None]


def _toy_line():
    return rc.ControlSystem("toy_line", lambda x, u: -x + u, ([-2.8], [2.8]), [1.0], gain_range=([[0.0]], [[1.0]]))


@pytest.mark.parametrize("points", [251, 250])  # the origin on the grid, and between two points
def test_verified_front_end_keeps_only_the_origins_component(points):
    """A V that does not declare itself convex: the front end proves the level on all of
    {V < c} in the box, but reports (grid mask and membership of arbitrary states) only
    the component holding the origin, not the two wells at |x| = 2.5."""
    s = _toy_line()
    grid = rc.StateGrid(s, points)
    V = _TwoWells()

    def step(x):  # a contraction that jumps: it decreases V on the wells too
        return x * 0.1

    cert = rc.certify_lyapunov(V, step, grid, mode="verified")
    c = float(cert.level)
    assert cert.verified and 1.64 < c < 6.96 and cert.limited_by == "boundary"
    x = grid.points[:, 0]
    below = cert.values < c
    wells = below & (np.abs(x) > 1.5)
    origin = below & (np.abs(x) < 1.5)
    assert wells.sum() > 20 and origin.sum() > 20
    assert not (cert.inside & ~origin).any()  # no well point claimed
    assert cert.inside.sum() >= origin.sum() - 4  # loose enclosures lose a point or two per end
    assert cert.membership is not None
    # arbitrary states: in the origin's component only
    xs = RNG.uniform(-3.0, 3.0, (20_000, 1))
    m = cert.membership(xs)
    v = V(xs)
    assert not (m & ~((v < c) & (np.abs(xs[:, 0]) < 1.5))).any()
    assert m[(v < 0.9 * c) & (np.abs(xs[:, 0]) < 1.5)].all()
    assert not m[np.abs(xs[:, 0]) > 2.8].any()  # outside the domain
    assert np.array_equal(cert.membership(grid.points), cert.inside)
    # declared convex, the same V would be reported as all of {V < c}: the attribute is
    # what decides (a wrong declaration over-claims; the wells are not the origin's)
    V.convex = True
    lying = rc.certify_lyapunov(V, step, grid, mode="verified")
    assert lying.membership is None and np.array_equal(lying.inside, below)


def test_convex_quadratic_is_reported_whole_and_others_restricted():
    """quadratic_form declares convexity (P positive definite): the certificate's
    membership is None; the same V without the declaration gets
    the component restriction, which for a convex set loses at most the grid points
    that edges cannot join (none here)."""
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    grid = rc.StateGrid(s, 61)
    est = rc.get_estimator("quadratic", certifier="verified").estimate(s, K, grid)
    assert est.lyapunov.convex is True
    cert = rc.certify_lyapunov(est.lyapunov, rc.ClosedLoop(s, K).step, grid, mode="verified")
    assert cert.membership is None and np.array_equal(cert.inside, cert.values < cert.level)
    plain = plugin.quadratic_form(est.lyapunov.P)
    assert plain.convex is True  # quadratic_form declares it for a positive definite P
    assert plugin.quadratic_form(np.diag([1.0, 0.0])).convex is False
    plain.convex = False  # the same V, undeclared
    cert2 = rc.certify_lyapunov(plain, rc.ClosedLoop(s, K).step, grid, mode="verified")
    assert float(cert2.level) == float(cert.level) and cert2.membership is not None
    assert np.array_equal(cert2.inside, cert.inside)
    xs = RNG.uniform(s.domain[0], s.domain[1], (5000, 2))
    inner = plain(xs) < 0.9 * float(cert.level)
    m = cert2.membership(xs)
    # from the inside: never a state outside {V < c}, and nearly all well inside it (a
    # box from a state to its cell's corner may poke out of the ellipse)
    assert not m[plain(xs) >= float(cert.level)].any()
    assert m[inner].mean() > 0.99


def test_an_undecided_enclosure_proves_nothing():
    # V = sqrt(1 + x^T P x) - 1 whose hooks enclose sqrt of a range reaching below -1 as NaN
    # on the faces x2 = +-1: NaN compared false everywhere, so the containment check was
    # skipped (level 2.298 claimed, above min V = 2.248 on the face) and 198 cells were
    # dropped without a proof. A NaN bound is no bound now.
    from roacompare.interval import mat_vec

    s = rc.get_system("pendulum_a")
    loop = rc.ClosedLoop(s, rc.lqr_gain(s))
    P = np.asarray(rc.cost_matrix(s, loop.K), float)

    def V(x):
        x = np.asarray(x, float)
        return np.sqrt(1 + np.sum((x @ P) * x, -1)) - 1

    def parts(lo, hi):
        X = Interval(lo, hi)
        q = X[..., 0] * X[..., 0] * P[0, 0] + X[..., 0] * X[..., 1] * (2 * P[0, 1]) + X[..., 1] * X[..., 1] * P[1, 1]
        return X, np.sqrt(q + 1.0)

    def enclose(lo, hi):
        _, r = parts(lo, hi)
        v = r - 1.0
        return v.lo, v.hi

    def gradient_enclose(lo, hi):
        X, r = parts(lo, hi)
        G = mat_vec(Interval(P), X) / Interval(r.lo[..., None], r.hi[..., None])
        return G.lo, G.hi

    def hessian_enclose(lo, hi):
        X, r = parts(lo, hi)
        PX = mat_vec(Interval(P), X)
        r3 = r * r * r
        H = [[P[i, j] / r - PX[..., i] * PX[..., j] / r3 for j in range(2)] for i in range(2)]
        return tuple(
            np.stack([np.stack([getattr(H[i][j], b) for j in range(2)], -1) for i in range(2)], -2)
            for b in ("lo", "hi")
        )

    V.enclose, V.gradient_enclose, V.hessian_enclose = enclose, gradient_enclose, hessian_enclose
    with np.errstate(all="ignore"):
        assert np.isnan(enclose(np.array([[-1.0, 0.95]]), np.array([[1.0, 1.0]]))[0]).any()
        c = rc.certify_lyapunov(V, loop.step, rc.StateGrid(s, 41), mode="verified")
    t = np.linspace(-1, 1, 20001)
    face_min = min(V(np.stack([t, np.full_like(t, y)], -1)).min() for y in (-1.0, 1.0))
    assert float(c.level) <= face_min


def test_asymmetric_quadratic_forms():
    """A non-symmetric P: quadratic_form's hooks are those of its symmetric part."""
    P = np.array([[2.0, 1.0], [0.0, 2.0]])
    V = plugin.quadratic_form(P)
    x = np.array([[1.0, 1.0]])
    assert V(x)[0] == 5.0 and np.array_equal(V.P, [[2.0, 0.5], [0.5, 2.0]])
    lo, hi = V.enclose(x, x)
    assert lo[0] <= 5.0 <= hi[0]
    glo, ghi = V.gradient_enclose(x, x)
    assert np.all(glo <= [5.0, 5.0]) and np.all([5.0, 5.0] <= ghi)
    assert np.array_equal(V.hessian_enclose(x, x)[0][0], [[4.0, 1.0], [1.0, 4.0]])


@pytest.mark.parametrize("name", ["sos", "neural"])
def test_membership_does_not_flip_back_along_trajectories(name):
    # a verified estimate's membership of arbitrary states is its proof's: a state it
    # contains, whose V falls along its trajectory below the level, stays contained (the
    # proved component is invariant), near the level as well as deep inside
    if name == "neural":
        pytest.importorskip("torch")
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    est = rc.get_estimator(name, certifier="verified").estimate(s, K, rc.StateGrid(s, 101))
    assert est.ok and est.count > 0 and est.diagnostics["verified"]
    lo, hi = s.domain
    x = np.random.default_rng(3).uniform(lo, hi, (40_000, 2))
    x = x[est.contains(x)][:5000]
    near = est.lyapunov(x) > 0.97 * est.level
    assert len(x) == 5000 and near.sum() > 50  # states near the level are in the sample
    loop = rc.ClosedLoop(s, K)
    before = np.ones(len(x), bool)
    for _ in range(40):
        v0 = est.lyapunov(x)
        x = loop.step(x)
        v1 = est.lyapunov(x)
        now = est.contains(x)
        flips = before & ~now & (v1 < v0) & (v1 < est.level)
        assert not flips.any(), x[flips][:3]
        before = now
