"""cvxpy solver settings and status mapping, shared by the estimators that solve conic programs.

One place for which solvers are accepted (:data:`SOLVERS`), their options, the retry and
fallback policy, and the mapping of a cvxpy status to the shared status words
(:class:`~roacompare.estimator.Status`). cvxpy and Clarabel are imported when a problem
is solved, not with this module (an estimator that never solves does not load them).
"""

from __future__ import annotations

import functools
import warnings

from .estimator import EstimationError, Status

__all__ = ["SOLVERS", "check_solver", "solver_options", "solve_status", "SolverBreakdown"]

#: Solvers the SDP/SOS estimators accept (cvxpy names).
SOLVERS = ("CLARABEL", "SCS")
_SOLVER_OPTIONS = {
    "SCS": {"max_iters": 20000, "eps": 1e-7},
    "CLARABEL": {"tol_gap_abs": 1e-7, "tol_gap_rel": 1e-7, "tol_feas": 1e-7},
}
#: A second try with the same solver before the fallback: Clarabel's numerical failures
#: on the SOS V step (a feasible set with little interior) mostly go away with 10x its
#: default static regularization.
_RETRY_OPTIONS = {"CLARABEL": {"static_regularization_constant": 1e-7}}


def solver_options(name: str) -> dict:
    """Options of solver ``name``. Clarabel runs single-threaded where it can: its default
    multithreaded factorization gives the same iterates on these small SDPs (hundreds of
    rows) at about 3x the time."""
    options = dict(_SOLVER_OPTIONS.get(name, {}))
    if name == "CLARABEL" and _clarabel_has_threads():
        options["max_threads"] = 1
    return options


@functools.cache
def _clarabel_has_threads():
    try:
        import clarabel

        return hasattr(clarabel.DefaultSettings(), "max_threads")
    except Exception:  # pragma: no cover - clarabel missing or too old
        return False


def check_solver(name, what: str = "solver", allow_none: bool = False) -> None:
    """Refuse a solver name that is not one of :data:`SOLVERS` (``None`` too, unless
    ``allow_none``), naming the hyperparameter ``what``."""
    if allow_none and name is None:
        return
    if not isinstance(name, str) or name.upper() != name or name not in SOLVERS:
        raise ValueError(f"unknown {what} {name!r}; use one of {SOLVERS}" + (" or None" if allow_none else ""))


class SolverBreakdown(EstimationError):
    """Every solver attempt raised (none returned a status): not a property of the problem."""


def solve_status(problem, solver, fallback):
    """Solve a cvxpy problem with ``solver``, retrying (Clarabel: once more with stronger
    regularization, then ``fallback``) on a solver error or a non-optimal status. Returns
    ``(status_word, message)`` with status_word one of
    ``ok`` / ``inaccurate``; raises :class:`EstimationError` when no solve succeeded."""
    import cvxpy as cp

    messages, solved = [], False
    attempts = [(solver, solver, solver_options(solver))]
    if solver in _RETRY_OPTIONS:
        attempts.append((solver, f"{solver} (regularized)", {**solver_options(solver), **_RETRY_OPTIONS[solver]}))
    if fallback not in (None, solver):
        attempts.append((fallback, fallback, solver_options(fallback)))
    for name, label, options in attempts:
        try:
            with warnings.catch_warnings():
                # an inaccurate solve is reported through the status, not a warning
                warnings.simplefilter("ignore", UserWarning)
                # warm_start=False: cvxpy would otherwise update the cached Clarabel
                # instance in place, and results would depend on the gains solved before
                # (a batch would differ from single estimates).
                problem.solve(solver=name, warm_start=False, **options)
        except cp.error.SolverError as exc:
            messages.append(f"{label}: solver error ({exc})")
            continue
        st = problem.status
        if st == cp.OPTIMAL:
            return Status.OK, "; ".join(messages + [f"{label}: optimal"])
        if st == cp.OPTIMAL_INACCURATE:
            return Status.INACCURATE, "; ".join(messages + [f"{label}: optimal_inaccurate"])
        messages.append(f"{label}: {st}")
        solved = True
    raise (EstimationError if solved else SolverBreakdown)("; ".join(messages))
