import numpy as np
import pytest
import scipy.integrate

import roacompare as rc
from roacompare import plugin


def test_rk4_step_matches_accurate_integration():
    s = rc.get_system("pendulum_a")
    K = np.array([[3.0, 1.0]])
    cl = rc.ClosedLoop(s, K)
    x0 = np.array([0.3, -0.2])
    u = np.clip(-K @ x0, -1, 1)  # held over the step
    sol = scipy.integrate.solve_ivp(lambda t, x: s.f(x, u), (0, s.tau), x0, rtol=1e-12, atol=1e-14)
    assert np.allclose(cl.step(x0[None])[0], sol.y[:, -1], atol=1e-9)


def test_saturation_is_applied():
    s = rc.get_system("pendulum_a")
    cl = rc.ClosedLoop(s, [[100.0, 0.0]])
    assert np.allclose(cl.control(np.array([[0.5, 0.0], [-0.5, 0.0], [0.001, 0.0]])), [[-1.0], [1.0], [-0.1]])


def test_batched_gains_match_single():
    s = rc.get_system("vehicle_steering")
    X = np.random.default_rng(1).uniform(-1, 1, (50, 2))
    Ks = np.array([[[1.0, 2.0]], [[0.5, 0.1]], [[3.0, 3.0]]])
    batched = plugin.rk4_step(s, X[None], Ks[:, None])
    for g, K in enumerate(Ks):
        assert np.allclose(batched[g], rc.ClosedLoop(s, K).step(X), atol=0, rtol=0)


def test_simulate_and_substeps():
    s = rc.get_system("van_der_pol")
    cl = rc.ClosedLoop(s, [[0.0, 0.0]])
    traj = cl.simulate([0.5, 0.5], 200)
    assert traj.shape == (201, 1, 2)
    assert np.allclose(traj[0], [[0.5, 0.5]])
    fine = rc.ClosedLoop(s, [[0.0, 0.0]], substeps=10).simulate([0.5, 0.5], 200)
    assert np.allclose(traj, fine, atol=1e-7)  # RK4 is converged at tau = 0.01


@pytest.mark.parametrize(
    "bad, word",
    [
        ([1.0, 2.0, 3.0], "shape"),
        ([[1.0]], "shape"),
        ([[np.nan, 1.0]], "non-finite"),
        ([[1.0, np.inf]], "non-finite"),
        (["a", "b"], "numeric"),
    ],
)
def test_bad_gains(bad, word):
    with pytest.raises(ValueError, match=word):
        rc.ClosedLoop(rc.get_system("pendulum_a"), bad)


def test_bad_states_and_steps():
    cl = rc.ClosedLoop(rc.get_system("pendulum_a"), [[1.0, 1.0]])
    with pytest.raises(ValueError, match="NaN"):
        cl.simulate([[np.nan, 0.0]], 3)
    with pytest.raises(ValueError, match="shape"):
        cl.simulate([[0.0, 0.0, 0.0]], 3)
    with pytest.raises(ValueError, match="steps"):
        cl.simulate([[0.0, 0.0]], -1)


def test_stability_flag():
    s = rc.get_system("pendulum_a")
    assert rc.ClosedLoop(s, rc.lqr_gain(s)).is_stable
    assert not rc.ClosedLoop(s, [[0.0, 0.0]]).is_stable  # upright pendulum, no feedback


def _unheld(f):
    """The same model without its ``hold``: the integrator's four full calls per step."""
    return lambda x, u: f(x, u)


def test_vehicle_held_input_terms_give_the_same_steps_bit_for_bit():
    # the vehicle's model computes tan(delta) and the slip angle once per held step; the
    # steps must be those of calling the full model at every stage, on states, on
    # interval boxes (the verified mode) and with substeps (the audit)
    from roacompare.interval import Dual, Interval

    s = rc.get_system("vehicle_steering", a=1.2)
    assert callable(s.f.hold)
    rng = np.random.default_rng(7)
    X = rng.uniform(s.domain[0], s.domain[1], (400, 2))
    for K in ([[1.0, 2.0]], [[0.3, 9.0]], [[17.0, 0.5]]):  # unsaturated to saturated
        u = rc.ClosedLoop(s, K).control(X)
        for substeps in (1, 3):
            held = plugin.rk4_held(s.f, X, u, s.tau, substeps)
            full = plugin.rk4_held(_unheld(s.f), X, u, s.tau, substeps)
            assert np.array_equal(held, full)
        lo, hi = X[:50], X[:50] + 0.05
        with np.errstate(invalid="ignore"):  # as in the certifier: unbounded enclosures are legitimate
            box = Interval(lo, hi)
            ub = box @ (-np.asarray(K).T)
            a, b = plugin.rk4_held(s.f, box, ub, s.tau), plugin.rk4_held(_unheld(s.f), box, ub, s.tau)
            assert np.array_equal(a.lo, b.lo, equal_nan=True) and np.array_equal(a.hi, b.hi, equal_nan=True)
            d = Dual.variables(lo, hi)
            ud = d @ (-np.asarray(K).T)
            a, b = plugin.rk4_held(s.f, d, ud, s.tau), plugin.rk4_held(_unheld(s.f), d, ud, s.tau)
            assert np.array_equal(a.v.lo, b.v.lo, equal_nan=True) and np.array_equal(a.d.hi, b.d.hi, equal_nan=True)
    assert np.array_equal(s.f(X, u), s.f.hold(u)(X))


