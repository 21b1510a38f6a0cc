"""Benchmark control systems: continuous dynamics, limits, weights and search ranges.

A :class:`ControlSystem` is pure data plus a vectorized right-hand side ``f(x, u)``.
It knows nothing of feedback gains, grids or estimators; the closed loop lives in
:mod:`roacompare.closedloop`.

Shapes (the one dynamics signature used everywhere in roacompare):
``x`` is ``(..., n)``, ``u`` is ``(..., m)``, ``f(x, u)`` returns ``(..., n)``; any
leading batch dimensions broadcast.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Callable, Mapping

import numpy as np
import scipy.signal

__all__ = ["ControlSystem", "benchmark", "benchmarks", "Param"]

#: Sampling time of every discrete closed loop and of the ZOH discretization (s).
TAU = 0.01


@dataclass(frozen=True)
class Param:
    """A documented physical parameter: default value, unit and source."""

    default: float
    unit: str
    doc: str


@dataclass(frozen=True, eq=False)
class ControlSystem:
    """A continuous-time control system with saturated input and a state domain.

    Parameters
    ----------
    name : str
        Benchmark name.
    rhs : callable
        ``rhs(x, u, params) -> xdot`` with ``x`` of shape ``(..., n)``, ``u`` of shape
        ``(..., m)``; vectorized over leading dimensions.
    params : mapping
        Parameter values by name (units in ``param_docs``).
    param_docs : mapping
        ``name -> "unit; meaning and source"``.
    domain : (lo, hi)
        State domain box S, arrays of shape ``(n,)``.
    u_max : array of shape (m,)
        Input limits; the applied input is ``clip(-K x, -u_max, u_max)``.
    Q, R : arrays
        LQR weights, ``(n, n)`` and ``(m, m)``.
    gain_range : (lo, hi)
        The paper's gain search range, arrays of shape ``(m, n)``.
    state_names, input_names : tuple of str
        Names with units, for tables and plots.
    default_points_per_dim : int
        Default grid resolution per axis.
    horizon : int
        Default simulation horizon (discrete steps) of the sampling estimator.
    converge_radius : float
        Radius, in domain-scaled coordinates ``x / max(|lo|, |hi|)``, of the ball that
        counts as "converged to the origin".
    polynomial : bool
        True when ``rhs`` is polynomial in ``x`` for inputs inside the limits
        (so SOS programs apply exactly).
    description : str
        One paragraph: model, coordinates, source, calibration of the domain.
    """

    name: str
    rhs: Callable[[np.ndarray, np.ndarray, Mapping[str, float]], np.ndarray]
    params: Mapping[str, float]
    param_docs: Mapping[str, str]
    domain: tuple[np.ndarray, np.ndarray]
    u_max: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    gain_range: tuple[np.ndarray, np.ndarray]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    default_points_per_dim: int
    horizon: int
    converge_radius: float = 0.02
    polynomial: bool = False
    description: str = ""
    tau: float = TAU
    _factory: Callable[..., "ControlSystem"] | None = field(default=None, repr=False)

    def __post_init__(self):
        def frozen(a, ndmin):
            a = np.array(a, dtype=float, ndmin=ndmin)
            a.setflags(write=False)
            return a

        Q, R = frozen(self.Q, 2), frozen(self.R, 2)
        n, m = Q.shape[0], R.shape[0]
        lo, hi = (frozen(a, 1) for a in self.domain)
        glo, ghi = (frozen(a, 2) for a in self.gain_range)
        u_max = frozen(self.u_max, 1)
        problems = []
        if Q.shape != (n, n) or R.shape != (m, m):
            problems.append(f"Q {Q.shape} and R {R.shape} must be square")
        if lo.shape != (n,) or hi.shape != (n,) or not np.all(lo < hi):
            problems.append(f"domain must be two arrays of shape ({n},) with lo < hi")
        if not (np.all(lo <= 0) and np.all(hi >= 0)):
            problems.append("the domain must contain the origin")
        if u_max.shape != (m,) or not np.all(u_max > 0):
            problems.append(f"u_max must be {m} positive limits")
        if glo.shape != (m, n) or ghi.shape != (m, n) or not np.all(glo <= ghi):
            problems.append(f"gain_range must be two arrays of shape ({m}, {n}) with lo <= hi")
        if len(self.state_names) != n or len(self.input_names) != m:
            problems.append("state_names/input_names do not match the dimensions")
        if problems:
            raise ValueError(f"system {self.name!r}: " + "; ".join(problems))
        for k, v in dict(Q=Q, R=R, domain=(lo, hi), gain_range=(glo, ghi), u_max=u_max).items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))
        object.__setattr__(self, "param_docs", MappingProxyType(dict(self.param_docs)))

    # -- shapes -----------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return int(self.Q.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.R.shape[0])

    @property
    def scale(self) -> np.ndarray:
        """Per-axis scale ``max(|lo|, |hi|)`` used for scaled norms."""
        lo, hi = self.domain
        return np.maximum(np.abs(lo), np.abs(hi))

    # -- dynamics ---------------------------------------------------------------
    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Continuous dynamics ``xdot = f(x, u)``.

        Parameters
        ----------
        x : array (..., n)
        u : array (..., m)

        Returns
        -------
        xdot : array (..., n)
        """
        return self.rhs(x, u, self.params)

    def saturate(self, u: np.ndarray) -> np.ndarray:
        """Clip ``u`` (..., m) to ``[-u_max, u_max]``."""
        return np.clip(u, -self.u_max, self.u_max)

    def in_domain(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask (...,) of states inside the closed domain box."""
        lo, hi = self.domain
        return np.all((x >= lo) & (x <= hi), axis=-1)

    # -- linearization ----------------------------------------------------------
    @cached_property
    def linearization(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B)``: Jacobians of ``f`` at the origin, by central differences.

        The step 1e-6 (relative to the domain scale) gives ~1e-10 accuracy on these
        smooth models; ``tests/test_systems.py`` checks it against closed forms.
        """
        n, m = self.n_states, self.n_inputs
        x0, u0 = np.zeros(n), np.zeros(m)
        hx = 1e-6 * self.scale
        hu = 1e-6 * np.maximum(self.u_max, 1e-3)
        A = np.empty((n, n))
        B = np.empty((n, m))
        for j in range(n):
            e = np.zeros(n)
            e[j] = hx[j]
            A[:, j] = (self.f(x0 + e, u0) - self.f(x0 - e, u0)) / (2 * hx[j])
        for j in range(m):
            e = np.zeros(m)
            e[j] = hu[j]
            B[:, j] = (self.f(x0, u0 + e) - self.f(x0, u0 - e)) / (2 * hu[j])
        A.setflags(write=False)
        B.setflags(write=False)
        return A, B

    @cached_property
    def discretization(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A_tau, B_tau)``: zero-order-hold discretization of the linearization."""
        A, B = self.linearization
        n = self.n_states
        Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(n), np.zeros((n, self.n_inputs))),
                                                self.tau, method="zoh")
        Ad.setflags(write=False)
        Bd.setflags(write=False)
        return Ad, Bd

    # -- variants ---------------------------------------------------------------
    def with_params(self, **overrides: float) -> "ControlSystem":
        """The same benchmark with some parameters changed (see :func:`benchmark`)."""
        if self._factory is None:
            raise TypeError(f"system {self.name!r} was not built by a benchmark factory")
        merged = dict(self.params)
        merged.update(overrides)
        return benchmark(self.name, **merged)

    def __repr__(self) -> str:
        ps = ", ".join(f"{k}={v:g}" for k, v in self.params.items())
        return f"ControlSystem({self.name!r}, n={self.n_states}, m={self.n_inputs}, {ps})"


# --------------------------------------------------------------------------------------
# Benchmarks
# --------------------------------------------------------------------------------------

_BENCHMARKS: dict[str, tuple[Callable[..., ControlSystem], dict[str, Param]]] = {}


def _register(name: str, params: dict[str, Param]):
    def deco(factory):
        _BENCHMARKS[name] = (factory, params)
        return factory

    return deco


def benchmarks() -> list[str]:
    """Names of the built-in benchmarks, in the order of the paper."""
    return list(_BENCHMARKS)


def benchmark(name: str, **overrides: float) -> ControlSystem:
    """Build a benchmark system, optionally with changed parameters.

    Parameters
    ----------
    name : str
        One of :func:`benchmarks`.
    **overrides : float
        Parameter values replacing the documented defaults, e.g.
        ``benchmark("pendulum_a", mass=0.4)``. Input limits and normalizations that
        the benchmark defines from nominal values stay fixed unless overridden
        themselves (``u_max``).

    Returns
    -------
    ControlSystem

    Raises
    ------
    ValueError
        Unknown benchmark, unknown parameter, or a non-finite / non-positive value.
    """
    if name not in _BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; available: {', '.join(benchmarks())}")
    factory, spec = _BENCHMARKS[name]
    values = {}
    for key, value in overrides.items():
        if key not in spec:
            raise ValueError(
                f"benchmark {name!r} has no parameter {key!r}; parameters: {', '.join(spec)}")
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"parameter {key!r} of {name!r} must be a finite number, got {value!r}")
        values[key] = float(value)
    params = {k: values.get(k, p.default) for k, p in spec.items()}
    docs = {k: f"{p.unit}; {p.doc}" for k, p in spec.items()}
    system = factory(MappingProxyType(params))
    return _finish(system, MappingProxyType(docs), factory)


def _finish(system: ControlSystem, docs, factory) -> ControlSystem:
    object.__setattr__(system, "param_docs", docs)
    object.__setattr__(system, "_factory", factory)
    return system


def _stack(*cols):
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


_PENDULUM_A = {
    "mass": Param(0.15, "kg", "pendulum mass; Richards et al. (2018) safe_learning example"),
    "length": Param(0.5, "m", "pendulum length"),
    "friction": Param(0.1, "N m s/rad", "viscous friction coefficient b"),
    "gravity": Param(9.81, "m/s^2", "gravitational acceleration"),
    "u_max": Param(0.15 * 9.81 * 0.5 * math.sin(math.pi / 3), "N m",
                   "torque limit m g l sin(60 deg) at the nominal mass 0.15 kg; kept fixed "
                   "when the mass is overridden (paper Fig. 2)"),
}


def _pendulum_a_rhs(x, u, p):
    # x = (theta/pi, omega/(2 pi)); u = torque/u_max (limited to [-1, 1]).
    inertia = p["mass"] * p["length"] ** 2
    theta = np.pi * x[..., 0]
    omega = 2 * np.pi * x[..., 1]
    acc = (p["gravity"] / p["length"]) * np.sin(theta) - (p["friction"] / inertia) * omega \
        + (p["u_max"] / inertia) * u[..., 0]
    return _stack(omega / np.pi, acc / (2 * np.pi))


@_register("pendulum_a", _PENDULUM_A)
def _pendulum_a(p):
    return ControlSystem(
        name="pendulum_a", rhs=_pendulum_a_rhs, params=p, param_docs={},
        domain=([-1.0, -1.0], [1.0, 1.0]), u_max=[1.0], Q=np.eye(2), R=np.eye(1),
        gain_range=([[-10.0, -5.0]], [[10.0, 5.0]]),
        state_names=("theta/pi", "omega/(2 pi)"), input_names=("torque/u_max",),
        default_points_per_dim=251, horizon=500, converge_radius=0.02,
        description=(
            "Inverted pendulum of Richards, Berkenkamp & Krause (2018), in the normalized "
            "coordinates of their code: x = (theta/pi, omega/(2 pi)), input normalized by the "
            "torque limit u_max = m g l sin 60deg. Domain [-1, 1]^2 as in the reference."),
    )


_PENDULUM_B = {
    "mass": Param(1.0, "kg", "pendulum mass (paper Table 2, pendulum B)"),
    "length": Param(1.0, "m", "pendulum length"),
    "friction": Param(1.0, "N m s/rad", "viscous friction coefficient b"),
    "gravity": Param(9.81, "m/s^2", "gravitational acceleration"),
    "u_max": Param(1.0 * 9.81 * 1.0 * math.sin(math.pi / 3), "N m",
                   "torque limit m g l sin(60 deg) at the nominal parameters"),
}


def _pendulum_b_rhs(x, u, p):
    inertia = p["mass"] * p["length"] ** 2
    theta, omega = x[..., 0], x[..., 1]
    acc = (p["gravity"] / p["length"]) * np.sin(theta) - (p["friction"] / inertia) * omega \
        + u[..., 0] / inertia
    return _stack(omega, acc)


@_register("pendulum_b", _PENDULUM_B)
def _pendulum_b(p):
    return ControlSystem(
        name="pendulum_b", rhs=_pendulum_b_rhs, params=p, param_docs={},
        domain=([-3.0, -8.0], [3.0, 8.0]), u_max=[p["u_max"]], Q=np.eye(2), R=np.eye(1),
        gain_range=([[5.0, -2.0]], [[20.0, 12.0]]),
        state_names=("theta [rad]", "omega [rad/s]"), input_names=("torque [N m]",),
        default_points_per_dim=251, horizon=600, converge_radius=0.02,
        description=(
            "Inverted pendulum with m = l = b = 1 in physical coordinates (rad, rad/s, N m), "
            "torque limit m g l sin 60deg. Domain |theta| <= 3 rad, |omega| <= 8 rad/s, "
            "calibrated so the sampled ROA of K_LQR covers part of the box (see README)."),
    )


_VEHICLE = {
    "a": Param(1.5, "m", "distance rear axle to centre of mass (Astrom & Murray, Example 2.8)"),
    "b": Param(3.0, "m", "wheel base"),
    "delta_max": Param(0.5, "rad", "steering angle limit"),
}


def _vehicle_rhs(x, u, p):
    # time normalized by b/v0 and lateral position by b, so only gamma = a/b remains.
    gamma = p["a"] / p["b"]
    delta = u[..., 0]
    tan_d = np.tan(delta)
    alpha = np.arctan(gamma * tan_d)
    return _stack(np.sin(x[..., 1] + alpha), tan_d)


@_register("vehicle_steering", _VEHICLE)
def _vehicle(p):
    return ControlSystem(
        name="vehicle_steering", rhs=_vehicle_rhs, params=p, param_docs={},
        domain=([-12.0, -3.0], [12.0, 3.0]), u_max=[p["delta_max"]], Q=np.eye(2), R=np.eye(1),
        gain_range=([[0.0, 0.0]], [[17.0, 11.0]]),
        state_names=("y/b", "theta [rad]"), input_names=("delta [rad]",),
        default_points_per_dim=251, horizon=2500, converge_radius=0.02,
        description=(
            "Bicycle model of Astrom & Murray (Feedback Systems, Ex. 2.8 / 3.11), lateral "
            "dynamics y' = v0 sin(theta + alpha(delta)), theta' = (v0/b) tan(delta), "
            "alpha = arctan(a tan(delta)/b), normalized: x1 = y/b, x2 = theta, time v0 t/b. "
            "Steering limited to 0.5 rad. Domain |y/b| <= 12, |theta| <= 3 rad, calibrated "
            "(see README)."),
    )


_AIRCRAFT = {
    "elevator_max": Param(0.25, "rad", "elevator deflection limit (about 14 deg); chosen, "
                          "with the domain, so the ROA is a fraction of the box"),
}

_AIRCRAFT_A = np.array([[-0.313, 56.7, 0.0], [-0.0139, -0.426, 0.0], [0.0, 56.7, 0.0]])
_AIRCRAFT_B = np.array([0.232, 0.0203, 0.0])


def _aircraft_rhs(x, u, p):
    return x @ _AIRCRAFT_A.T + u[..., :1] * _AIRCRAFT_B


@_register("aircraft_pitch", _AIRCRAFT)
def _aircraft(p):
    C = np.array([[0.0, 0.0, 1.0]])
    return ControlSystem(
        name="aircraft_pitch", rhs=_aircraft_rhs, params=p, param_docs={},
        domain=([-0.5, -0.02, -1.0], [0.5, 0.02, 1.0]), u_max=[p["elevator_max"]],
        Q=2.0 * C.T @ C, R=np.eye(1),
        gain_range=([[-1.0, 10.0, 0.0]], [[5.0, 100.0, 7.0]]),
        state_names=("alpha [rad]", "q [rad/s]", "theta [rad]"),
        input_names=("delta_e [rad]",),
        default_points_per_dim=41, horizon=3000, converge_radius=0.02, polynomial=True,
        description=(
            "CTMS 'Aircraft Pitch' linearized Boeing model (states angle of attack, pitch "
            "rate, pitch angle) with a saturated elevator; the saturation is the only "
            "nonlinearity. Q = 2 C^T C with C = [0 0 1], R = 1. Domain and elevator limit "
            "calibrated (see README)."),
    )


_VDP = {
    "mu": Param(1.0, "1", "Van der Pol damping parameter"),
    "u_max": Param(5.0, "1", "input limit (the input enters the second state)"),
}


def _vdp_rhs(x, u, p):
    x1, x2 = x[..., 0], x[..., 1]
    return _stack(-x2, x1 + p["mu"] * (x1 * x1 - 1.0) * x2 + u[..., 0])


@_register("van_der_pol", _VDP)
def _vdp(p):
    return ControlSystem(
        name="van_der_pol", rhs=_vdp_rhs, params=p, param_docs={},
        domain=([-3.0, -3.0], [3.0, 3.0]), u_max=[p["u_max"]], Q=np.eye(2), R=np.eye(1),
        gain_range=([[-1.0, -1.0]], [[3.0, 3.0]]),
        state_names=("x1", "x2"), input_names=("u",),
        default_points_per_dim=251, horizon=1500, converge_radius=0.02, polynomial=True,
        description=(
            "Reversed-time Van der Pol oscillator x1' = -x2, x2' = x1 + mu (x1^2 - 1) x2 + u; "
            "with K = 0 the true ROA is the inside of the unstable limit cycle. Not in the "
            "paper: the estimator-validation benchmark with polynomial dynamics. The gain "
            "range is ours."),
    )
