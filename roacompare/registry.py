"""The registries of estimators and systems: the same verbs for both, fed by entry points.

Estimators (group ``roacompare.estimators``: a :class:`RoaEstimator` subclass) and
systems (group ``roacompare.systems``: a factory ``factory(**params) -> ControlSystem``)
are registered the same way: built-ins through the same entry-point groups as any
third-party plug-in (see pyproject.toml), and in-process through
:func:`register_estimator` / :func:`register_system`. The framework never imports
``roacompare.estimators`` or ``roacompare.models`` by module path.

Entry points load lazily: listing names imports no plug-in module; an estimator class or
a system factory is imported when it is asked for. A plug-in that does not load, is
malformed, or clashes with a registered name is refused when it is loaded: it is left out
with a :class:`PluginWarning` naming it, and asking for it by name raises an error that
repeats the reason.
"""

from __future__ import annotations

import importlib.util
import inspect
import warnings
from collections.abc import Callable
from importlib.metadata import entry_points

from .estimator import RoaEstimator
from .systems import ControlSystem, attach_factory

__all__ = [
    "ENTRY_POINT_GROUP",
    "SYSTEM_ENTRY_POINT_GROUP",
    "register_estimator",
    "get_estimator",
    "available_estimators",
    "estimator_class",
    "missing_modules",
    "rejected_plugins",
    "register_system",
    "get_system",
    "available_systems",
    "system_factory",
    "PluginWarning",
]

ENTRY_POINT_GROUP = "roacompare.estimators"
SYSTEM_ENTRY_POINT_GROUP = "roacompare.systems"


class PluginWarning(UserWarning):
    """A plug-in was refused at registration."""


class _Group:
    """The names of one entry-point group: entry points read but not loaded yet
    (``pending``), registered objects with where they came from, and refused plug-ins
    with the reason. ``validate(obj, name, origin)`` raises for a malformed plug-in."""

    def __init__(self, kind: str, group: str, validate: Callable[[object, str, str], None]):
        self.kind, self.group, self.validate = kind, group, validate
        self.registered: dict[str, object] = {}
        self.origin: dict[str, str] = {}
        self.pending: dict[str, object] = {}
        self.rejected: dict[str, str] = {}
        self.scanned = False

    def copy(self) -> _Group:
        """An independent copy (tests isolate their registrations with it)."""
        new = _Group(self.kind, self.group, self.validate)
        new.registered, new.origin = dict(self.registered), dict(self.origin)
        new.pending, new.rejected, new.scanned = dict(self.pending), dict(self.rejected), self.scanned
        return new

    def _refuse(self, name: str, value: str, reason: str, stacklevel: int) -> None:
        self.rejected[name] = reason
        warnings.warn(
            f"roacompare refused {self.kind} plug-in {name!r} ({value}): {reason}", PluginWarning, stacklevel=stacklevel
        )

    def scan(self) -> None:
        """Read the entry-point group (names only; nothing is imported)."""
        if self.scanned:
            return
        self.scanned = True
        seen: dict[str, str] = {}
        for ep in sorted(entry_points(group=self.group), key=lambda e: (e.name, e.value)):
            if ep.name in seen and seen[ep.name] == ep.value:
                continue  # the same distribution seen twice on sys.path
            if ep.name in seen:
                reason = (
                    f"ValueError: {self.kind} name {ep.name!r} from entry point {ep.value} clashes "
                    f"with the one from entry point {seen[ep.name]}"
                )
                self._refuse(ep.name, ep.value, reason, stacklevel=4)
                continue
            seen[ep.name] = ep.value
            if ep.name not in self.registered:
                self.pending[ep.name] = ep

    def resolve(self, name: str) -> None:
        """Import a pending entry point, validating it (refused with a warning)."""
        ep = self.pending.pop(name, None)
        if ep is None:
            return
        try:
            self.add(ep.load(), ep.name, f"entry point {ep.name} = {ep.value}")
        except Exception as exc:  # a broken plug-in must not break the framework
            self._refuse(ep.name, ep.value, f"{type(exc).__name__}: {exc}", stacklevel=5)

    def resolve_all(self) -> None:
        self.scan()
        for name in list(self.pending):
            self.resolve(name)

    def add(self, obj, name: str, origin: str) -> None:
        self.validate(obj, name, origin)
        if name in self.registered and self.registered[name] is not obj:
            raise ValueError(
                f"{self.kind} name {name!r} from {origin} clashes with the one already registered from "
                f"{self.origin[name]}"
            )
        self.registered[name] = obj
        self.origin[name] = origin

    def register(self, obj, name: str, origin: str) -> None:
        self.scan()
        self.resolve(name)  # a pending entry point of that name is loaded first (and clashes)
        self.add(obj, name, origin)

    def names(self) -> list[str]:
        self.scan()
        return sorted(set(self.registered) | set(self.pending))

    def get(self, name: str):
        self.scan()
        self.resolve(name)
        if name in self.registered:
            return self.registered[name]
        if name in self.rejected:
            raise ValueError(f"{self.kind} plug-in {name!r} was refused at registration: {self.rejected[name]}")
        raise ValueError(f"unknown {self.kind} {name!r}; available: {', '.join(self.names()) or 'none'}")


