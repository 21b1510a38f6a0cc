# Over the ~600-line guide: one class, ControlSystem, with its constructors (from a
# state-space model, from a factory with parameters) and the data it validates (limits,
# weights, ranges, hints); the built-in models live in models.py.
"""Control systems: dynamics, limits, weights, search ranges, parameters and hints.

A :class:`ControlSystem` is data plus a vectorized right-hand side. It knows nothing of
feedback gains, grids or estimators; the closed loop lives in :mod:`roacompare.closedloop`,
the registry of named systems in :mod:`roacompare.registry` and the built-in benchmark
models in :mod:`roacompare.models`.

Shapes (the one dynamics signature used everywhere in roacompare): ``x`` is ``(..., n)``,
``u`` is ``(..., m)``, ``f(x, u)`` returns ``(..., n)``; leading batch dimensions
broadcast. A system with parameters gets them as a third argument, ``f(x, u, p)``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import KW_ONLY, dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Any

import numpy as np
import scipy.signal

from .lqr import lqr_gain

__all__ = ["ControlSystem", "Param", "HINTS", "TAU", "resolve_params", "attach_factory"]

#: Sampling time of every discrete closed loop and of the ZOH discretization (s).
TAU = 0.01

#: Named per-system hints that estimators and the reference read, with the fallback a
#: system without the hint gets and what it means. A system may set only these (values
#: checked by :data:`_HINT_VALUES`) and a plug-in estimator's own hints, whose names are
#: namespaced ``"<estimator>.<name>"`` (e.g. ``"my_estimator.depth"``, read with
#: ``system.hint("my_estimator.depth", default)``; their values are the plug-in's to check).
HINTS: Mapping[str, tuple[Any, str]] = MappingProxyType(
    {
        "horizon": (
            1000,
            "steps of tau the reference ROA simulates a grid point before calling it undecided "
            "(and re-simulating it with a doubling horizon)",
        ),
        "converge_radius": (
            0.02,
            "radius, in domain-scaled coordinates x / max(|lo|, |hi|), of the ball that "
            "counts as converged to the origin",
        ),
        "neural_horizon": (
            100,
            "steps the neural estimator simulates its gap states (the reference code's 100; "
            "slow closed loops need more)",
        ),
    }
)


#: How the origin's equilibrium is known to the verified mode (:class:`ControlSystem`).
EQUILIBRIA = ("exact", "declared")


def _steps(v):
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise ValueError("a positive integer (steps of tau)")
    return int(v)


def _radius(v):
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (math.isfinite(v) and v > 0):
        raise ValueError("a positive finite number")
    return float(v)


#: The admissible values of each hint of :data:`HINTS`: ``name -> check(value)``, the
#: value as stored or a ValueError saying what the hint must be.
_HINT_VALUES: Mapping[str, Callable[[Any], Any]] = MappingProxyType(
    {"horizon": _steps, "converge_radius": _radius, "neural_horizon": _steps}
)


def _namespaced(name) -> bool:
    """``"<estimator>.<name>"``: a plug-in estimator's own hint."""
    head, dot, tail = name.partition(".") if isinstance(name, str) else ("", "", "")
    return bool(head.strip() and dot and tail.strip())


def _check_hints(hints) -> tuple[dict[str, Any], list[str]]:
    """The hints of a system as stored, and its problems: an unknown name (neither in
    :data:`HINTS` nor namespaced ``"<estimator>.<name>"``) or a value a known hint does
    not admit."""
    if not isinstance(hints, Mapping):
        return {}, [f"hints must be a mapping of hint name to value, got {type(hints).__name__}"]
    out, problems = {}, []
    for k, v in hints.items():
        if k in _HINT_VALUES:
            try:
                out[k] = _HINT_VALUES[k](v)
            except ValueError as exc:
                problems.append(f"hint {k!r} must be {exc}, got {v!r}")
        elif _namespaced(k):
            out[k] = v
        else:
            problems.append(
                f"unknown hint {k!r}; known hints: {', '.join(HINTS)} (a plug-in estimator's "
                f"own hint is named '<estimator>.<name>')"
            )
    return out, problems


#: Grid points per axis by state dimension when a system sets none.
POINTS_PER_DIM = {1: 201, 2: 251, 3: 41, 4: 15}


