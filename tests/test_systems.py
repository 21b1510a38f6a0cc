import math
import re

import numpy as np
import pytest

import roacompare as rc


def test_benchmark_list():
    assert rc.available_systems() == ["pendulum_a", "pendulum_b", "vehicle_steering", "aircraft_pitch", "van_der_pol"]


@pytest.mark.parametrize("name", rc.available_systems())
def test_shapes_and_documentation(name):
    s = rc.get_system(name)
    n, m = s.n_states, s.n_inputs
    x = np.random.default_rng(0).uniform(s.domain[0], s.domain[1], (7, n))
    u = np.zeros((7, m))
    assert s.f(x, u).shape == (7, n)
    assert s.f(x[None], u[None]).shape == (1, 7, n)  # leading dims broadcast
    assert np.allclose(s.f(np.zeros(n), np.zeros(m)), 0.0), "origin must be an equilibrium"
    assert s.gain_range[0].shape == (m, n) and s.Q.shape == (n, n) and s.R.shape == (m, m)
    assert set(s.param_docs) == set(s.params) and all(";" in d for d in s.param_docs.values())
    assert s.description
    with pytest.raises(ValueError):
        s.Q[0, 0] = 5.0  # frozen


@pytest.mark.parametrize("name", rc.available_systems())
def test_models_stack_their_columns_exactly_as_np_stack_in_every_dtype(name, monkeypatch):
    # the built-in models' direct copy of float columns against np.stack of the same
    # columns: the same values bit for bit, dtype and layout
    import roacompare.models as models

    s = rc.get_system(name)
    n, m = s.n_states, s.n_inputs
    rng = np.random.default_rng(1)
    cases = []
    for dtype, shape in ((np.float64, (9,)), (np.float32, (9,)), (np.float64, (3, 4))):
        x = rng.uniform(s.domain[0], s.domain[1], shape + (n,)).astype(dtype)
        u = rng.uniform(-1, 1, shape + (m,)).astype(dtype)
        cases.append((x, u, s.f(x, u)))
    monkeypatch.setattr(models, "_stack", lambda *c: np.stack(np.broadcast_arrays(*c), axis=-1))
    for x, u, fx in cases:
        ref = s.f(x, u)
        assert fx.dtype == ref.dtype == x.dtype and fx.flags.c_contiguous
        assert fx.shape == ref.shape and np.array_equal(fx, ref)
    monkeypatch.undo()
    # a scalar column (the fallback) still broadcasts
    assert np.array_equal(models._stack(np.arange(3.0), 0.0), [[0, 0], [1, 0], [2, 0]])


def test_pendulum_a_model_closed_form():
    s = rc.get_system("pendulum_a")
    m, l, b, g = 0.15, 0.5, 0.1, 9.81
    umax = m * g * l * math.sin(math.pi / 3)
    assert s.params["u_max"] == pytest.approx(0.6372, abs=1e-4)
    # theta = pi/4, omega = 1 rad/s, half torque
    x = np.array([[0.25, 1 / (2 * np.pi)]])
    acc = g / l * math.sin(math.pi / 4) - b / (m * l * l) * 1.0 + 0.5 * umax / (m * l * l)
    assert np.allclose(s.f(x, np.array([[0.5]])), [[1 / np.pi, acc / (2 * np.pi)]])
    A, B = s.linearization
    assert np.allclose(A, [[0, 2], [g / (2 * l), -b / (m * l * l)]], atol=1e-7)
    assert np.allclose(B, [[0], [umax / (m * l * l) / (2 * np.pi)]], atol=1e-7)


def test_vehicle_and_aircraft_linearizations():
    A, B = rc.get_system("vehicle_steering").linearization
    assert np.allclose(A, [[0, 1], [0, 0]], atol=1e-7) and np.allclose(B, [[0.5], [1]], atol=1e-7)
    A, B = rc.get_system("aircraft_pitch").linearization
    assert np.allclose(A, [[-0.313, 56.7, 0], [-0.0139, -0.426, 0], [0, 56.7, 0]], atol=1e-6)
    assert np.allclose(B[:, 0], [0.232, 0.0203, 0], atol=1e-8)


def test_zoh_discretization_matches_matrix_exponential():
    import scipy.linalg

    s = rc.get_system("pendulum_b")
    A, B = s.linearization
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * s.tau)
    Ad, Bd = s.discretization
    assert np.allclose(Ad, E[:n, :n], atol=1e-12) and np.allclose(Bd, E[:n, n:], atol=1e-12)