# ----------------------------------------------------------------------------- estimators
def _validate_estimator(cls, name: str, origin: str) -> None:
    if not (inspect.isclass(cls) and issubclass(cls, RoaEstimator)):
        raise TypeError(f"plug-in {name!r} ({origin}) is not a RoaEstimator subclass: {cls!r}")
    if inspect.isabstract(cls):
        raise TypeError(f"plug-in {name!r} ({origin}) is abstract (missing {sorted(cls.__abstractmethods__)})")
    if cls.name != name:
        raise TypeError(
            f"plug-in {name!r} ({origin}) declares name {cls.name!r}; the entry-point "
            f"name and the class's `name` must agree"
        )
    for attr, kind in (
        ("certified", bool),
        ("requires_polynomial", bool),
        ("supports_batch", bool),
        ("supports_device", bool),
        ("stochastic", bool),
        ("required_modules", tuple),
        ("certifier_modes", tuple),
    ):
        if not isinstance(getattr(cls, attr), kind):
            raise TypeError(f"plug-in {name!r} ({origin}): capability {attr!r} must be a {kind.__name__}")
    if cls.certifier_modes and "certifier" not in cls.param_names():
        raise TypeError(f"plug-in {name!r} ({origin}) declares certifier_modes but takes no `certifier`")
    cls.param_names()  # raises for positional hyperparameters
    if cls.stochastic and "seed" not in cls.param_names():
        raise TypeError(f"plug-in {name!r} ({origin}) is stochastic but takes no `seed`")


_ESTIMATORS = _Group("estimator", ENTRY_POINT_GROUP, _validate_estimator)


def register_estimator(cls: type[RoaEstimator], *, origin: str = "runtime") -> type[RoaEstimator]:
    """Register an estimator class under ``cls.name``.

    Returns
    -------
    type
        ``cls`` (so the function serves as a class decorator).

    Raises
    ------
    TypeError
        The class is not a valid estimator (reason in the message).
    ValueError
        Another class is registered under the same name.
    """
    name = cls.name if isinstance(getattr(cls, "name", None), str) else repr(cls)
    _ESTIMATORS.register(cls, name, origin)
    return cls


def missing_modules(cls: type[RoaEstimator]) -> list[str]:
    """The ``required_modules`` of ``cls`` that are not importable here."""
    return [m for m in cls.required_modules if importlib.util.find_spec(m) is None]


def available_estimators(*, installed_only: bool = False) -> list[str]:
    """Registered estimator names, sorted, without importing any of them; with
    ``installed_only``, only those that load and whose required modules are importable."""
    if not installed_only:
        return _ESTIMATORS.names()
    _ESTIMATORS.resolve_all()
    return sorted(n for n, cls in _ESTIMATORS.registered.items() if not missing_modules(cls))


def rejected_plugins() -> dict[str, str]:
    """Estimator and system plug-ins refused at registration (loading every pending one):
    name -> reason (a system's name is prefixed ``system:``)."""
    _ESTIMATORS.resolve_all()
    _SYSTEMS.resolve_all()
    return {**_ESTIMATORS.rejected, **{f"system:{k}": v for k, v in _SYSTEMS.rejected.items()}}


def estimator_class(name: str) -> type[RoaEstimator]:
    """The registered class for ``name`` (imports its module on first use).

    Raises
    ------
    ValueError
        Unknown name (the message lists the available ones), or a refused plug-in.
    """
    return _ESTIMATORS.get(name)