@dataclass(frozen=True)
class Param:
    """A documented physical parameter: default value, unit, source and physical range.

    Parameters
    ----------
    default : float
    unit : str
    doc : str
        Meaning and source.
    low, high : float
        Closed range of admissible values.
    positive : bool
        The value must be strictly positive (a mass, a length).
    """

    default: float
    unit: str = ""
    doc: str = ""
    low: float = -math.inf
    high: float = math.inf
    positive: bool = False

    def check(self, name: str, value, system: str) -> float:
        """``value`` as a float, or a ValueError naming the parameter and its range."""
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
            raise ValueError(f"parameter {name!r} of {system!r} must be a finite number, got {value!r}")
        v = float(value)
        if not (self.low <= v <= self.high) or (self.positive and not v > 0):
            raise ValueError(
                f"parameter {name!r} of {system!r} must be in {self.range_text()}"
                f"{' ' + self.unit if self.unit else ''}, got {v!r}"
            )
        return v

    def range_text(self) -> str:
        lo = "(0" if self.positive and self.low <= 0 else f"[{self.low:g}"
        return f"{lo}, {self.high:g}]"


@dataclass(frozen=True, eq=False)
class ControlSystem:
    """A continuous-time control system with saturated input and a state domain.

    ``ControlSystem(name, f, domain, u_max)`` is a complete system; everything else has
    a documented default.

    Parameters
    ----------
    name : str
        Name (the registry name for registered systems).
    f : callable
        ``f(x, u) -> xdot``, ``x`` of shape ``(..., n)``, ``u`` of shape ``(..., m)``,
        vectorized over leading dimensions, ``f(0, 0) = 0``. With ``params``:
        ``f(x, u, p)``, p the mapping of parameter values. Optional, for a model whose
        terms in the input alone are expensive: an attribute ``f.hold(u)`` (with
        ``params``: ``f.hold(u, p)``) returning a function of ``x`` alone equal to
        ``f(x, u)``; the closed loop's integrator (:func:`roacompare.rk4_held`) then
        computes them once per step instead of at each of RK4's four stages, where the
        input is held (the vehicle's steering terms ``tan(delta)`` and its slip angle).
        Checked when the system is built: callable, and equal to ``f`` at a test state.
    domain : (lo, hi)
        State domain box S, two sequences of n numbers, containing the origin.
    u_max : sequence of m numbers
        Input limits; the applied input is ``clip(-K x, -u_max, u_max)``.
    Q, R : arrays, optional
        LQR weights ``(n, n)`` and ``(m, m)``; default identities.
    gain_range : (lo, hi), optional
        Gain search range, arrays ``(m, n)``; default the box ``K_LQR +- max(|K_LQR|, 1)``
        entry by entry (from the Riccati gain of Q, R).
    params : mapping, optional
        Parameter name -> :class:`Param` (or a plain number); values are range-checked
        here and passed to ``f`` as its third argument.
    state_names, input_names : tuple of str, optional
        Names with units; default ``x0, x1, ...`` and ``u0, ...``.
    points_per_dim : int, optional
        Default grid resolution per axis; default by state dimension (251 for 2 states,
        41 for 3, 201 for 1, 15 for 4, else 7).
    hints : mapping, optional
        Per-system values estimators may read (:data:`HINTS`: ``horizon`` and
        ``neural_horizon``, positive integers of steps; ``converge_radius``, a positive
        finite number); :meth:`hint` returns the documented fallback for a hint the
        system does not set. Any other name is refused (a typo would be ignored
        silently) unless namespaced ``"<estimator>.<name>"``: a plug-in estimator's own
        hint, stored unchecked.
    polynomial : bool
        Declared once: True when ``f`` is polynomial in ``x`` for inputs inside the
        limits (SOS programs then use the dynamics exactly instead of a Taylor model).
    equilibrium : {"exact", "declared"}
        How the verified mode knows that the origin is an equilibrium. ``"exact"`` (the
        default): ``f(0, 0)`` evaluates to exactly 0 in interval arithmetic, as it does
        when every term vanishes at 0 (``x1 * x2``, ``sin(x1)``). ``"declared"``: ``f(0,
        0) = 0`` holds by cancellation, as in a model written in deviation coordinates
        about an operating point (``sin(x1 + a) - sin(a)``), which interval arithmetic
        cannot see (the two ``sin(a)`` are enclosed apart, a few ulps wide). The verified
        mode then checks that the enclosure of the closed loop's ``Phi(0)`` contains 0 and
        is within :data:`roacompare.verify.EQUILIBRIUM_TOLERANCE` of it, and proves the
        model with its equilibrium exact, ``Phi - Phi(0)`` (every enclosure of the proof
        widened by that of ``Phi(0)``).
    description : str
        Model, coordinates, source, calibration of the domain.
    tau : float
        Sampling time of the discrete closed loop (s).
    """

    name: str
    f: Callable[..., np.ndarray]
    domain: tuple[np.ndarray, np.ndarray]
    u_max: np.ndarray
    _: KW_ONLY
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    gain_range: tuple[np.ndarray, np.ndarray] | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    state_names: tuple[str, ...] | None = None
    input_names: tuple[str, ...] | None = None
    points_per_dim: int | None = None
    hints: Mapping[str, Any] = field(default_factory=dict)
    polynomial: bool = False
    equilibrium: str = "exact"
    description: str = ""
    tau: float = TAU
    _factory: Callable[..., ControlSystem] | None = field(default=None, repr=False)

    def __post_init__(self):
        def frozen(a, ndmin):
            a = np.array(a, dtype=float, ndmin=ndmin)
            a.setflags(write=False)
            return a

        problems = []
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a system needs a non-empty name, got {self.name!r}")
        if not callable(self.f):
            raise ValueError(f"system {self.name!r}: f must be callable f(x, u), got {self.f!r}")
        try:
            lo, hi = (frozen(a, 1) for a in self.domain)
        except (TypeError, ValueError):
            raise ValueError(
                f"system {self.name!r}: domain must be (lo, hi), two sequences of numbers, got {self.domain!r}"
            ) from None
        n = lo.shape[0]
        u_max = frozen(self.u_max, 1)
        m = u_max.shape[0]
        Q = frozen(np.eye(n) if self.Q is None else self.Q, 2)
        R = frozen(np.eye(m) if self.R is None else self.R, 2)
        if Q.shape != (n, n) or R.shape != (m, m):
            problems.append(f"Q {Q.shape} and R {R.shape} must be ({n}, {n}) and ({m}, {m})")
        elif not (np.all(np.isfinite(Q)) and np.all(np.isfinite(R))):
            problems.append("Q and R must be finite")
        else:
            # the LQR cost needs Q symmetric positive semidefinite and R symmetric positive
            # definite: otherwise K_LQR does not minimize J (R = [[-1]] gave a "K_LQR"
            # that a nearby gain beat)
            for name, M, strict in (("Q", Q, False), ("R", R, True)):
                sym = np.allclose(M, M.T, rtol=1e-12, atol=1e-12 * max(1.0, float(np.abs(M).max())))
                w = np.linalg.eigvalsh(0.5 * (M + M.T))
                tol = 1e-12 * max(1.0, float(np.abs(w).max()))
                if not sym or (w[0] <= 0 if strict else w[0] < -tol):
                    what = "positive definite" if strict else "positive semidefinite"
                    problems.append(f"{name} must be symmetric {what} (eigenvalues {np.round(w, 6).tolist()})")
        if lo.shape != (n,) or hi.shape != (n,) or not np.all(lo < hi) or not np.all(np.isfinite(lo) & np.isfinite(hi)):
            problems.append(f"domain must be two finite arrays of shape ({n},) with lo < hi")
        elif not (np.all(lo <= 0) and np.all(hi >= 0)):
            problems.append("the domain must contain the origin")
        if m == 0 or not np.all(np.isfinite(u_max) & (u_max > 0)):
            problems.append(f"u_max must be {max(m, 1)} positive finite limit(s)")
        state_names = tuple(self.state_names) if self.state_names is not None else tuple(f"x{i}" for i in range(n))
        input_names = tuple(self.input_names) if self.input_names is not None else tuple(f"u{j}" for j in range(m))
        if len(state_names) != n or len(input_names) != m:
            problems.append("state_names/input_names do not match the dimensions")
        ppd = POINTS_PER_DIM.get(n, 7) if self.points_per_dim is None else self.points_per_dim
        if isinstance(ppd, bool) or not isinstance(ppd, numbers.Integral) or ppd < 2:
            problems.append(f"points_per_dim must be an integer >= 2, got {ppd!r}")
        if not (isinstance(self.tau, numbers.Real) and self.tau > 0):
            problems.append(f"tau must be positive, got {self.tau!r}")
        hints, hint_problems = _check_hints(self.hints)
        problems += hint_problems
        if self.equilibrium not in EQUILIBRIA:
            problems.append(f"equilibrium must be one of {', '.join(map(repr, EQUILIBRIA))}, got {self.equilibrium!r}")
        if problems:
            raise ValueError(f"system {self.name!r}: " + "; ".join(problems))
        specs = {}
        for k, v in dict(self.params).items():
            spec = v if isinstance(v, Param) else Param(float(v) if _is_number(v) else v)
            spec.check(k, spec.default, self.name)
            specs[k] = spec
        for k, v in dict(
            Q=Q,
            R=R,
            domain=(lo, hi),
            u_max=u_max,
            state_names=state_names,
            input_names=input_names,
            points_per_dim=int(ppd),
        ).items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "param_specs", MappingProxyType(specs))
        object.__setattr__(self, "params", MappingProxyType({k: p.default for k, p in specs.items()}))
        object.__setattr__(self, "hints", MappingProxyType(hints))
        # f as given stays in _model; self.f is always the two-argument dynamics
        object.__setattr__(self, "_model", self.f)
        if specs:
            bound = _HeldWithParams if callable(getattr(self.f, "hold", None)) else _WithParams
            object.__setattr__(self, "f", bound(self.f, self.params))
        x0, u0 = np.zeros((1, n)), np.zeros((1, m))
        try:
            f0 = np.asarray(self.f(x0, u0), dtype=float)
        except Exception as exc:
            raise ValueError(
                f"system {self.name!r}: f(x, u) fails on x of shape (1, {n}), u of shape (1, {m}): "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        if f0.shape != (1, n):
            raise ValueError(
                f"system {self.name!r}: f(x, u) must return shape (..., {n}), got {f0.shape} for x of shape (1, {n})"
            )
        if not np.allclose(f0, 0.0, atol=1e-9 * (1 + np.abs(hi).max())):
            raise ValueError(f"system {self.name!r}: the origin must be an equilibrium, f(0, 0) = {f0[0].tolist()}")
        self._check_hold(lo, hi, u_max)
        if self.gain_range is None:
            object.__setattr__(self, "gain_range", self._default_gain_range())
        glo, ghi = (frozen(a, 2) for a in self.gain_range)
        if glo.shape != (m, n) or ghi.shape != (m, n) or not np.all(glo <= ghi):
            raise ValueError(f"system {self.name!r}: gain_range must be two arrays of shape ({m}, {n}) with lo <= hi")
        object.__setattr__(self, "gain_range", (glo, ghi))

    def _check_hold(self, lo, hi, u_max):
        """A model's optional ``hold`` must be callable and give what ``f`` gives: at the
        origin and at a state and input inside the domain and the limits (a wrong hold
        would change every closed-loop step silently)."""
        if not hasattr(self._model, "hold"):
            return
        if not callable(self._model.hold):
            raise ValueError(
                f"system {self.name!r}: f.hold must be callable (hold(u) -> function of x), "
                f"got {type(self._model.hold).__name__}"
            )
        x = np.stack([np.zeros_like(lo), 0.3 * hi - 0.2 * lo])
        u = np.stack([np.zeros_like(u_max), 0.4 * u_max])
        try:
            held = np.asarray(self.f.hold(u)(x), dtype=float)
        except Exception as exc:
            raise ValueError(f"system {self.name!r}: f.hold(u)(x) fails: {type(exc).__name__}: {exc}") from exc
        full = np.asarray(self.f(x, u), dtype=float)
        if held.shape != full.shape or not np.allclose(held, full, rtol=1e-12, atol=1e-12):
            raise ValueError(
                f"system {self.name!r}: f.hold(u)(x) must equal f(x, u); at x = {x[1].tolist()}, "
                f"u = {u[1].tolist()} it gives {held.tolist()} against {full.tolist()}"
            )

    def _default_gain_range(self):
        try:
            K = lqr_gain(self)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(
                f"system {self.name!r}: no gain_range given and no LQR gain to centre one on "
                f"({exc}); pass gain_range=(lo, hi)"
            ) from None
        w = np.maximum(np.abs(K), 1.0)
        return K - w, K + w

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

    @property
    def default_points_per_dim(self) -> int:
        """Grid points per axis of ``StateGrid(system)``."""
        return self.points_per_dim

    @property
    def param_docs(self) -> Mapping[str, str]:
        """``name -> "unit; meaning and source"`` of each parameter."""
        return MappingProxyType({k: f"{p.unit}; {p.doc}" for k, p in self.param_specs.items()})

    def key(self) -> tuple:
        """A hashable identity of the system for in-process caches of results about it:
        name, the dynamics function, parameter values, domain, input limit, LQR weights
        and tau (two systems with equal keys have the same closed loops and costs)."""
        model = self._model
        try:
            hash(model)
        except TypeError:  # an unhashable callable: its identity
            model = id(model)
        lo, hi = self.domain
        return (
            self.name,
            model,
            tuple(sorted((k, float(v)) for k, v in self.params.items())),
            np.asarray(lo, float).tobytes(),
            np.asarray(hi, float).tobytes(),
            np.ravel(self.u_max).astype(float).tobytes(),
            np.asarray(self.Q, float).tobytes(),
            np.asarray(self.R, float).tobytes(),
            float(self.tau),
            self.equilibrium,
        )

    def hint(self, key: str, default=None):
        """The system's value of a hint (:data:`HINTS`), else its documented fallback
        (else ``default`` for a hint :data:`HINTS` does not know, such as a plug-in
        estimator's own ``"<estimator>.<name>"``)."""
        if key in self.hints:
            return self.hints[key]
        if key in HINTS:
            return HINTS[key][0]
        if default is None:
            raise KeyError(
                f"system {self.name!r} has no hint {key!r} and there is no fallback; known hints: {', '.join(HINTS)}"
            )
        return default

    # -- dynamics ---------------------------------------------------------------
    # ``self.f(x, u)``: the dynamics (with the parameter values bound for a system with
    # parameters); the field as given is kept in ``_model``.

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
        Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(n), np.zeros((n, self.n_inputs))), self.tau, method="zoh")
        Ad.setflags(write=False)
        Bd.setflags(write=False)
        return Ad, Bd

    # -- variants ---------------------------------------------------------------
    def with_params(self, **overrides: float) -> ControlSystem:
        """The same system with some parameters changed.

        A registered system is rebuilt by its factory (so quantities it derives from
        parameters follow them, unless the factory keeps them fixed, like pendulum_a's
        torque limit); any other system keeps its domain, limits and weights.

        Raises
        ------
        ValueError
            Unknown parameter, non-finite value or a value outside the parameter's range.
        """
        merged = dict(self.params)
        for key, value in overrides.items():
            if key not in self.param_specs:
                raise ValueError(
                    f"system {self.name!r} has no parameter {key!r}; parameters: "
                    f"{', '.join(self.param_specs) or 'none'}"
                )
            merged[key] = self.param_specs[key].check(key, value, self.name)
        if self._factory is not None:
            return attach_factory(self._factory(**merged), self.name, self._factory)
        specs = {k: dataclasses.replace(p, default=merged[k]) for k, p in self.param_specs.items()}
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init and f.name != "_"}
        kw.update(params=specs, f=self._model)
        return ControlSystem(**kw)

    # -- the control ecosystem ----------------------------------------------------
    @classmethod
    def from_statespace(cls, ss, *, domain, u_max, name: str = "statespace", Q=None, R=None, **kwargs) -> ControlSystem:
        """A linear plant with input saturation from a ``control.StateSpace``
        (python-control, the ``control`` extra).

        ``xdot = A x + B sat(u)`` for a continuous ``ss`` (the discrete closed loop then
        uses ``tau`` = 0.01 s or ``kwargs["tau"]``). A discrete ``ss`` with sampling time
        dt is turned into the continuous model whose zero-order hold over dt is exactly
        (A, B) (the matrix logarithm of ZOH's block exponential), with ``tau = dt``: the
        LQR discretization then gives back A and B, and the closed loop's RK4 step
        reproduces them to RK4's accuracy, ``O((|A| dt)^5)``. C and D are not used (the
        state is the output).

        Parameters
        ----------
        ss : control.StateSpace
        domain, u_max, name, Q, R, **kwargs
            As for :class:`ControlSystem`; Q, R default to identities.
        """
        A, B = np.asarray(ss.A, float), np.asarray(ss.B, float)
        n, m = B.shape
        dt = ss.dt
        if dt not in (0, None, True) and dt > 0:
            import scipy.linalg

            blk = np.zeros((n + m, n + m))
            blk[:n, :n], blk[:n, n:], blk[n:, n:] = A, B, np.eye(m)
            L = np.real(scipy.linalg.logm(blk)) / float(dt)
            A, B = L[:n, :n], L[:n, n:]
            kwargs.setdefault("tau", float(dt))
        elif dt is True:
            raise ValueError("a discrete StateSpace needs a numeric sampling time dt, got dt=True")
        model = _LinearModel(A, B)
        return cls(name, model, domain, u_max, Q=Q, R=R, polynomial=True, **kwargs)

    def to_statespace(self, *, discrete: bool = False):
        """The linearization at the origin as a ``control.StateSpace`` (state output):
        continuous ``(A, B)``, or with ``discrete=True`` the zero-order hold
        ``(A_tau, B_tau)`` with ``dt = tau``, the model of the LQR cost."""
        import control

        A, B = self.discretization if discrete else self.linearization
        n, m = B.shape
        return control.ss(A, B, np.eye(n), np.zeros((n, m)), *((self.tau,) if discrete else ()))

    def __repr__(self) -> str:
        ps = "".join(f", {k}={v:g}" for k, v in self.params.items())
        return f"ControlSystem({self.name!r}, n={self.n_states}, m={self.n_inputs}{ps})"


