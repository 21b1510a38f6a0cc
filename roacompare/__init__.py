"""roacompare: compare region-of-attraction estimators and synthesize gains with any of them.

The framework (this package) knows no concrete estimator; estimators arrive through the
``roacompare.estimators`` entry-point group (:mod:`roacompare.registry`).

Vocabulary, used the same way everywhere: *system* (a :class:`ControlSystem`), *x* (states,
rows of shape ``(N, n)``), *u* (inputs ``(N, m)``), *K* (a feedback gain ``(m, n)``, input
``u = clip(-K x, -u_max, u_max)``), *domain* (the state box S), *grid* (a
:class:`StateGrid` over the domain), *level* (the certified value c of a Lyapunov function
V, the estimate being ``{V < c}``), *estimate* (a :class:`RoaEstimate`).
"""

from ._version import __version__  # noqa: F401  (one source: pyproject reads it too)
from .certify import Certificate, certify, certify_lyapunov
from .closedloop import ClosedLoop, as_gain, as_gains, as_states, rk4_held, rk4_step
from .estimator import EstimationError, ModeHandoff, RoaEstimate, RoaEstimator, Status, check_count, quadratic_form
from .grid import StateGrid
from .lqr import cost_matrix, lqr_cost, lqr_costs, lqr_gain
from .registry import PluginWarning, available_estimators, estimator_class, get_estimator, register_estimator
from .systems import ControlSystem, Param, benchmark, benchmarks, register_system

__all__ = [
    "ControlSystem",
    "Param",
    "benchmark",
    "benchmarks",
    "register_system",
    "ClosedLoop",
    "as_gain",
    "as_gains",
    "as_states",
    "rk4_held",
    "rk4_step",
    "cost_matrix",
    "lqr_cost",
    "lqr_costs",
    "lqr_gain",
    "StateGrid",
    "EstimationError",
    "ModeHandoff",
    "RoaEstimate",
    "RoaEstimator",
    "Status",
    "check_count",
    "quadratic_form",
    "Certificate",
    "certify",
    "certify_lyapunov",
    "PluginWarning",
    "available_estimators",
    "estimator_class",
    "get_estimator",
    "register_estimator",
]

from .pso import PsoResult, pso  # noqa: E402
from .synthesis import OBJECTIVES, SynthesisResult, synthesize  # noqa: E402

__all__ += ["PsoResult", "pso", "OBJECTIVES", "SynthesisResult", "synthesize"]

__all__ += ["run_experiment", "load_results"]


def __getattr__(name):
    # the experiment runner (pandas, the kinds) loads on first use, not with the package
    if name in ("run_experiment", "load_results"):
        from . import report

        return getattr(report, name)
    raise AttributeError(f"module 'roacompare' has no attribute {name!r}")
