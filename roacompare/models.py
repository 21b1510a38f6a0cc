"""The built-in benchmark models: the paper's four and the Van der Pol validation system.

Each is a factory ``factory(**params) -> ControlSystem`` registered through the
entry-point group ``roacompare.systems`` like any plug-in (see pyproject.toml); build
them by name with :func:`roacompare.get_system`. Models, coordinates, sources and the
calibration of every domain box are in each system's ``description``.
"""

from __future__ import annotations

import math

import numpy as np

from .systems import ControlSystem, Param, resolve_params

__all__ = ["pendulum_a", "pendulum_b", "vehicle_steering", "aircraft_pitch", "van_der_pol"]


def _builtin(name, specs, rhs, *, u_max, **fields):
    """The factory of a built-in benchmark, ``factory(**params) -> ControlSystem``
    (registered through the entry-point group like any plug-in). ``u_max``: the input
    limits, or the name of the parameter that holds the (single) limit."""

    def factory(**params) -> ControlSystem:
        p = resolve_params(name, specs, params)
        limits = [p[u_max].default] if isinstance(u_max, str) else u_max
        return ControlSystem(name, rhs, params=p, u_max=limits, **fields)

    factory.__name__ = factory.__qualname__ = name
    factory.__doc__ = (
        f"The ``{name}`` benchmark (registered as ``{name}``); ``params`` override its defaults: {', '.join(specs)}."
    )
    return factory


def _stack(*cols):
    """The built-in models' columns as the last axis: ``np.stack`` of the broadcast
    columns. Float arrays of one shape and dtype (every call on states) are copied into
    the result directly, the same values at a third of ``np.stack``'s overhead, which is
    most of a model call on the few states of an audit or a rollout (the integrator calls
    the model 4 times per step); anything else (scalars, Interval, Dual, object arrays of
    Taylor polynomials) goes through ``np.stack``, which those types override."""
    first = cols[0]
    if (
        type(first) is np.ndarray
        and first.dtype.kind == "f"
        and all(type(c) is np.ndarray and c.shape == first.shape and c.dtype == first.dtype for c in cols)
    ):
        out = np.empty(first.shape + (len(cols),), first.dtype)
        for i, c in enumerate(cols):
            out[..., i] = c
        return out
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _pendulum_params(mass, length, friction, mass_doc, limit_doc):
    """The parameters of a pendulum benchmark; the torque limit m g l sin(60 deg) at the
    nominal values."""
    return {
        "mass": Param(mass, "kg", mass_doc, positive=True),
        "length": Param(length, "m", "pendulum length", positive=True),
        "friction": Param(friction, "N m s/rad", "viscous friction coefficient b", low=0.0),
        "gravity": Param(9.81, "m/s^2", "gravitational acceleration", low=0.0),
        "u_max": Param(mass * 9.81 * length * math.sin(math.pi / 3), "N m", limit_doc, positive=True),
    }


_PENDULUM_A = _pendulum_params(
    0.15,
    0.5,
    0.1,
    "pendulum mass; Richards et al. (2018) safe_learning example",
    "torque limit m g l sin(60 deg) at the nominal mass 0.15 kg; kept fixed when the mass is overridden (paper Fig. 2)",
)


def _pendulum_a_rhs(x, u, p):
    # x = (theta/pi, omega/(2 pi)); u = torque/u_max (limited to [-1, 1]).
    inertia = p["mass"] * p["length"] ** 2
    theta = np.pi * x[..., 0]
    omega = 2 * np.pi * x[..., 1]
    acc = (
        (p["gravity"] / p["length"]) * np.sin(theta)
        - (p["friction"] / inertia) * omega
        + (p["u_max"] / inertia) * u[..., 0]
    )
    return _stack(omega / np.pi, acc / (2 * np.pi))


pendulum_a = _builtin(
    "pendulum_a",
    _PENDULUM_A,
    _pendulum_a_rhs,
    domain=([-1.0, -1.0], [1.0, 1.0]),
    u_max=[1.0],
    gain_range=([[-10.0, -5.0]], [[10.0, 5.0]]),
    state_names=("theta/pi", "omega/(2 pi)"),
    input_names=("torque/u_max",),
    hints={"horizon": 500},
    description=(
        "Inverted pendulum of Richards, Berkenkamp & Krause (2018), in the normalized "
        "coordinates of their code: x = (theta/pi, omega/(2 pi)), input normalized by the "
        "torque limit u_max = m g l sin 60deg. Domain [-1, 1]^2 as in the reference."
    ),
)


_PENDULUM_B = _pendulum_params(
    1.0,
    1.0,
    1.0,
    "pendulum mass (paper Table 2, pendulum B)",
    "torque limit m g l sin(60 deg) at the nominal parameters",
)


def _pendulum_b_rhs(x, u, p):
    inertia = p["mass"] * p["length"] ** 2
    theta, omega = x[..., 0], x[..., 1]
    acc = (p["gravity"] / p["length"]) * np.sin(theta) - (p["friction"] / inertia) * omega + u[..., 0] / inertia
    return _stack(omega, acc)


pendulum_b = _builtin(
    "pendulum_b",
    _PENDULUM_B,
    _pendulum_b_rhs,
    domain=([-3.0, -8.0], [3.0, 8.0]),
    u_max="u_max",
    gain_range=([[5.0, -2.0]], [[20.0, 12.0]]),
    state_names=("theta [rad]", "omega [rad/s]"),
    input_names=("torque [N m]",),
    hints={"horizon": 600},
    description=(
        "Inverted pendulum with m = l = b = 1 in physical coordinates (rad, rad/s, N m), "
        "torque limit m g l sin 60deg. Domain |theta| <= 3 rad, |omega| <= 8 rad/s, "
        "calibrated so the sampled ROA of K_LQR covers part of the box (see README)."
    ),
)