def test_overrides_keep_torque_limit():
    base = rc.get_system("pendulum_a")
    heavy = rc.get_system("pendulum_a", mass=0.4)
    assert heavy.params["mass"] == 0.4
    assert heavy.params["u_max"] == base.params["u_max"]
    x = np.array([[0.1, 0.0]])
    # heavier pendulum, same torque: less angular acceleration from the input
    du_base = base.f(x, np.array([[1.0]])) - base.f(x, np.array([[0.0]]))
    du_heavy = heavy.f(x, np.array([[1.0]])) - heavy.f(x, np.array([[0.0]]))
    assert du_heavy[0, 1] == pytest.approx(du_base[0, 1] * 0.15 / 0.4)
    assert base.with_params(mass=0.4).params == heavy.params


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"name": "pendulum_c"}, "unknown system"),
        ({"name": "pendulum_a", "massa": 1.0}, "no parameter 'massa'"),
        ({"name": "pendulum_a", "mass": float("nan")}, "finite"),
        ({"name": "pendulum_a", "mass": "heavy"}, "finite"),
    ],
)
def test_bad_benchmark_requests(kwargs, word):
    with pytest.raises(ValueError, match=word):
        rc.get_system(**kwargs)


def test_custom_system_validation():
    f = lambda x, u: x  # noqa: E731
    with pytest.raises(ValueError, match="contain the origin"):
        rc.ControlSystem("bad", f, ([1.0], [2.0]), [1.0], gain_range=([[0.0]], [[1.0]]))
    with pytest.raises(ValueError, match="positive finite limit"):
        rc.ControlSystem("bad", f, ([-1.0], [1.0]), [0.0], gain_range=([[0.0]], [[1.0]]))
    with pytest.raises(ValueError, match="equilibrium"):
        rc.ControlSystem("bad", lambda x, u: x + 1.0, ([-1.0], [1.0]), [1.0], gain_range=([[0.0]], [[1.0]]))
    with pytest.raises(ValueError, match=r"must return shape \(\.\.\., 2\)"):
        rc.ControlSystem("bad", lambda x, u: x[..., :1], ([-1.0, -1.0], [1.0, 1.0]), [1.0])


@pytest.mark.parametrize("name", rc.available_systems()[:5])
def test_lqr_gain_agrees_with_python_control(name):
    control = pytest.importorskip("control")
    s = rc.get_system(name)
    Ad, Bd = s.discretization
    K, _, _ = control.dlqr(Ad, Bd, s.Q, s.R)
    assert np.allclose(rc.lqr_gain(s), K, rtol=1e-7, atol=1e-9)
    d = s.to_statespace(discrete=True)
    assert d.dt == s.tau and np.allclose(d.A, Ad) and np.allclose(d.B, Bd)
    c = s.to_statespace()
    assert c.dt == 0 and np.allclose(c.A, s.linearization[0])


def test_from_statespace_continuous_and_discrete():
    control = pytest.importorskip("control")
    A, B = np.array([[0.0, 1.0], [2.0, -0.5]]), np.array([[0.0], [1.0]])
    ct = control.ss(A, B, np.eye(2), np.zeros((2, 1)))
    sys_c = rc.ControlSystem.from_statespace(ct, domain=([-1, -2], [1, 2]), u_max=[3.0], name="lin")
    assert np.allclose(sys_c.linearization[0], A, atol=1e-7) and np.allclose(sys_c.linearization[1], B, atol=1e-7)
    x, u = np.array([[0.3, -0.2]]), np.array([[0.7]])
    assert np.allclose(sys_c.f(x, u), x @ A.T + u @ B.T)
    # a discrete plant with its own sampling time: LQR sees exactly its (A, B)
    dt = control.c2d(ct, 0.05)
    sys_d = rc.ControlSystem.from_statespace(dt, domain=([-1, -2], [1, 2]), u_max=[3.0], name="lin_d")
    assert sys_d.tau == 0.05
    Ad, Bd = sys_d.discretization
    assert np.allclose(Ad, dt.A, atol=1e-10) and np.allclose(Bd, dt.B, atol=1e-10)
    K, _, _ = control.dlqr(dt.A, dt.B, np.eye(2), np.eye(1))
    assert np.allclose(rc.lqr_gain(sys_d), K, atol=1e-7)
    # the closed loop's RK4 step reproduces the discrete plant (input inside the limits)
    step = rc.ClosedLoop(sys_d, K).step(np.array([[0.01, 0.02]]))
    assert np.allclose(step, np.array([[0.01, 0.02]]) @ (dt.A - dt.B @ K).T, rtol=1e-6)


