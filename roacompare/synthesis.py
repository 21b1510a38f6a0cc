"""Gain synthesis: PSO over the gain range on the paper's weighted objective.

``fitness(K) = w1 J(K) / J(K_LQR) - w2 |R(K)| / |R(K_LQR)|``, +inf for a gain that is not
Schur stable or whose estimate failed, with R from any estimator (name or instance) on
a fixed grid. Named objectives: ``K_LQR`` (Riccati, no search), ``K_max`` (w = (0, 1)),
``K_O`` (w1, w2 > 0, default (1, 1)).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .closedloop import as_gain
from .estimator import EstimationError, RoaEstimate, RoaEstimator, Status
from .grid import StateGrid
from .lqr import lqr_cost, lqr_costs, lqr_gain
from .pso import check_settings, particle_swarm
from .registry import get_estimator
from .systems import ControlSystem

__all__ = ["synthesize", "SynthesisResult", "RoaFitness", "OBJECTIVES"]

#: Named objectives and their weights (K_O's are configurable).
OBJECTIVES = {"K_LQR": (1.0, 0.0), "K_max": (0.0, 1.0), "K_O": (1.0, 1.0)}


@dataclass(frozen=True, eq=False)
class SynthesisResult:
    """Result of :func:`synthesize`.

    Attributes
    ----------
    objective : str
        ``K_LQR``, ``K_max``, ``K_O`` or ``custom``.
    weights : (w1, w2)
    K : array (m, n)
    fitness, J : float
    count, fraction : ROA size of K (grid points, fraction of the grid)
    J_lqr, count_lqr : the same for K_LQR
    pct_cost, pct_roa : % increase in LQR cost and ROA with respect to K_LQR
    iterations, evaluations : PSO effort (0 for K_LQR)
    estimates : number of estimator calls (after the cache)
    stop_reason : str
    pso_parameters : tuple
    seed : int
    wall_time : float
        Seconds for the whole synthesis.
    estimate_time : float
        Seconds inside the estimator.
    cost_time : float
        Seconds computing LQR costs (Lyapunov equations); the rest of ``wall_time`` is
        the PSO itself.
    failures : int
        Gains whose estimate failed (counted as +inf fitness).
    estimate : RoaEstimate
        The estimate of the final K.
    visited : dict of arrays or None
        ``K`` (E, m, n), ``J`` (E,), ``count`` (E,), ``fitness`` (E,) over every gain
        evaluated, when ``record=True``; ``count`` is -1 where the gain has no ROA size
        (unstable, its estimate failed, or the ROA term has weight 0).
    """

    objective: str
    weights: tuple[float, float]
    K: np.ndarray
    fitness: float
    J: float
    count: int
    fraction: float
    J_lqr: float
    count_lqr: int
    pct_cost: float
    pct_roa: float
    iterations: int
    evaluations: int
    estimates: int
    stop_reason: str
    pso_parameters: tuple
    seed: int
    wall_time: float
    estimate_time: float
    cost_time: float
    failures: int
    estimate: RoaEstimate = field(repr=False)
    visited: dict | None = field(default=None, repr=False)
    messages: tuple[str, ...] = ()

    def to_record(self) -> dict[str, Any]:
        """Flat dict for a CSV row (timings in ``*_time_s`` columns)."""
        return {
            "objective": self.objective,
            "w1": self.weights[0],
            "w2": self.weights[1],
            "K": json.dumps(np.round(self.K, 12).tolist()),
            "fitness": self.fitness,
            "J": self.J,
            "count": self.count,
            "fraction": self.fraction,
            "J_lqr": self.J_lqr,
            "count_lqr": self.count_lqr,
            "pct_cost": self.pct_cost,
            "pct_roa": self.pct_roa,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "estimates": self.estimates,
            "stop_reason": self.stop_reason,
            "pso_parameters": json.dumps(list(self.pso_parameters)),
            "seed": self.seed,
            "failures": self.failures,
            "status": self.estimate.status,
            "message": "; ".join(self.messages),
            "wall_time_s": self.wall_time,
            "estimate_time_s": self.estimate_time,
            "cost_time_s": self.cost_time,
        }


class RoaFitness:
    """The batch fitness of the paper with an estimate cache keyed by gain.

    Parameters
    ----------
    system, estimator, grid : as in :func:`synthesize`
    weights : (w1, w2)
    """

    def __init__(self, system: ControlSystem, estimator: RoaEstimator, grid: StateGrid, weights: tuple[float, float]):
        self.system, self.estimator, self.grid = system, estimator, grid
        self.weights = weights
        self.cache: dict[bytes, RoaEstimate] = {}
        self.estimate_time = 0.0
        self.cost_time = 0.0
        self.calls = 0
        self.failures = 0
        self.messages: list[str] = []
        self.K_lqr = lqr_gain(system)
        self.J_lqr = lqr_cost(system, self.K_lqr)
        base = self.estimates(self.K_lqr[None])[0]
        if not base.ok:
            raise EstimationError(f"estimator {estimator.name!r} failed at K_LQR on {system.name!r}: {base.message}")
        self.lqr_estimate = base
        self.count_lqr = base.count
        if self.count_lqr == 0 and weights[1] != 0:
            raise ValueError(
                f"estimator {estimator.name!r} finds an empty ROA at K_LQR on "
                f"{system.name!r}: the ROA term |R(K)|/|R(K_LQR)| is undefined"
            )

    def estimates(self, Ks: np.ndarray) -> list[RoaEstimate]:
        """Estimates for gains ``(G, m, n)``, computing only those not cached."""
        keys = [np.ascontiguousarray(K).tobytes() for K in Ks]
        uniq: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k not in self.cache:
                uniq.setdefault(k, i)
        if uniq:
            idx = list(uniq.values())
            t0 = time.perf_counter()
            try:
                out = self.estimator.estimate_batch(self.system, Ks[idx], self.grid)
            except Exception:  # isolate the gain(s) that raise; the search goes on
                out = [self._guarded(Ks[i]) for i in idx]
            self.estimate_time += time.perf_counter() - t0
            self.calls += len(idx)
            for i, est in zip(idx, out):
                if est.status == Status.FAILED:
                    self.failures += 1
                    if len(self.messages) < 5:
                        self.messages.append(f"K={np.round(Ks[i], 6).tolist()}: {est.message}")
                self.cache[keys[i]] = est
        return [self.cache[k] for k in keys]

    def _guarded(self, K):
        try:
            return self.estimator.estimate(self.system, K, self.grid)
        except Exception as exc:
            return self.estimator.make_estimate(
                self.system,
                K,
                self.grid,
                inside=np.zeros(self.grid.n_points, bool),
                status=Status.FAILED,
                message=f"{type(exc).__name__}: {exc}",
            )

    def __call__(self, X: np.ndarray) -> np.ndarray:
        m, n = self.system.n_inputs, self.system.n_states
        Ks = X.reshape(-1, m, n)
        t0 = time.perf_counter()
        J = lqr_costs(self.system, Ks)
        self.cost_time += time.perf_counter() - t0
        w1, w2 = self.weights
        F = np.full(len(Ks), np.inf)
        stable = np.isfinite(J)
        if w2 == 0:
            F[stable] = w1 * J[stable] / self.J_lqr
            return F
        ests = self.estimates(Ks[stable])
        counts = np.array([e.count if e.ok else -1 for e in ests])
        vals = w1 * J[stable] / self.J_lqr - w2 * counts / self.count_lqr
        F[stable] = np.where(counts >= 0, vals, np.inf)
        return F


def synthesize(
    system: ControlSystem,
    estimator,
    weights=None,
    *,
    objective: str | None = None,
    particles: int = 20,
    seed: int = 0,
    grid: StateGrid | None = None,
    gain_range=None,
    max_iter: int = 15000,
    patience: int = 100,
    variant: str = "trelea",
    parameters=None,
    include_lqr: bool = True,
    record: bool = False,
    gbest_update: str = "iteration",
) -> SynthesisResult:
    """Synthesize a gain that minimizes ``w1 J(K)/J(K_LQR) - w2 |R(K)|/|R(K_LQR)|``.

    Parameters
    ----------
    system : ControlSystem
    estimator : str or RoaEstimator
        Any registered estimator name or an instance.
    weights : (w1, w2), optional
        Non-negative, not both zero. Default: the named objective's (K_O: (1, 1)).
    objective : {"K_LQR", "K_max", "K_O"}, optional
        Named objective; with explicit ``weights`` it only names the result. K_LQR
        returns the Riccati gain without a search (its weights, if given, are (w1 > 0, 0)).
        Without it the result is named ``K_max`` or ``K_O`` when the weights are that
        objective's, else ``custom``; weights alone always search (``(1, 0)`` too).
    particles, seed, max_iter, patience, variant, parameters
        PSO settings (:func:`roacompare.pso.pso`); the paper's rule is max_iter 15000,
        patience 100.
    grid : StateGrid, optional
        Default ``StateGrid(system)``.
    gain_range : (lo, hi), optional
        Default ``system.gain_range``.
    include_lqr : bool
        Put K_LQR (clipped to the gain range) in the initial swarm, so the result is never
        worse than K_LQR on the objective (the paper starts from random positions only;
        False reproduces that).
    record : bool
        Keep every evaluated gain with J, ROA count and fitness (Pareto fronts).
    gbest_update : {"iteration", "particle"}
        gbest once per iteration (default; one batched estimate per iteration) or inside
        the particle loop, as the paper's Algorithm 1 (:func:`roacompare.pso.pso`).

    Returns
    -------
    SynthesisResult

    Raises
    ------
    ValueError
        Unknown objective, bad weights, bad gain range, bad PSO settings, a grid of
        another system, an estimator that cannot serve the system (all before any
        estimate), or an empty ROA at K_LQR when the ROA term is weighted.
    """
    if objective is not None and objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; use one of {list(OBJECTIVES)}")
    if weights is None:
        weights = OBJECTIVES[objective or "K_O"]
        objective = objective or "K_O"
    try:
        if isinstance(weights, (str, bytes)):  # "12" would be (1, 2)
            raise TypeError
        w1, w2 = (float(w) for w in weights)
    except (TypeError, ValueError):
        raise ValueError(f"weights must be two numbers (w1, w2), got {weights!r}") from None
    if not (math.isfinite(w1) and math.isfinite(w2)) or w1 < 0 or w2 < 0 or w1 == w2 == 0:
        raise ValueError(f"weights must be finite, non-negative and not both zero, got {weights!r}")
    if objective == "K_LQR" and w2 != 0:
        raise ValueError(f"objective 'K_LQR' is the Riccati gain, whose weights are (w1, 0); got {weights!r}")
    if objective is None:
        objective = next((k for k, v in OBJECTIVES.items() if v == (w1, w2) and k != "K_LQR"), "custom")
    check_settings(
        particles=particles,
        max_iter=max_iter,
        patience=patience,
        variant=variant,
        parameters=parameters,
        seed=seed,
        gbest_update=gbest_update,
    )
    est = get_estimator(estimator)
    grid = est._check_grid(system, grid)
    est._check_system(system)
    try:
        lo, hi = system.gain_range if gain_range is None else gain_range
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    except (TypeError, ValueError):
        raise ValueError(f"gain_range must be two arrays (lo, hi) of numbers, got {gain_range!r}") from None
    shape = (system.n_inputs, system.n_states)
    if lo.size != np.prod(shape) or hi.size != np.prod(shape):
        raise ValueError(f"gain_range bounds must have {np.prod(shape)} entries (shape {shape})")
    t0 = time.perf_counter()
    fit = RoaFitness(system, est, grid, (w1, w2))
    if objective == "K_LQR":
        K = fit.K_lqr
        res = None
    else:
        res = particle_swarm(
            fit,
            lo.ravel(),
            hi.ravel(),
            particles=particles,
            max_iter=max_iter,
            patience=patience,
            variant=variant,
            parameters=parameters,
            seed=seed,
            record=record,
            gbest_update=gbest_update,
            init=fit.K_lqr.reshape(1, -1) if include_lqr else None,
        )
        K = as_gain(system, res.x.reshape(shape))
    final = fit.estimates(K[None])[0]
    J = lqr_cost(system, K)
    visited = None
    if record and res is not None:
        Ks = res.visited.reshape((-1,) + shape)
        Jv = lqr_costs(system, Ks)
        # -1 where there is no ROA size: an unstable gain, an unweighted ROA term, or a
        # failed estimate (a 0 would read as a genuine empty set, e.g. on a Pareto front)
        ests = [
            fit.cache[np.ascontiguousarray(k).tobytes()] if np.isfinite(j) and w2 != 0 else None for k, j in zip(Ks, Jv)
        ]
        counts = np.array([e.count if e is not None and e.ok else -1 for e in ests])
        visited = {"K": Ks, "J": Jv, "count": counts, "fitness": res.visited_fitness}
    count = final.count if final.ok else 0
    return SynthesisResult(
        objective=objective,
        weights=(w1, w2),
        K=K,
        fitness=float(fit(K.reshape(1, -1))[0]),
        J=J,
        count=count,
        fraction=count / grid.n_points,
        J_lqr=fit.J_lqr,
        count_lqr=fit.count_lqr,
        pct_cost=100.0 * (J / fit.J_lqr - 1.0),
        pct_roa=100.0 * (count / fit.count_lqr - 1.0) if fit.count_lqr else float("nan"),
        iterations=0 if res is None else res.iterations,
        evaluations=0 if res is None else res.evaluations,
        estimates=fit.calls,
        stop_reason="riccati" if res is None else res.stop_reason,
        pso_parameters=() if res is None else res.parameters,
        seed=int(seed),
        wall_time=time.perf_counter() - t0,
        estimate_time=fit.estimate_time,
        cost_time=fit.cost_time,
        failures=fit.failures,
        estimate=final,
        visited=visited,
        messages=tuple(fit.messages),
    )