class _LinearModel:
    """``f(x, u) = x A^T + u B^T`` (picklable)."""

    def __init__(self, A, B):
        self.A, self.B = np.array(A, float), np.array(B, float)

    def __call__(self, x, u):
        return x @ self.A.T + u @ self.B.T


class _WithParams:
    """``f(x, u)`` of a model ``f(x, u, p)`` with its parameter values bound (picklable
    when the model is a module-level function)."""

    __slots__ = ("model", "params")

    def __init__(self, model, params):
        self.model, self.params = model, params

    def __call__(self, x, u):
        return self.model(x, u, self.params)

    def __reduce__(self):
        return (type(self), (self.model, dict(self.params)))


class _HeldWithParams(_WithParams):
    """:class:`_WithParams` of a model with ``model.hold(u, p)``: ``hold(u)`` with the
    parameter values bound (what :func:`roacompare.rk4_held` looks for)."""

    __slots__ = ()

    def hold(self, u):
        return self.model.hold(u, self.params)


def _is_number(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def resolve_params(system: str, specs: Mapping[str, Param], overrides: Mapping[str, Any]) -> dict[str, Param]:
    """The parameter specs of a system factory with the overridden values, checked.

    Parameters
    ----------
    system : str
        The system's name (for the messages).
    specs : mapping of str to Param
        The factory's parameters with their defaults.
    overrides : mapping of str to float
        The values the factory was called with.

    Returns
    -------
    dict of str to Param
        ``specs`` with the overridden defaults.

    Raises
    ------
    ValueError
        An unknown parameter, or a value outside its parameter's range.
    """
    unknown = [k for k in overrides if k not in specs]
    if unknown:
        raise ValueError(f"system {system!r} has no parameter {unknown[0]!r}; parameters: {', '.join(specs)}")
    return {
        k: dataclasses.replace(p, default=p.check(k, overrides[k], system)) if k in overrides else p
        for k, p in specs.items()
    }


def attach_factory(system: ControlSystem, name: str, factory) -> ControlSystem:
    """Record the registry factory that built ``system`` under ``name`` (so
    :meth:`ControlSystem.with_params` rebuilds it by the factory); the registry calls it.

    Raises
    ------
    ValueError
        The factory built a system of another name.
    """
    if system.name != name:
        raise ValueError(f"system factory {name!r} built a system named {system.name!r}")
    object.__setattr__(system, "_factory", factory)
    return system
