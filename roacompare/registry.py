"""Estimator registry, fed by the ``roacompare.estimators`` entry-point group.

The built-in estimators register through the same group as any third-party plug-in
(see pyproject.toml); roacompare never imports ``roacompare.estimators`` by module path.
Entry points load lazily: listing the registered names imports no estimator module; a
class is imported when it is asked for (by name, or to tell which are usable,
``available_estimators(installed_only=True)``), and estimator modules import their heavy
dependencies (torch, cvxpy) only when they estimate, so ``required_modules`` decides
"registered but unavailable" versus usable. A plug-in that does not load, is not a
:class:`RoaEstimator` subclass, names itself differently from its entry point, or clashes
with a registered name is refused when it is loaded: it is left out with a
:class:`PluginWarning` naming it, and asking for it by name raises an error that repeats
the reason.
"""

from __future__ import annotations

import importlib.util
import inspect
import warnings
from importlib.metadata import entry_points

from .estimator import RoaEstimator

__all__ = [
    "ENTRY_POINT_GROUP",
    "register_estimator",
    "get_estimator",
    "available_estimators",
    "estimator_class",
    "missing_modules",
    "rejected_plugins",
    "PluginWarning",
]

ENTRY_POINT_GROUP = "roacompare.estimators"

_REGISTRY: dict[str, type[RoaEstimator]] = {}
_ORIGIN: dict[str, str] = {}
_REJECTED: dict[str, str] = {}
_LOADED = False


class PluginWarning(UserWarning):
    """A plug-in was refused at registration."""


def _validate(cls, name: str, origin: str) -> None:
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


def register_estimator(cls: type[RoaEstimator], *, origin: str = "runtime") -> type[RoaEstimator]:
    """Register an estimator class under ``cls.name``.

    Raises
    ------
    TypeError
        The class is not a valid estimator (reason in the message).
    ValueError
        Another class is registered under the same name.
    """
    _load_entry_points()
    name = cls.name if isinstance(getattr(cls, "name", None), str) else repr(cls)
    _resolve(name)  # a pending entry point of that name is loaded first (and clashes)
    _register(cls, name, origin)
    return cls


def _register(cls, name: str, origin: str) -> None:
    _validate(cls, name, origin)
    if name in _REGISTRY and _REGISTRY[name] is not cls:
        raise ValueError(f"estimator name {name!r} from {origin} clashes with the one registered from {_ORIGIN[name]}")
    _REGISTRY[name] = cls
    _ORIGIN[name] = origin


_PENDING: dict[str, object] = {}  # name -> entry point not loaded yet


def _load_entry_points() -> None:
    """Read the entry-point group (names only; nothing is imported)."""
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    seen: dict[str, str] = {}
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (e.name, e.value)):
        if ep.name in seen and seen[ep.name] == ep.value:
            continue  # the same distribution seen twice on sys.path
        if ep.name in seen:
            _REJECTED[ep.name] = (
                f"ValueError: estimator name {ep.name!r} from entry point {ep.value} clashes "
                f"with the one from entry point {seen[ep.name]}"
            )
            warnings.warn(
                f"roacompare refused estimator plug-in {ep.name!r} ({ep.value}): {_REJECTED[ep.name]}",
                PluginWarning,
                stacklevel=3,
            )
            continue
        seen[ep.name] = ep.value
        if ep.name not in _REGISTRY:
            _PENDING[ep.name] = ep


def _resolve(name: str) -> None:
    """Import a pending entry point, validating it (refused with a warning)."""
    ep = _PENDING.pop(name, None)
    if ep is None:
        return
    origin = f"entry point {ep.name} = {ep.value}"
    try:
        _register(ep.load(), ep.name, origin)
    except Exception as exc:  # a broken plug-in must not break the framework
        reason = f"{type(exc).__name__}: {exc}"
        _REJECTED[ep.name] = reason
        warnings.warn(
            f"roacompare refused estimator plug-in {ep.name!r} ({ep.value}): {reason}", PluginWarning, stacklevel=4
        )


def missing_modules(cls: type[RoaEstimator]) -> list[str]:
    """The ``required_modules`` of ``cls`` that are not importable here."""
    return [m for m in cls.required_modules if importlib.util.find_spec(m) is None]


def available_estimators(*, installed_only: bool = False) -> list[str]:
    """Registered estimator names, sorted, without importing any of them; with
    ``installed_only``, only those that load and whose required modules are importable."""
    _load_entry_points()
    if not installed_only:
        return sorted(set(_REGISTRY) | set(_PENDING))
    for name in list(_PENDING):
        _resolve(name)
    return sorted(n for n in _REGISTRY if not missing_modules(_REGISTRY[n]))


def rejected_plugins() -> dict[str, str]:
    """Plug-ins refused at registration (loading every pending one): name -> reason."""
    _load_entry_points()
    for name in list(_PENDING):
        _resolve(name)
    return dict(_REJECTED)


def estimator_class(name: str) -> type[RoaEstimator]:
    """The registered class for ``name`` (imports its module on first use)."""
    _load_entry_points()
    _resolve(name)
    if name in _REGISTRY:
        return _REGISTRY[name]
    if name in _REJECTED:
        raise ValueError(f"estimator plug-in {name!r} was refused at registration: {_REJECTED[name]}")
    raise ValueError(f"unknown estimator {name!r}; available: {', '.join(available_estimators()) or 'none'}")


def get_estimator(estimator, **params) -> RoaEstimator:
    """An estimator instance from a registered name or an instance.

    Parameters
    ----------
    estimator : str or RoaEstimator
        A name (see :func:`available_estimators`) or an instance, returned as is.
    **params
        Hyperparameters for a name; refused with an instance.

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
