import numpy as np
import pytest

import roacompare as rc
from roacompare import plugin
from roacompare.testing import assert_sound, cubic_system


def _cubic(n=61):
    s = cubic_system()
    g = rc.StateGrid(s, n)
    x = g.points[:, 0]
    return s, g, x


def test_grid_mode_level_is_first_failing_value():
    s, g, x = _cubic()
    V = x**2
    xn = plugin.rk4_step(s, g.points, np.zeros((1, 1)))[:, 0]
    cert = rc.certify_values(V, xn**2, g)
    # decrease fails first at |x| = 1 (equilibrium: dV = 0)
    assert cert.level == pytest.approx(1.0)
    assert np.array_equal(cert.inside, np.abs(x) < 1 - 1e-12)
    assert cert.limited_by == "decrease"


def test_containment_and_clipped_semantics():
    s, g, x = _cubic()
    V = x**2
    Vn = 0.5 * V  # decreasing everywhere
    cert = rc.certify_values(V, Vn, g)
    assert cert.level == pytest.approx(1.5**2) and cert.limited_by == "boundary"
    assert not cert.inside[g.boundary].any()
    clipped = rc.certify_values(V, Vn, g, mode="clipped")
    assert clipped.inside.all() and clipped.limited_by == "none"


def test_rounding_noise_at_an_equilibrium_is_not_a_decrease():
    # x = +-1 is an equilibrium: V(Phi(x)) = V(x) exactly, but evaluated another way it
    # can come out a few ulps lower. That must not certify the equilibrium; a real
    # decrease (relative 1e-9 here) still counts.
    s, g, x = _cubic()
    V = x**2
    Vn = 0.5 * V
    eq = np.flatnonzero(np.abs(np.abs(x) - 1) < 1e-12)
    Vn[eq] = V[eq] * (1 - 4e-16)
    assert rc.certify_values(V, Vn, g).level == pytest.approx(1.0)
    Vn[eq] = V[eq] * (1 - 1e-9)
    assert rc.certify_values(V, Vn, g).level == pytest.approx(1.5**2)
    assert rc.certify_values(V, Vn, g, mode="clipped").inside.all()


def test_nan_next_values_count_as_failures():
    s, g, x = _cubic()
    V = x**2
    Vn = 0.5 * V
    Vn[np.argmin(np.abs(x - 0.5))] = np.nan
    assert rc.certify_values(V, Vn, g).level == pytest.approx(0.25)
    with pytest.raises(ValueError, match="NaN"):
        rc.certify_values(np.full_like(V, np.nan), Vn, g)


def test_batch_matches_single_and_shape_errors():
    s, g, x = _cubic()
    Vs = np.stack([x**2, 2 * x**2 + x**4])
    Vn = np.stack([0.9 * Vs[0], Vs[1] - 0.1 * (np.abs(x) < 0.7) + 0.1 * (np.abs(x) >= 0.7)])
    batch = rc.certify_values(Vs, Vn, g)
    for i in range(2):
        single = rc.certify_values(Vs[i], Vn[i], g)
        assert batch.level[i] == single.level and np.array_equal(batch.inside[i], single.inside)
    with pytest.raises(ValueError, match="grid size"):
        rc.certify_values(Vs[:, :10], Vn[:, :10], g)
    with pytest.raises(ValueError, match="mode"):
        rc.certify_values(Vs, Vn, g, mode="exact")


@pytest.mark.parametrize("name", ["pendulum_a", "pendulum_b", "vehicle_steering", "van_der_pol"])
def test_lipschitz_mode_is_inside_grid_mode_and_sound_between_points(name):
    s = rc.get_system(name)
    K = rc.lqr_gain(s)
    g = rc.StateGrid(s, 101)
    grid_est = rc.get_estimator("quadratic").estimate(s, K, g)
    lip = rc.get_estimator("quadratic", certifier="lipschitz").estimate(s, K, g)
    assert 0 < lip.level <= grid_est.level
    assert not (lip.inside & ~grid_est.inside).any()
    assert lip.count > 0.4 * grid_est.count  # local constants keep it useful (0.41 on pendulum_b)
    assert_sound(lip, s, n=200, steps=3000, substeps=10, invariant=True)  # sound between grid points


def test_verified_mode_needs_the_function_and_the_loop():
    s, g, x = _cubic()
    from roacompare.certify import MODES

    assert "verified" in MODES
    with pytest.raises(ValueError, match="certify_lyapunov"):
        rc.certify_values(x**2, 0.5 * x**2, g, mode="verified")


def test_even_v_with_odd_successors_declared_or_tested():
    # An even V on a symmetric grid is evaluated on half of it; with successors that are
    # odd bit for bit V(Phi(x)) is mirrored too. ``odd`` declares what would be tested:
    # declared True, False or left to the test, the certificate is the same (False
    # evaluates V at every successor), and V is called on fewer states when mirroring.
    s, g, x = _cubic(61)
    K = np.array([[2.0]])
    succ = plugin.rk4_step(s, g.points, K)
    assert np.array_equal(succ[::-1], -succ)
    calls = []

    def V(z):
        calls.append(len(z))
        return z[:, 0] ** 2

    certs, evaluated = {}, {}
    for odd in (None, True, False):
        calls.clear()
        certs[odd] = rc.certify_lyapunov(V, None, g, successors=succ, even=True, odd=odd)
        evaluated[odd] = sum(calls)
    for odd in (True, False):
        assert certs[odd].level == certs[None].level
        assert np.array_equal(certs[odd].inside, certs[None].inside)
    assert evaluated[True] == evaluated[None] < evaluated[False]
    with pytest.raises(ValueError, match="odd must be"):
        rc.certify_lyapunov(V, None, g, successors=succ, even=True, odd="yes")


