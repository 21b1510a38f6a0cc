import math

import numpy as np
import pytest

import roacompare as rc


def test_benchmark_list():
    assert rc.benchmarks() == ["pendulum_a", "pendulum_b", "vehicle_steering", "aircraft_pitch",
                               "van_der_pol"]


@pytest.mark.parametrize("name", rc.benchmarks())
def test_shapes_and_documentation(name):
    s = rc.benchmark(name)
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


def test_pendulum_a_model_closed_form():
    s = rc.benchmark("pendulum_a")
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
    A, B = rc.benchmark("vehicle_steering").linearization
    assert np.allclose(A, [[0, 1], [0, 0]], atol=1e-7) and np.allclose(B, [[0.5], [1]], atol=1e-7)
    A, B = rc.benchmark("aircraft_pitch").linearization
    assert np.allclose(A, [[-0.313, 56.7, 0], [-0.0139, -0.426, 0], [0, 56.7, 0]], atol=1e-6)
    assert np.allclose(B[:, 0], [0.232, 0.0203, 0], atol=1e-8)


def test_zoh_discretization_matches_matrix_exponential():
    import scipy.linalg

    s = rc.benchmark("pendulum_b")
    A, B = s.linearization
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * s.tau)
    Ad, Bd = s.discretization
    assert np.allclose(Ad, E[:n, :n], atol=1e-12) and np.allclose(Bd, E[:n, n:], atol=1e-12)


def test_overrides_keep_torque_limit():
    base = rc.benchmark("pendulum_a")
    heavy = rc.benchmark("pendulum_a", mass=0.4)
    assert heavy.params["mass"] == 0.4
    assert heavy.params["u_max"] == base.params["u_max"]
    x = np.array([[0.1, 0.0]])
    # heavier pendulum, same torque: less angular acceleration from the input
    du_base = base.f(x, np.array([[1.0]])) - base.f(x, np.array([[0.0]]))
    du_heavy = heavy.f(x, np.array([[1.0]])) - heavy.f(x, np.array([[0.0]]))
    assert du_heavy[0, 1] == pytest.approx(du_base[0, 1] * 0.15 / 0.4)
    assert base.with_params(mass=0.4).params == heavy.params


@pytest.mark.parametrize("kwargs, word", [
    ({"name": "pendulum_c"}, "unknown benchmark"),
    ({"name": "pendulum_a", "massa": 1.0}, "no parameter 'massa'"),
    ({"name": "pendulum_a", "mass": float("nan")}, "finite"),
    ({"name": "pendulum_a", "mass": "heavy"}, "finite"),
])
def test_bad_benchmark_requests(kwargs, word):
    with pytest.raises(ValueError, match=word):
        rc.benchmark(**kwargs)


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
