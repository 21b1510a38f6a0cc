"""The estimator contract (:class:`RoaEstimator`) and its result (:class:`RoaEstimate`).

This module knows no concrete estimator. A concrete estimator subclasses
:class:`RoaEstimator`, declares its capabilities as class constants, takes its
hyperparameters as keyword-only ``__init__`` arguments stored unchanged under the same
names, and implements :meth:`RoaEstimator._estimate` (and optionally
:meth:`RoaEstimator._estimate_batch`). Validation, the unstable-gain shortcut, timing and
the mapping of solver failures to a ``failed`` estimate live here, once.
"""

from __future__ import annotations

import abc
import dataclasses
import inspect
import json
import math
import numbers
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np

from .closedloop import ClosedLoop, as_gain, as_gains, as_states
from .grid import GridSet, StateGrid
from .interval import Interval, is_positive_definite, mat_vec, quadratic_range
from .systems import ControlSystem

__all__ = ["RoaEstimator", "RoaEstimate", "Status", "EstimationError", "quadratic_form", "ModeHandoff", "check_count"]


class Status:
    """The shared status words of an estimate."""

    OK = "ok"
    #: The gain does not make the linearized closed loop Schur stable: empty ROA.
    UNSTABLE = "unstable"
    #: The estimator could not produce an estimate (solver failure, numerical trouble).
    FAILED = "failed"
    #: A solver returned an inaccurate solution; the estimate was still certified.
    INACCURATE = "inaccurate"
    ALL = (OK, UNSTABLE, FAILED, INACCURATE)


class EstimationError(RuntimeError):
    """Raised inside an estimator for an expected failure (solver failure, infeasible
    program); :meth:`RoaEstimator.estimate` turns it into a ``failed`` estimate."""