_VEHICLE = {
    "a": Param(1.5, "m", "distance rear axle to centre of mass (Astrom & Murray, Example 2.8)", low=0.0),
    "b": Param(3.0, "m", "wheel base", positive=True),
    "delta_max": Param(0.5, "rad", "steering angle limit", high=1.5, positive=True),
}


def _vehicle_steering(u, p):
    """The terms of the steering input alone: tan(delta) and the slip angle alpha."""
    # time normalized by b/v0 and lateral position by b, so only gamma = a/b remains.
    gamma = p["a"] / p["b"]
    delta = u[..., 0]
    tan_d = np.tan(delta)
    return tan_d, np.arctan(gamma * tan_d)


def _vehicle_rhs(x, u, p):
    tan_d, alpha = _vehicle_steering(u, p)
    return _stack(np.sin(x[..., 1] + alpha), tan_d)


def _vehicle_hold(u, p):
    # the input is held over an RK4 step: its two transcendental terms once, not 4 times
    # (two thirds of the model's cost on the reference's state arrays)
    tan_d, alpha = _vehicle_steering(u, p)
    return lambda x: _stack(np.sin(x[..., 1] + alpha), tan_d)


_vehicle_rhs.hold = _vehicle_hold


vehicle_steering = _builtin(
    "vehicle_steering",
    _VEHICLE,
    _vehicle_rhs,
    domain=([-12.0, -3.0], [12.0, 3.0]),
    u_max="delta_max",
    gain_range=([[0.0, 0.0]], [[17.0, 11.0]]),
    state_names=("y/b", "theta [rad]"),
    input_names=("delta [rad]",),
    hints={"horizon": 2500},
    description=(
        "Bicycle model of Astrom & Murray (Feedback Systems, Ex. 2.8 / 3.11), lateral "
        "dynamics y' = v0 sin(theta + alpha(delta)), theta' = (v0/b) tan(delta), "
        "alpha = arctan(a tan(delta)/b), normalized: x1 = y/b, x2 = theta, time v0 t/b. "
        "Steering limited to 0.5 rad. Domain |y/b| <= 12, |theta| <= 3 rad, calibrated "
        "(see README)."
    ),
)


_AIRCRAFT = {
    "elevator_max": Param(
        0.25,
        "rad",
        "elevator deflection limit (about 14 deg); chosen, with the domain, so the ROA is a fraction of the box",
        positive=True,
    ),
}

_AIRCRAFT_A = np.array([[-0.313, 56.7, 0.0], [-0.0139, -0.426, 0.0], [0.0, 56.7, 0.0]])
_AIRCRAFT_B = np.array([0.232, 0.0203, 0.0])


def _aircraft_rhs(x, u, p):
    # x A^T + u B written out by columns: numpy's matmul with an inner dimension of 3 is
    # about 4x slower on the reference's (N, 3) state arrays, and the columns run on
    # interval and Taylor-model arrays alike
    (a11, a12, _), (a21, a22, _), (_, a32, _) = _AIRCRAFT_A.tolist()
    b1, b2, _ = _AIRCRAFT_B.tolist()
    alpha, q, d = x[..., 0], x[..., 1], u[..., 0]
    return _stack(a11 * alpha + a12 * q + b1 * d, a21 * alpha + a22 * q + b2 * d, a32 * q)


_AIRCRAFT_C = np.array([[0.0, 0.0, 1.0]])

aircraft_pitch = _builtin(
    "aircraft_pitch",
    _AIRCRAFT,
    _aircraft_rhs,
    domain=([-0.5, -0.02, -1.0], [0.5, 0.02, 1.0]),
    u_max="elevator_max",
    Q=2.0 * _AIRCRAFT_C.T @ _AIRCRAFT_C,
    gain_range=([[-1.0, 10.0, 0.0]], [[5.0, 100.0, 7.0]]),
    state_names=("alpha [rad]", "q [rad/s]", "theta [rad]"),
    input_names=("delta_e [rad]",),
    hints={"horizon": 3000, "neural_horizon": 1000},
    polynomial=True,
    description=(
        "CTMS 'Aircraft Pitch' linearized Boeing model (states angle of attack, pitch "
        "rate, pitch angle) with a saturated elevator; the saturation is the only "
        "nonlinearity. Q = 2 C^T C with C = [0 0 1], R = 1. Domain and elevator limit "
        "calibrated (see README)."
    ),
)


_VDP = {
    "mu": Param(1.0, "1", "Van der Pol damping parameter"),
    "u_max": Param(5.0, "1", "input limit (the input enters the second state)", positive=True),
}


def _vdp_rhs(x, u, p):
    x1, x2 = x[..., 0], x[..., 1]
    return _stack(-x2, x1 + p["mu"] * (x1 * x1 - 1.0) * x2 + u[..., 0])


van_der_pol = _builtin(
    "van_der_pol",
    _VDP,
    _vdp_rhs,
    domain=([-3.0, -3.0], [3.0, 3.0]),
    u_max="u_max",
    gain_range=([[-1.0, -1.0]], [[3.0, 3.0]]),
    state_names=("x1", "x2"),
    input_names=("u",),
    hints={"horizon": 1500},
    polynomial=True,
    description=(
        "Reversed-time Van der Pol oscillator x1' = -x2, x2' = x1 + mu (x1^2 - 1) x2 + u; "
        "with K = 0 the true ROA is the inside of the unstable limit cycle. Not in the "
        "paper: the estimator-validation benchmark with polynomial dynamics. The gain "
        "range is ours."
    ),
)