def test_a_models_hold_is_what_the_integrator_calls():
    import pickle

    calls = {"full": 0, "hold": 0, "inner": 0}

    def model(x, u, p):
        calls["full"] += 1
        return np.stack([x[..., 1], -p["k"] * x[..., 0] + np.tanh(u[..., 0])], -1)

    def hold(u, p):
        calls["hold"] += 1
        t = np.tanh(u[..., 0])

        def g(x):
            calls["inner"] += 1
            return np.stack([x[..., 1], -p["k"] * x[..., 0] + t], -1)

        return g

    model.hold = hold
    s = rc.ControlSystem("held", model, ([-1, -1], [1, 1]), [1.0], params={"k": 2.0})
    X = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    calls.update(full=0, hold=0, inner=0)
    x1 = rc.ClosedLoop(s, [[1.0, 1.0]], substeps=2).step(X)
    assert calls == {"full": 0, "hold": 1, "inner": 8}
    plain = rc.ControlSystem("plain", lambda x, u, p: model(x, u, p), ([-1, -1], [1, 1]), [1.0], params={"k": 2.0})
    assert not hasattr(plain.f, "hold")
    assert np.array_equal(rc.ClosedLoop(plain, [[1.0, 1.0]], substeps=2).step(X), x1)
    assert np.array_equal(
        rc.ClosedLoop(s.with_params(k=3.0), [[1.0, 1.0]]).step(X),
        rc.ClosedLoop(plain.with_params(k=3.0), [[1.0, 1.0]]).step(X),
    )
    # a model without parameters: f.hold(u) itself; and the built-in's bound model keeps
    # its hold through pickling
    s0 = rc.ControlSystem("held0", lambda x, u: model(x, u, {"k": 2.0}), ([-1, -1], [1, 1]), [1.0])
    s0.f.hold = lambda u: hold(u, {"k": 2.0})
    calls.update(full=0, hold=0, inner=0)
    assert np.array_equal(rc.ClosedLoop(s0, [[1.0, 1.0]], substeps=2).step(X), x1) and calls["full"] == 0
    v = rc.get_system("vehicle_steering")
    f = pickle.loads(pickle.dumps(v.f))
    u = rc.ClosedLoop(v, [[1.0, 2.0]]).control(X)
    assert callable(f.hold) and np.array_equal(plugin.rk4_held(f, X, u, v.tau), plugin.rk4_held(v.f, X, u, v.tau))


def test_a_models_hold_is_checked_when_the_system_is_built():
    def model(x, u):
        return np.stack([x[..., 1], -2.0 * x[..., 0] + np.tanh(u[..., 0])], -1)

    model.hold = 3.0  # not callable, without and with parameters
    with pytest.raises(ValueError, match="f.hold must be callable"):
        rc.ControlSystem("held", model, ([-1, -1], [1, 1]), [1.0])
    with pytest.raises(ValueError, match="f.hold must be callable"):
        rc.ControlSystem(
            "held", _with_hold(lambda x, u, p: model(x, u), 3.0), ([-1, -1], [1, 1]), [1.0], params={"k": 1.0}
        )
    # a hold that drops the input's term: not what f gives, refused with the state it differs at
    model.hold = lambda u: lambda x: np.stack([x[..., 1], -2.0 * x[..., 0]], -1)
    with pytest.raises(ValueError, match=r"f.hold\(u\)\(x\) must equal f\(x, u\)"):
        rc.ControlSystem("held", model, ([-1, -1], [1, 1]), [1.0])
    model.hold = lambda u: lambda x: np.stack([x[..., 1], -2.0 * x[..., 0] + np.tanh(u[..., 0])], -1)
    s = rc.ControlSystem("held", model, ([-1, -1], [1, 1]), [1.0])
    assert callable(s.f.hold)


def _with_hold(f, hold):
    f.hold = hold
    return f
