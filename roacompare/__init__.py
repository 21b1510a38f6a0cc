"""roacompare: compare region-of-attraction estimators and synthesize gains with any of them.

This package's namespace is the user API: systems (:func:`get_system`), the closed loop
and LQR, grids, estimators (:func:`get_estimator`), the certifier, the simulated reference
ROA, the PSO synthesis and the experiment runner (:func:`run_experiment`). What estimator
and system plug-ins need is in :mod:`roacompare.plugin`. The framework knows no concrete
estimator; estimators arrive through the ``roacompare.estimators`` entry-point group
(:mod:`roacompare.registry`).

Vocabulary, used the same way everywhere: *system* (a :class:`ControlSystem`), *x* (states,
rows of shape ``(N, n)``), *u* (inputs ``(N, m)``), *K* (a feedback gain ``(m, n)``, input
``u = clip(-K x, -u_max, u_max)``), *domain* (the state box S), *grid* (a
:class:`StateGrid` over the domain), *level* (the certified value c of a Lyapunov function
V, the estimate being ``{V < c}``), *estimate* (a :class:`RoaEstimate`).
"""

import warnings

from . import plugin
from ._version import __version__
from .certify import Certificate, certify_lyapunov, certify_values
from .closedloop import ClosedLoop
from .estimator import EstimationError, RoaEstimate, RoaEstimator, Status
from .grid import StateGrid
from .lqr import cost_matrix, lqr_cost, lqr_costs, lqr_gain
from .pso import PsoResult, particle_swarm
from .reference import ReferenceRoa, reference_roa
from .registry import (
    PluginWarning,
    available_estimators,
    available_systems,
    benchmark,
    benchmarks,
    estimator_class,
    get_estimator,
    get_system,
    register_estimator,
    register_system,
)
from .synthesis import OBJECTIVES, SynthesisResult, synthesize
from .systems import ControlSystem, Param

__all__ = [
    "__version__",
    "ControlSystem",
    "Param",
    "get_system",
    "available_systems",
    "register_system",
    "ClosedLoop",
    "cost_matrix",
    "lqr_cost",
    "lqr_costs",
    "lqr_gain",
    "StateGrid",
    "EstimationError",
    "RoaEstimate",
    "RoaEstimator",
    "Status",
    "Certificate",
    "certify_lyapunov",
    "certify_values",
    "ReferenceRoa",
    "reference_roa",
    "PluginWarning",
    "available_estimators",
    "estimator_class",
    "get_estimator",
    "register_estimator",
    "PsoResult",
    "particle_swarm",
    "OBJECTIVES",
    "SynthesisResult",
    "synthesize",
    "run_experiment",
    "load_results",
    # deprecated aliases, kept for one version
    "benchmark",
    "benchmarks",
]

#: Names that moved to :mod:`roacompare.plugin` (plug-in internals), reachable here for
#: one version with a DeprecationWarning.
_MOVED_TO_PLUGIN = ("ModeHandoff", "check_count", "quadratic_form", "as_gain", "as_gains", "as_states", "rk4_held",
                    "rk4_step")  # fmt: skip


def __getattr__(name):
    # The experiment pipeline (pandas, the kinds, the runner) loads on first use: the
    # library needs none of it to estimate, and worker processes start faster without.
    if name in ("run_experiment", "load_results"):
        from .pipeline import api

        return getattr(api, name)
    if name in _MOVED_TO_PLUGIN:
        warnings.warn(
            f"roacompare.{name} is deprecated; use roacompare.plugin.{name}", DeprecationWarning, stacklevel=2
        )
        return getattr(plugin, name)
    raise AttributeError(f"module 'roacompare' has no attribute {name!r}")
