"""Everything an estimator or system plug-in needs, in one module.

A plug-in imports from here (and the user API, ``roacompare``), never from the
framework's other modules: ``from roacompare.plugin import RoaEstimator, certify_lyapunov``.
The built-in estimators do the same. What the names are:

* the contract: :class:`RoaEstimator`, its result :class:`RoaEstimate`, the status words
  :class:`Status`, :class:`EstimationError` (a failed estimate, not a crash),
  :func:`check_count` (the shared validation of count hyperparameters) and
  :class:`ModeHandoff` (a search shared between certifier modes);
* the certifier: :func:`certify_lyapunov` (the front end), :func:`certify_values`,
  :class:`Certificate`, the mode names :data:`MODES`, :func:`odd_successors`,
  :func:`quadratic_form` (V = x^T P x with its enclosure hooks); the verified mode's
  :data:`HOOKS`, :class:`VerificationUnavailable` and :func:`declares_convex`;
* rigorous arithmetic: the module :mod:`interval <roacompare.interval>` and its
  :class:`Interval`, :class:`Dual`, :data:`REL`, :func:`bisect_widest`, :func:`mat_vec`,
  :func:`is_positive_definite`;
* the closed loop and LQR: :class:`ClosedLoop`, :func:`as_gain`, :func:`as_gains`,
  :func:`as_states`, :func:`rk4_held`, :func:`rk4_step`, :func:`lqr_gain`,
  :func:`cost_matrix`, :func:`strict_cost_matrix`;
* grids and the simulated reference: :class:`StateGrid`, :func:`reference_roa`,
  :func:`reference_roas`, :func:`simulate_membership`;
* conic programs: :data:`SOLVERS`, :func:`check_solver`, :func:`solver_options`,
  :func:`solve_status`, :class:`SolverBreakdown`;
* systems: :class:`ControlSystem`, :class:`Param`, :data:`HINTS`, :func:`resolve_params`
  (a factory's parameters with overrides), and the registries' :func:`register_estimator`,
  :func:`register_system`, :class:`PluginWarning`.

The conformance suite a plug-in author runs is :mod:`roacompare.testing`.
"""

from __future__ import annotations

from . import interval
from .certify import MODES, Certificate, certify_lyapunov, certify_values, odd_successors
from .closedloop import STABILITY_MARGIN, ClosedLoop, as_gain, as_gains, as_states, rk4_held, rk4_step
from .estimator import EstimationError, ModeHandoff, RoaEstimate, RoaEstimator, Status, check_count, quadratic_form
from .grid import StateGrid
from .interval import (
    ETA,
    REL,
    STEP,
    Dual,
    Interval,
    bisect_widest,
    cr_delta,
    cr_from_bounds,
    cr_matmul,
    cr_mul,
    cr_to_bounds,
    cr_widen,
    is_positive_definite,
    mat_vec,
    step_down,
    step_up,
)
from .lqr import cost_matrix, lqr_gain, strict_cost_matrix
from .reference import reference_roa, reference_roas, simulate_membership
from .registry import PluginWarning, register_estimator, register_system
from .solvers import SOLVERS, SolverBreakdown, check_solver, solve_status, solver_options
from .systems import HINTS, ControlSystem, Param, resolve_params
from .verify import HOOKS, VerificationUnavailable, declares_convex

__all__ = [
    "RoaEstimator",
    "RoaEstimate",
    "Status",
    "EstimationError",
    "check_count",
    "ModeHandoff",
    "certify_lyapunov",
    "certify_values",
    "Certificate",
    "MODES",
    "odd_successors",
    "quadratic_form",
    "HOOKS",
    "VerificationUnavailable",
    "declares_convex",
    "interval",
    "Interval",
    "Dual",
    "REL",
    "STEP",
    "ETA",
    "step_down",
    "step_up",
    "cr_from_bounds",
    "cr_to_bounds",
    "cr_mul",
    "cr_matmul",
    "cr_widen",
    "cr_delta",
    "bisect_widest",
    "mat_vec",
    "is_positive_definite",
    "ClosedLoop",
    "STABILITY_MARGIN",
    "as_gain",
    "as_gains",
    "as_states",
    "rk4_held",
    "rk4_step",
    "lqr_gain",
    "cost_matrix",
    "strict_cost_matrix",
    "StateGrid",
    "reference_roa",
    "reference_roas",
    "simulate_membership",
    "SOLVERS",
    "check_solver",
    "solver_options",
    "solve_status",
    "SolverBreakdown",
    "ControlSystem",
    "Param",
    "HINTS",
    "resolve_params",
    "register_estimator",
    "register_system",
    "PluginWarning",
]