def check_count(name: str, value, minimum: int = 1) -> int:
    """A count setting (iterations, points, a budget, a seed) checked where it is given:
    an integer (a numpy one too, not a bool) of at least ``minimum``. Returns it as an
    int; raises ValueError naming the setting otherwise (a float or string count used to
    pass until it failed deep inside with a TypeError)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RoaEstimate(GridSet):
    """One ROA estimate of one closed loop on one grid.

    Attributes
    ----------
    estimator : str
        Registry name of the estimator.
    params : mapping
        The estimator's hyperparameters (complete, from its signature).
    system : str
        Benchmark name.
    K : array (m, n)
        The gain.
    status : str
        One of :class:`Status`.
    inside : bool array (N^n,)
        Membership of each grid point: a flat mask with one entry per point of the grid
        of ``grid_shape`` (refused otherwise).
    certified : bool
        True when the set is a certified (Lyapunov sublevel) set.
    level : float or None
        Certified level c of the Lyapunov function, where there is one.
    lyapunov : callable or None
        ``V(x)`` for states ``(N, n)``, returns ``(N,)``.
    message : str
        Human-readable detail (solver message on failure).
    wall_time : float
        Seconds spent in the estimator (for a batch: the batch time divided evenly).
    diagnostics : mapping
        Estimator-specific scalars (solver levels, iterations, ...).
    grid_shape : tuple of int
        Shape of the grid the mask refers to (:meth:`RoaEstimator.make_estimate` sets it
        from the grid; empty: not given, the mask's size is then not checked).

    Raises
    ------
    ValueError
        An unknown status, or an ``inside`` mask that is not flat or whose size is not
        the number of points of ``grid_shape``.
    """

    estimator: str
    params: Mapping[str, Any]
    system: str
    K: np.ndarray
    status: str
    inside: np.ndarray
    certified: bool
    level: float | None = None
    lyapunov: Callable[[np.ndarray], np.ndarray] | None = None
    message: str = ""
    wall_time: float = 0.0
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    grid_shape: tuple[int, ...] = ()
    membership: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self):
        if self.status not in Status.ALL:
            raise ValueError(f"unknown status {self.status!r}; use one of {Status.ALL}")
        inside = np.asarray(self.inside, dtype=bool)
        shape = tuple(int(k) for k in self.grid_shape)
        if inside.ndim != 1:
            raise ValueError(
                f"estimate of {self.estimator!r}: inside must be a flat mask (N^n,) over the grid "
                f"points, got shape {inside.shape}"
            )
        if shape and inside.size != math.prod(shape):
            raise ValueError(
                f"estimate of {self.estimator!r}: inside has {inside.size} entries but the grid "
                f"{shape} has {math.prod(shape)} points"
            )
        object.__setattr__(self, "inside", _freeze(inside))
        object.__setattr__(self, "grid_shape", shape)
        object.__setattr__(self, "K", _freeze(np.array(self.K, dtype=float)))
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))
        object.__setattr__(self, "diagnostics", MappingProxyType(dict(self.diagnostics)))

    @property
    def ok(self) -> bool:
        return self.status in (Status.OK, Status.INACCURATE)

    def contains(self, x) -> np.ndarray:
        """Membership of arbitrary states ``x`` (N, n) or (n,): bool ``(N,)``."""
        x = np.array(x, dtype=float)
        x2 = x[None, :] if x.ndim == 1 else x
        if not self.ok:
            return np.zeros(len(x2), dtype=bool)
        if self.membership is None:
            raise TypeError(f"estimate of {self.estimator!r} has no membership function")
        return np.asarray(self.membership(x2), dtype=bool)

    def to_record(self) -> dict[str, Any]:
        """Flat dict for one CSV row: scalars only; gain and params as JSON strings."""
        rec: dict[str, Any] = {
            "estimator": self.estimator,
            "system": self.system,
            "K": json.dumps(np.round(self.K, 12).tolist()),
            "status": self.status,
            "certified": bool(self.certified),
            "count": self.count,
            "fraction": self.fraction,
            "n_points": self.n_points,
            "grid_shape": "x".join(map(str, self.grid_shape)),
            "level": float("nan") if self.level is None else float(self.level),
            "message": self.message,
            "params": json.dumps(dict(self.params), sort_keys=True, default=str),
            "wall_time": float(self.wall_time),
        }
        for k, v in self.diagnostics.items():
            if isinstance(v, (bool, int, float, str, np.integer, np.floating, np.bool_)):
                rec[f"diag_{k}"] = v.item() if isinstance(v, np.generic) else v
        return rec


class RoaEstimator(abc.ABC):
    """Abstract ROA estimator.

    Capabilities (class constants, never probed):

    ``name``
        registry name.
    ``certified``
        the returned sets are certified Lyapunov sublevel sets.
    ``requires_polynomial``
        needs ``system.polynomial`` (or builds its own polynomial model).
    ``required_modules``
        top-level modules that must be importable.
    ``supports_batch``
        ``_estimate_batch`` is vectorized over gains.
    ``supports_device``
        accepts a ``device`` hyperparameter (cpu / cuda).
    ``stochastic``
        the result depends on a ``seed`` hyperparameter.
    ``certifier_modes``
        the modes of :func:`roacompare.certify_lyapunov` its ``certifier``
        hyperparameter accepts (empty: no choice of certifier).
    """

    name: ClassVar[str] = ""
    certified: ClassVar[bool] = False
    requires_polynomial: ClassVar[bool] = False
    required_modules: ClassVar[tuple[str, ...]] = ()
    supports_batch: ClassVar[bool] = False
    supports_device: ClassVar[bool] = False
    stochastic: ClassVar[bool] = False
    certifier_modes: ClassVar[tuple[str, ...]] = ()

    # -- parameters (sklearn-style: derived from the signature) -----------------
    @classmethod
    def param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        names = []
        for p in list(sig.parameters.values())[1:]:
            if p.kind is not inspect.Parameter.KEYWORD_ONLY:
                raise TypeError(f"{cls.__name__}.__init__ parameter {p.name!r} must be keyword-only")
            names.append(p.name)
        return names

    def _store_params(self, values: Mapping[str, Any]) -> None:
        """Store every keyword-only hyperparameter unchanged under its own name: call as
        ``self._store_params(locals())`` at the end of ``__init__``, after validating.
        A ``certifier`` is checked here against the class's declared ``certifier_modes``
        (the one place every estimator's certifier mode is validated)."""
        modes = type(self).certifier_modes
        if modes and "certifier" in values and values["certifier"] not in modes:
            raise ValueError(f"unknown certifier mode {values['certifier']!r}; use one of {modes}")
        for name in self.param_names():
            setattr(self, name, values[name])

    def get_params(self) -> dict[str, Any]:
        """The hyperparameters, read back from the attributes of the same names."""
        return {k: getattr(self, k) for k in self.param_names()}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    # -- public API -------------------------------------------------------------
    def estimate(self, system: ControlSystem, K, grid: StateGrid | None = None) -> RoaEstimate:
        """Estimate the ROA of ``ClosedLoop(system, K)`` on ``grid``.

        Parameters
        ----------
        system : ControlSystem
        K : array_like (m, n)
        grid : StateGrid, optional
            Default ``StateGrid(system)``.

        Returns
        -------
        RoaEstimate
            ``status`` is ``unstable`` (empty set) for a gain that is not Schur stable and
            ``failed`` (empty set, message) when the estimator's solver fails.

        Raises
        ------
        ValueError
            A malformed gain (shape, NaN/inf) or a grid of another system; an estimate
            whose mask is not over the grid's points.
        TypeError
            ``_estimate`` (``_estimate_batch``) returned something that is not a
            :class:`RoaEstimate` (a list of one per gain).
        """
        return self.estimate_batch(system, as_gain(system, K)[None], grid)[0]

    def estimate_batch(self, system: ControlSystem, Ks, grid: StateGrid | None = None) -> list[RoaEstimate]:
        """Estimates for a batch of gains ``(G, m, n)``: a list of G :class:`RoaEstimate`.

        Unstable gains are answered without calling the estimator; the rest go to
        ``_estimate_batch`` in one call, which must return a list of one
        :class:`RoaEstimate` per gain over ``grid`` (else TypeError, or ValueError for an
        estimate over another grid, naming the estimator class; see :meth:`estimate`).
        """
        Ks = as_gains(system, Ks)
        grid = self._check_grid(system, grid)
        self._check_system(system)
        loops = [ClosedLoop(system, K) for K in Ks]
        results: list[RoaEstimate | None] = [None] * len(Ks)
        todo = []
        for i, cl in enumerate(loops):
            if not cl.is_stable:
                results[i] = self._empty(
                    system,
                    cl.K,
                    grid,
                    Status.UNSTABLE,
                    f"A - B K not Schur stable (spectral radius {cl.spectral_radius:.6g})",
                    0.0,
                )
            else:
                todo.append(i)
        if todo:
            t0 = time.perf_counter()
            try:
                out = self._estimate_batch(system, [loops[i] for i in todo], grid)
            except (EstimationError, np.linalg.LinAlgError, FloatingPointError) as exc:
                if len(todo) == 1:
                    dt = time.perf_counter() - t0
                    results[todo[0]] = self._empty(
                        system, loops[todo[0]].K, grid, Status.FAILED, f"{type(exc).__name__}: {exc}", dt
                    )
                    todo = []
                else:  # isolate the failing gains: estimate one by one
                    out = [self.estimate(system, loops[i].K, grid) for i in todo]
            if todo:
                dt = (time.perf_counter() - t0) / len(todo)
                self._check_batch(out, len(todo), grid)
                for i, est in zip(todo, out):
                    if est.wall_time == 0.0:
                        est = _replace(est, wall_time=dt)
                    results[i] = est
        return results  # type: ignore[return-value]

    # -- to implement -----------------------------------------------------------
    @abc.abstractmethod
    def _estimate(self, system: ControlSystem, loop: ClosedLoop, grid: StateGrid) -> RoaEstimate:
        """Estimate for one stable closed loop. Raise :class:`EstimationError` on failure."""

    def _estimate_batch(self, system: ControlSystem, loops: Sequence[ClosedLoop], grid: StateGrid) -> list[RoaEstimate]:
        """Estimates for stable closed loops; the default loops over :meth:`_estimate`."""
        out = []
        for loop in loops:
            t0 = time.perf_counter()
            try:
                est = self._estimate(system, loop, grid)
            except (EstimationError, np.linalg.LinAlgError, FloatingPointError) as exc:
                est = self._empty(system, loop.K, grid, Status.FAILED, f"{type(exc).__name__}: {exc}", 0.0)
            self._check_result(est, "_estimate", grid)
            if est.wall_time == 0.0:
                est = _replace(est, wall_time=time.perf_counter() - t0)
            out.append(est)
        return out

    # -- helpers for subclasses -------------------------------------------------
    def make_estimate(
        self,
        system: ControlSystem,
        K,
        grid: StateGrid,
        *,
        inside,
        status=Status.OK,
        level=None,
        lyapunov=None,
        membership=None,
        message="",
        diagnostics=None,
        wall_time=0.0,
    ) -> RoaEstimate:
        """Build a :class:`RoaEstimate` carrying this estimator's name and parameters.

        For a Lyapunov estimate (``lyapunov`` and ``level`` given) the default membership
        of arbitrary states is ``V(x) < level`` inside the domain box.
        """
        if membership is None and lyapunov is not None and level is not None:
            membership = _sublevel_membership(system, lyapunov, float(level))
        return RoaEstimate(
            estimator=self.name,
            params=self.get_params(),
            system=system.name,
            K=K,
            status=status,
            inside=inside,
            certified=self.certified and status in (Status.OK, Status.INACCURATE),
            level=None if level is None else float(level),
            lyapunov=lyapunov,
            message=message,
            wall_time=wall_time,
            diagnostics=diagnostics or {},
            grid_shape=grid.shape,
            membership=membership,
        )

    def _empty(self, system, K, grid, status, message, wall_time) -> RoaEstimate:
        return self.make_estimate(
            system, K, grid, inside=np.zeros(grid.n_points, bool), status=status, message=message, wall_time=wall_time
        )

    def _check_result(self, est, method: str, grid: StateGrid) -> None:
        """An estimate returned by ``method`` must be a :class:`RoaEstimate` over ``grid``.

        Raises
        ------
        TypeError
            ``est`` is not a RoaEstimate (a ``_estimate`` that forgot to return).
        ValueError
            Its mask is over another number of grid points.
        """
        cls = type(self).__name__
        if not isinstance(est, RoaEstimate):
            raise TypeError(
                f"{cls}.{method} returned {type(est).__name__}, not a RoaEstimate (build it with make_estimate)"
            )
        if est.n_points != grid.n_points:
            raise ValueError(
                f"{cls}.{method} returned an estimate over {est.n_points} grid points for a grid "
                f"{grid.shape} of {grid.n_points} points"
            )

    def _check_batch(self, out, n: int, grid: StateGrid) -> None:
        """``_estimate_batch``'s result must be a list (or tuple) of ``n`` RoaEstimate."""
        cls = type(self).__name__
        if not isinstance(out, (list, tuple)):
            raise TypeError(f"{cls}._estimate_batch returned {type(out).__name__}, not a list of {n} RoaEstimate")
        if len(out) != n:
            raise TypeError(f"{cls}._estimate_batch returned {len(out)} estimates for {n} gains")
        for est in out:
            self._check_result(est, "_estimate_batch", grid)

    def _check_grid(self, system: ControlSystem, grid: StateGrid | None) -> StateGrid:
        if grid is None:
            return StateGrid(system)
        if not isinstance(grid, StateGrid):
            raise TypeError(f"grid must be a StateGrid, got {type(grid).__name__}")
        if (
            grid.system_name != system.name
            or grid.ndim != system.n_states
            or not (np.array_equal(grid.lo, system.domain[0]) and np.array_equal(grid.hi, system.domain[1]))
        ):
            raise ValueError(f"grid {grid!r} does not cover the domain of {system.name!r}")
        return grid

    def _check_system(self, system: ControlSystem) -> None:
        if self.requires_polynomial and not system.polynomial:
            raise ValueError(f"estimator {self.name!r} needs polynomial dynamics; {system.name!r} is not polynomial")


class ModeHandoff:
    """A process-wide store that hands an estimator's search for one gain from its grid
    mode to its verified mode and back.

    For an estimator whose verified mode searches exactly as its grid mode does and then
    proves the kept V (``neural``, ``sos``), a comparison that scores one gain in both
    modes would run the same deterministic search twice. The mode that searches first
    :meth:`put` s the search's result under a key of everything it depends on (system,
    gain, grid, the hyperparameters but the certifier's); the other mode :meth:`get` s it:
    exactly what it would have computed. Never the mode that stored it: a repeated
    estimate in one mode searches again, so a determinism check stays a check. Only the
    ``limit`` most recent entries are kept; :meth:`clear` forgets them all.
    """

    MODES = ("grid", "verified")

    def __init__(self, limit: int = 8):
        self._store: OrderedDict[tuple, tuple] = OrderedDict()
        self.limit = int(limit)

    @staticmethod
    def key(
        estimator: RoaEstimator,
        system: ControlSystem,
        K,
        grid: StateGrid,
        *,
        ignore: Sequence[str] = ("certifier", "verify_budget"),
    ) -> tuple:
        """The key of one search: the estimator's name and hyperparameters but ``ignore``,
        the system (:meth:`ControlSystem.key`), the gain and the grid."""
        params = {k: v for k, v in estimator.get_params().items() if k not in ignore}
        return (
            estimator.name,
            json.dumps(params, sort_keys=True, default=str),
            system.key(),
            np.asarray(K, float).tobytes(),
            tuple(grid.shape),
        )

    def get(self, key: tuple, mode: str):
        """The stored search for ``key`` when another of :attr:`MODES` stored it, else None."""
        if mode not in self.MODES or key not in self._store:
            return None
        value, stored_by = self._store[key]
        return value if stored_by != mode else None

    def put(self, key: tuple, mode: str, value) -> None:
        """Store ``value`` (the search for ``key``) as computed by ``mode`` (ignored
        outside :attr:`MODES`)."""
        if mode not in self.MODES:
            return
        self._store[key] = (value, mode)
        self._store.move_to_end(key)
        while len(self._store) > self.limit:
            self._store.popitem(last=False)

    def clear(self) -> None:
        self._store.clear()

    def __len__(self) -> int:
        return len(self._store)


def quadratic_form(P) -> Callable[[np.ndarray], np.ndarray]:
    """``V(x) = x^T P x`` for states ``(N, n)``, returning ``(N,)``; ``V.P`` is a read-only
    copy of P and ``V.gradient(x)`` is ``2 x P``. The Lyapunov function of every
    quadratic estimator.

    It carries the rigorous enclosures the ``verified`` certifier needs (boxes
    ``lo, hi`` of shape ``(M, n)``): ``V.enclose(lo, hi)`` -> ``(vlo, vhi)`` ``(M,)``, the
    exact range over each box up to rounding (:func:`roacompare.interval.quadratic_range`);
    ``V.gradient_enclose(lo, hi)`` -> ``(M, n)`` bounds of ``2 P x``;
    ``V.hessian_enclose(lo, hi)`` -> ``(M, n, n)`` bounds, ``2 P`` exactly. ``V.convex``
    is True when P is positive definite (checked rigorously): ``{V < c}`` is then
    connected and the verified certifier reports all of it. A P that is not symmetric
    is replaced by its symmetric part ``(P + P^T) / 2`` (the same form; ``V.P`` is that
    part), so that the gradient and the enclosures are those of V."""
    P = np.array(P, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise ValueError(f"quadratic_form needs a square matrix P, got shape {P.shape}")
    if not np.array_equal(P, P.T):
        P = 0.5 * (P + P.T)
    P.setflags(write=False)

    def V(x):
        x = np.asarray(x, dtype=float)
        return np.sum((x @ P) * x, axis=-1)

    def gradient(x):
        return 2.0 * (np.asarray(x, dtype=float) @ P)

    def enclose(lo, hi):
        return quadratic_range(P, lo, hi)

    def gradient_enclose(lo, hi):
        g = mat_vec(Interval(2.0 * P), Interval(lo, hi))
        return g.lo, g.hi

    def hessian_enclose(lo, hi):
        H = np.broadcast_to(2.0 * P, np.shape(lo)[:-1] + P.shape)
        return H, H

    V.P = P
    V.gradient = gradient
    V.enclose, V.gradient_enclose, V.hessian_enclose = enclose, gradient_enclose, hessian_enclose
    V.convex = is_positive_definite(P)
    return V


def _sublevel_membership(system, V, level):
    def membership(x):
        x = as_states(system, x)
        return system.in_domain(x) & (V(x) < level)

    return membership


def _replace(est: RoaEstimate, **changes) -> RoaEstimate:
    return dataclasses.replace(est, **changes)