def test_parameters_outside_their_range_are_refused_with_name_and_range():
    with pytest.raises(ValueError, match=r"'mass' of 'pendulum_a' must be in \(0, inf\] kg"):
        rc.get_system("pendulum_a", mass=-0.1)
    with pytest.raises(ValueError, match="'length'"):
        rc.get_system("pendulum_b", length=0.0)
    with pytest.raises(ValueError, match="'delta_max'"):
        rc.get_system("vehicle_steering", delta_max=2.0)


def test_user_system_with_defaults_and_parameters():
    def f(x, u, p):
        return np.stack([x[..., 1], p["k"] * np.sin(x[..., 0]) - x[..., 1] + u[..., 0]], axis=-1)

    s = rc.ControlSystem(
        "mine", f, ([-2.0, -3.0], [2.0, 3.0]), [2.0], params={"k": rc.Param(1.0, "1/s^2", "stiffness", positive=True)}
    )
    assert np.array_equal(s.Q, np.eye(2)) and np.array_equal(s.R, np.eye(1)) and s.points_per_dim == 251
    K = rc.lqr_gain(s)
    lo, hi = s.gain_range  # K_LQR +- max(|K_LQR|, 1)
    assert np.allclose(hi - K, np.maximum(np.abs(K), 1.0)) and np.allclose(K - lo, hi - K)
    assert s.hint("horizon") == rc.systems.HINTS["horizon"][0]
    t = s.with_params(k=2.0)
    assert t.params == {"k": 2.0} and t.f(np.array([[0.5, 0.0]]), np.zeros((1, 1)))[0, 1] == pytest.approx(
        2.0 * np.sin(0.5)
    )
    with pytest.raises(ValueError, match="'k' of 'mine' must be in"):
        s.with_params(k=-1.0)
    with pytest.raises(ValueError, match="no parameter 'kk'"):
        s.with_params(kk=1.0)
    est = rc.get_estimator("quadratic").estimate(s, K, rc.StateGrid(s, 41))
    assert est.ok and est.count > 0
    r = rc.synthesize(
        s, "quadratic", objective="K_max", particles=4, seed=0, grid=rc.StateGrid(s, 31), max_iter=2, patience=2
    )
    assert r.count >= r.count_lqr > 0


def test_register_system_in_process(monkeypatch):
    from roacompare import registry

    monkeypatch.setattr(registry, "_SYSTEMS", registry._SYSTEMS.copy())

    def toy(**params):
        return rc.ControlSystem("toy_sys", lambda x, u: -x + u, ([-1.0], [1.0]), [1.0])

    rc.register_system("toy_sys", toy)
    assert "toy_sys" in rc.available_systems()
    assert rc.get_system("toy_sys").name == "toy_sys"
    with pytest.raises(ValueError, match="already registered"):
        rc.register_system("toy_sys", lambda **p: None)
    with pytest.raises(ValueError, match="unknown system 'nope'"):
        rc.get_system("nope")


def test_largest_recoverable_angle_from_rest_is_where_the_torque_limit_meets_gravity():
    # fig1's extra initial state 0.3333 pi: some gain of the range recovers from it; from
    # 0.34 pi (m g l sin(theta0) = 0.645 N m > u_max = 0.637 N m) none does.
    s = rc.get_system("pendulum_a")
    lo, hi = s.gain_range
    rng = np.random.default_rng(1)
    Ks = np.concatenate([[[[10.0, 5.0]], [[10.0, 1.0]], [[7.26, 2.55]]], lo + (hi - lo) * rng.random((60, 1, 2))])

    def recovers(K, th):
        tr = rc.ClosedLoop(s, K).simulate([th, 0.0], 3000)
        return bool(np.all(np.abs(tr[:, 0]) <= 1) and np.linalg.norm(tr[-1]) < 0.02)

    assert recovers(Ks[0], 0.3333)
    assert not any(recovers(K, 0.34) for K in Ks if rc.ClosedLoop(s, K).is_stable)
    p = s.params
    assert p["mass"] * p["gravity"] * p["length"] * np.sin(np.pi / 3) == pytest.approx(p["u_max"])