def test_a_v_not_positive_away_from_the_origin_certifies_nothing():
    # A V that dips to <= 0 away from the origin is not a Lyapunov function: that point
    # lies in every {V < c}, c > 0. It used to pass unchecked (grid mode: level -275 with
    # three points near the dip "inside", lipschitz: level 0 with seven inside).
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    loop = rc.ClosedLoop(s, K)
    Vq = plugin.quadratic_form(rc.cost_matrix(s, K))
    a = np.array([0.9, 0.9])
    dip = 2 * Vq(a[None])[0]

    def V(x):
        return Vq(x) - dip * np.exp(-np.sum(((np.asarray(x) - a) / 0.15) ** 2, -1))

    g = rc.StateGrid(s, 21)
    for mode in ("grid", "lipschitz", "clipped"):
        c = rc.certify_lyapunov(V, loop.step, g, mode=mode, gradient=None)
        assert float(c.level) == 0.0 and not c.inside.any(), mode
    ok = rc.certify_lyapunov(Vq, loop.step, g, mode="grid")  # the same V without the dip
    assert ok.level > 0 and ok.inside.sum() > 1


def test_front_end_names_malformed_closed_loop_input():
    s = rc.get_system("pendulum_a")
    K = rc.lqr_gain(s)
    loop = rc.ClosedLoop(s, K)
    V = plugin.quadratic_form(rc.cost_matrix(s, K))
    g = rc.StateGrid(s, 21)
    Xn = loop.step(g.points)
    with pytest.raises(ValueError, match=r"successors must be .*441, 2.*\(438, 2\)"):
        rc.certify_lyapunov(V, None, g, successors=Xn[:438])  # silently accepted before
    with pytest.raises(ValueError, match="successors must be"):
        rc.certify_lyapunov(V, None, g, successors=Xn.T)  # an IndexError before
    with pytest.raises(ValueError, match="needs the closed loop"):
        rc.certify_lyapunov(V, None, g)  # a TypeError before
    with pytest.raises(ValueError, match="gradient must return grad V"):
        rc.certify_lyapunov(V, loop.step, g, mode="lipschitz", gradient=lambda x: np.ones(len(x)))  # reshape error
    with pytest.raises(ValueError, match="rtol"):
        rc.certify_lyapunov(V, loop.step, g, rtol=float("nan"))
    with pytest.raises(ValueError, match="max_depth"):
        rc.certify_lyapunov(V, loop.step, g, mode="verified", max_depth=-1)  # level 0 before
    ok = rc.certify_lyapunov(V, None, g, successors=Xn)
    assert ok.level == rc.certify_lyapunov(V, loop.step, g).level > 0


@pytest.mark.parametrize("domain, points", [(([-1.0, -4.0], [2.0, 4.0]), 41), (([-2.0, -4.0], [2.0, 4.0]), 40)])
def test_lipschitz_mode_with_the_origin_between_grid_points(domain, points):
    # An asymmetric domain or an even number of points per axis leaves the origin off the
    # grid: the mode certified nothing there (its ratio test needed an origin grid point),
    # where the grid mode certifies most of the set. H is now fitted around the origin.
    def f(x, u):
        return np.stack([x[..., 1], 4.0 * np.sin(x[..., 0]) - x[..., 1] + u[..., 0]], axis=-1)

    s = rc.ControlSystem("offgrid", f, domain, [3.0])
    loop = rc.ClosedLoop(s, rc.lqr_gain(s))
    V = plugin.quadratic_form(rc.cost_matrix(s, loop.K))
    grid = rc.StateGrid(s, points)
    assert grid.origin_index is None
    c = rc.certify_lyapunov(V, loop.step, grid, mode="lipschitz", gradient=V.gradient)
    g = rc.certify_lyapunov(V, loop.step, grid, mode="grid")
    assert 0.25 * g.inside.sum() < c.inside.sum() <= g.inside.sum()
    X = np.random.default_rng(1).uniform(*s.domain, (200000, 2))
    X = X[V(X) < float(c.level)][:500]
    assert len(X) == 500 and (V(loop.step(X)) < V(X)).all()
    x, ok = X.copy(), np.ones(len(X), bool)
    for _ in range(3000):
        x = loop.step(x)
        ok &= s.in_domain(x)
    assert (ok & (np.linalg.norm(x, axis=1) < 1e-3)).all()


def test_lipschitz_mode_covers_the_cells_near_the_origin_too():
    # The review's counterexample: the mode's old "linear region" was checked at grid
    # points only, and on 11 points per axis held the grid mode's whole set (level 25813),
    # 469 of 2000 sampled states in it ending at pendulum_b's saturated equilibrium. Every
    # sampled state of the certified set now decreases and converges.
    s = rc.get_system("pendulum_b")
    loop = rc.ClosedLoop(s, [[14.711, -0.227]])
    V = plugin.quadratic_form(rc.cost_matrix(s, loop.K))
    for points in (11, 101):
        c = rc.certify_lyapunov(V, loop.step, rc.StateGrid(s, points), mode="lipschitz", gradient=V.gradient)
        assert float(c.level) < 25813.0
        X = np.random.default_rng(0).uniform(*s.domain, (200000, 2))
        X = X[V(X) < float(c.level)][:500]
        if points == 101:
            assert len(X) == 500
        assert (V(loop.step(X)) < V(X)).all()
        x, ok = X.copy(), np.ones(len(X), bool)
        for _ in range(5000):
            x = loop.step(x)
            ok &= s.in_domain(x)
        assert (ok & (np.linalg.norm(x, axis=1) < 1e-3)).all()