def get_estimator(estimator, **params) -> RoaEstimator:
    """An estimator instance from a registered name or an instance.

    Parameters
    ----------
    estimator : str or RoaEstimator
        A name (see :func:`available_estimators`) or an instance, returned as is.
    **params
        Hyperparameters for a name; refused with an instance.

    Returns
    -------
    RoaEstimator

    Raises
    ------
    ValueError
        Unknown name (the message lists the available ones).
    TypeError
        Unknown hyperparameter, or hyperparameters given with an instance.
    ImportError
        The estimator's required modules are not installed.
    """
    if isinstance(estimator, RoaEstimator):
        if params:
            raise TypeError(
                f"hyperparameters {sorted(params)} given with an estimator instance; "
                f"construct the instance with them instead"
            )
        return estimator
    if not isinstance(estimator, str):
        raise TypeError(f"estimator must be a name or a RoaEstimator instance, got {type(estimator).__name__}")
    cls = estimator_class(estimator)
    missing = missing_modules(cls)
    if missing:
        raise ImportError(f"estimator {estimator!r} needs the modules {missing}, which are not installed")
    known = cls.param_names()
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise TypeError(f"estimator {estimator!r} has no hyperparameter(s) {unknown}; its hyperparameters are {known}")
    return cls(**params)


# ----------------------------------------------------------------------------- systems
def _validate_system(factory, name: str, origin: str) -> None:
    if not callable(factory):
        raise TypeError(f"system factory for {name!r} ({origin}) must be callable, got {factory!r}")


_SYSTEMS = _Group("system", SYSTEM_ENTRY_POINT_GROUP, _validate_system)

#: The paper's order, then the validation benchmark; other systems follow by name.
_ORDER = ("pendulum_a", "pendulum_b", "vehicle_steering", "aircraft_pitch", "van_der_pol")


def register_system(name: str, factory: Callable[..., ControlSystem], *, origin: str = "runtime") -> None:
    """Register a system factory under ``name`` for this process.

    ``factory(**params)`` returns the :class:`ControlSystem` (named ``name``) with the
    given parameter values; called with no arguments it gives the defaults. Plug-in
    packages register through the entry-point group ``roacompare.systems`` instead, which
    every process (process pools, Dask workers) reads.

    Raises
    ------
    ValueError
        The name is taken by another factory.
    TypeError
        ``factory`` is not callable.
    """
    _SYSTEMS.register(factory, name, origin)


def available_systems() -> list[str]:
    """Names of every registered system: the paper's benchmarks first, in its order."""
    return sorted(_SYSTEMS.names(), key=lambda n: (_ORDER.index(n) if n in _ORDER else len(_ORDER), n))


def system_factory(name: str) -> Callable[..., ControlSystem]:
    """The registered factory for ``name`` (imports its module on first use).

    Raises
    ------
    ValueError
        Unknown name (the message lists the available ones), or a refused plug-in.
    """
    return _SYSTEMS.get(name)


def get_system(name: str, **overrides: float) -> ControlSystem:
    """Build a registered system by name, optionally with changed parameters.

    Parameters
    ----------
    name : str
        One of :func:`available_systems`.
    **overrides : float
        Parameter values replacing the documented defaults, e.g.
        ``get_system("pendulum_a", mass=0.4)``. Input limits and normalizations that
        the system defines from nominal values stay fixed unless overridden
        themselves (``u_max``).

    Returns
    -------
    ControlSystem

    Raises
    ------
    ValueError
        Unknown system, unknown parameter, or a value that is not finite or outside the
        parameter's physical range.
    TypeError
        The factory returned something other than a ControlSystem.
    """
    if not isinstance(name, str):
        raise TypeError(f"system name must be a string, got {type(name).__name__}")
    factory = system_factory(name)
    system = factory()
    if not isinstance(system, ControlSystem):
        raise TypeError(f"system factory {name!r} returned {type(system).__name__}, not a ControlSystem")
    system = attach_factory(system, name, factory)
    return system.with_params(**overrides) if overrides else system


def benchmark(name: str, **overrides: float) -> ControlSystem:
    """Deprecated alias of :func:`get_system` (kept for one version)."""
    warnings.warn("roacompare.benchmark is deprecated; use roacompare.get_system", DeprecationWarning, stacklevel=2)
    return get_system(name, **overrides)


def benchmarks() -> list[str]:
    """Deprecated alias of :func:`available_systems` (kept for one version)."""
    warnings.warn(
        "roacompare.benchmarks is deprecated; use roacompare.available_systems", DeprecationWarning, stacklevel=2
    )
    return available_systems()