def test_system_key_identifies_the_closed_loop_data():
    # the key of in-process caches (reference simulations, estimator searches): equal for
    # equal systems, different where the dynamics, a parameter or a weight differs
    a, b = rc.get_system("pendulum_a"), rc.get_system("pendulum_a")
    assert a.key() == b.key() and hash(a.key()) == hash(b.key())
    assert a.key() != rc.get_system("pendulum_a", mass=0.2).key()
    assert a.key() != rc.get_system("pendulum_b").key()
    lo, hi = a.domain
    same = rc.ControlSystem("pendulum_a", a.f, domain=(lo, hi), u_max=a.u_max)
    heavier_q = rc.ControlSystem("pendulum_a", a.f, domain=(lo, hi), u_max=a.u_max, Q=2 * np.eye(2))
    assert same.key() != heavier_q.key()


@pytest.mark.parametrize(
    "kw, word",
    [
        ({"R": [[-1.0]]}, "R must be symmetric positive definite"),
        ({"R": [[0.0]]}, "R must be"),
        ({"Q": [[1.0, 2.0], [0.0, 1.0]]}, "Q must be symmetric"),
        ({"Q": [[1.0, 0.0], [0.0, -1.0]]}, "Q must be symmetric positive semidefinite"),
        ({"Q": [[1.0, 0.0], [0.0, float("nan")]]}, "finite"),
    ],
)
def test_lqr_weights_must_define_a_cost(kw, word):
    # with R = [[-1]] lqr_gain returned a gain that a nearby gain beat on J: not a cost
    f = lambda x, u: np.stack([x[..., 1], u[..., 0]], -1)  # noqa: E731
    with pytest.raises(ValueError, match=word):
        rc.ControlSystem("double_integrator", f, ([-1, -1], [1, 1]), [1.0], **kw)
    rc.ControlSystem("double_integrator", f, ([-1, -1], [1, 1]), [1.0], Q=[[1.0, 0.0], [0.0, 0.0]])  # PSD Q is fine


def _decay(x, u):
    return -x + u


@pytest.mark.parametrize(
    "hints, word",
    [
        ({"horizn": 10}, "unknown hint 'horizn'; known hints: horizon, converge_radius, neural_horizon"),
        ({"horizon": 2.5}, "hint 'horizon' must be a positive integer (steps of tau), got 2.5"),
        ({"horizon": True}, "hint 'horizon' must be a positive integer (steps of tau), got True"),
        ({"horizon": 0}, "hint 'horizon' must be a positive integer"),
        ({"horizon": "500"}, "hint 'horizon' must be a positive integer"),
        ({"neural_horizon": -3}, "hint 'neural_horizon' must be a positive integer"),
        ({"converge_radius": -1.0}, "hint 'converge_radius' must be a positive finite number, got -1.0"),
        ({"converge_radius": 0.0}, "hint 'converge_radius' must be a positive finite number"),
        ({"converge_radius": math.inf}, "hint 'converge_radius' must be a positive finite number"),
        ({"converge_radius": False}, "hint 'converge_radius' must be a positive finite number"),
        ({".depth": 3}, "unknown hint '.depth'"),
        ({"my_estimator.": 3}, "unknown hint 'my_estimator.'"),
        ([("horizon", 10)], "hints must be a mapping"),
    ],
)
def test_bad_hints_are_refused_with_their_name(hints, word):
    with pytest.raises(ValueError, match=re.escape(f"system 'decay': {word}")):
        rc.ControlSystem("decay", _decay, ([-1.0], [1.0]), [1.0], hints=hints)


def test_hints_known_checked_and_plugin_namespaced():
    assert set(rc.systems._HINT_VALUES) == set(rc.systems.HINTS)
    s = rc.ControlSystem(
        "decay",
        _decay,
        ([-1.0], [1.0]),
        [1.0],
        hints={"horizon": np.int64(700), "converge_radius": 1, "my_estimator.depth": [1, 2]},
    )
    assert s.hint("horizon") == 700 and type(s.hint("horizon")) is int
    assert s.hint("converge_radius") == 1.0 and type(s.hint("converge_radius")) is float
    assert s.hint("neural_horizon") == rc.systems.HINTS["neural_horizon"][0]
    # a plug-in estimator's own hint: stored as given, read with its own fallback
    assert s.hint("my_estimator.depth", 5) == [1, 2] and s.hint("other.depth", 5) == 5
    assert s.with_params().hints == s.hints
    for name in rc.available_systems():  # the built-in benchmarks' hints are all valid
        assert set(rc.get_system(name).hints) <= set(rc.systems.HINTS)
