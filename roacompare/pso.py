"""Particle-swarm minimization over a box with a batch objective.

The default is the deterministic variant of Trelea (2003) as Chakraborty & Saha state it:
the random factors of the standard update are fixed at 1/2, so

    v <- w v + eta (rho_k - x),   rho_k = (p_k + g) / 2,   x <- x + v,

with (w, eta) drawn per run, with equal probability, from (0.7, 1.6) and (0.33, 2.35).
Positions are kept in the box (a coordinate that would leave it is put on the face and
its velocity set to zero). The classic stochastic update with Clerc's constriction
constants is the other variant. gbest is updated once per iteration, after the whole
swarm moved and was evaluated (one batch objective call per iteration, which is what
makes batched estimators fast); ``gbest_update="particle"`` is the order of the paper's
Algorithm 1, where gbest changes inside the particle loop and later particles of the same
iteration already follow it (one objective call per particle). This module knows nothing
of control.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from . import _deprecation
from .estimator import check_count

__all__ = ["particle_swarm", "PsoResult", "TRELEA_PARAMETER_SETS", "check_settings"]

#: The paper's two (w, eta) parameter sets, drawn with equal probability per run.
TRELEA_PARAMETER_SETS = ((0.7, 1.6), (0.33, 2.35))
#: Clerc & Kennedy's constriction constants for the classic stochastic variant.
CLASSIC_PARAMETERS = (0.7298, 1.49618, 1.49618)


@dataclass(frozen=True, eq=False)
class PsoResult:
    """Result of :func:`particle_swarm`.

    Attributes
    ----------
    x : array (d,)
        Best position found (gbest).
    fitness : float
        Objective at ``x``.
    iterations : int
        Swarm updates performed (the initial evaluation is iteration 0).
    evaluations : int
        Objective evaluations (particles x (iterations + 1)).
    stop_reason : str
        ``"max_iter"``, ``"patience"`` (gbest not improved for ``patience`` iterations).
    history : array (iterations + 1,)
        gbest fitness after each iteration.
    parameters : tuple
        (w, eta) for trelea, (w, c1, c2) for classic.
    variant : str
    seed : int
    wall_time : float
        Seconds, objective included.
    objective_time : float
        Seconds spent inside the objective.
    visited : array (evaluations, d) or None
        Every evaluated position, when ``record=True``.
    visited_fitness : array (evaluations,) or None
    """

    x: np.ndarray
    fitness: float
    iterations: int
    evaluations: int
    stop_reason: str
    history: np.ndarray
    parameters: tuple
    variant: str
    seed: int
    wall_time: float
    objective_time: float
    visited: np.ndarray | None = field(default=None, repr=False)
    visited_fitness: np.ndarray | None = field(default=None, repr=False)


def check_settings(
    *, particles=20, max_iter=15000, patience=100, variant="trelea", parameters=None, seed=0, gbest_update="iteration"
) -> None:
    """Validate :func:`pso`'s settings (its defaults where omitted), so that a caller with
    costly work before the search (a synthesis estimates at K_LQR first) can refuse bad
    ones before it.

    Raises
    ------
    ValueError
        Naming the setting: a count that is not an integer in range, a seed that is not
        a non-negative integer, an unknown variant or gbest order, parameters of the
        wrong length or not finite.
    """
    for name, value, least in (
        ("particles", particles, 1),
        ("max_iter", max_iter, 0),
        ("patience", patience, 1),
        ("seed", seed, 0),
    ):
        check_count(name, value, least)
    if variant not in ("trelea", "classic"):
        raise ValueError(f"unknown PSO variant {variant!r}; use 'trelea' or 'classic'")
    if gbest_update not in ("iteration", "particle"):
        raise ValueError(f"unknown gbest_update {gbest_update!r}; use 'iteration' or 'particle'")
    if parameters is not None:
        names = "(w, eta)" if variant == "trelea" else "(w, c1, c2)"
        try:
            values = [float(p) for p in parameters]
        except (TypeError, ValueError):
            values = None
        if (
            values is None
            or len(values) != (2 if variant == "trelea" else 3)
            or any(isinstance(p, (bool, np.bool_)) for p in parameters)
        ):
            raise ValueError(f"{variant} parameters are {names}, numbers, got {parameters!r}")
        if not all(np.isfinite(values)):
            raise ValueError(f"{variant} parameters {names} must be finite, got {parameters!r}")


def particle_swarm(
    objective: Callable[[np.ndarray], np.ndarray],
    lo,
    hi,
    *,
    particles: int = 20,
    max_iter: int = 15000,
    patience: int = 100,
    variant: str = "trelea",
    parameters: tuple | None = None,
    seed: int = 0,
    init=None,
    record: bool = False,
    callback: Callable[[int, np.ndarray, float], None] | None = None,
    gbest_update: str = "iteration",
) -> PsoResult:
    """Minimize a batch objective over the box ``[lo, hi]``.

    Parameters
    ----------
    objective : callable
        ``objective(X) -> F`` for positions ``X`` of shape ``(particles, d)``; ``F`` of
        shape ``(particles,)``; ``+inf`` marks infeasible positions; NaN counts as +inf.
    lo, hi : array_like (d,)
        The search box (``lo <= hi``; equal bounds fix a coordinate).
    particles : int
        Swarm size, at least 1.
    max_iter : int
        Maximum number of swarm updates.
    patience : int
        Stop after this many updates without improvement of gbest.
    variant : {"trelea", "classic"}
    parameters : tuple, optional
        (w, eta) for trelea (default: drawn from :data:`TRELEA_PARAMETER_SETS` by the
        seed), (w, c1, c2) for classic.
    seed : int
        Seeds initial positions, velocities, the parameter draw and classic's factors.
    init : array_like (k, d), optional
        Positions that replace the first k random initial positions (k <= particles),
        e.g. a known good point so that the result is never worse than it.
    record : bool
        Keep every evaluated position and fitness (for Pareto fronts).
    callback : callable, optional
        ``callback(iteration, gbest_x, gbest_fitness)`` after each iteration.
    gbest_update : {"iteration", "particle"}
        When gbest is updated: after each iteration (default, one batch evaluation per
        iteration) or after each particle, as the paper's Algorithm 1 states it.

    Returns
    -------
    PsoResult

    Raises
    ------
    ValueError
        A search box that is not finite or has lo > hi; a bad setting (:func:`check_settings`);
        an objective that returns the wrong shape.
    """
    lo = np.asarray(lo, dtype=float).ravel()
    hi = np.asarray(hi, dtype=float).ravel()
    if lo.shape != hi.shape or not np.all(np.isfinite(lo) & np.isfinite(hi)) or np.any(lo > hi):
        raise ValueError(f"search box must be finite with lo <= hi, got lo={lo.tolist()}, hi={hi.tolist()}")
    check_settings(
        particles=particles,
        max_iter=max_iter,
        patience=patience,
        variant=variant,
        parameters=parameters,
        seed=seed,
        gbest_update=gbest_update,
    )
    particles, max_iter, patience, seed = int(particles), int(max_iter), int(patience), int(seed)
    rng = np.random.default_rng(seed)
    if parameters is None:
        parameters = (
            TRELEA_PARAMETER_SETS[int(rng.integers(len(TRELEA_PARAMETER_SETS)))]
            if variant == "trelea"
            else CLASSIC_PARAMETERS
        )
    parameters = tuple(float(p) for p in parameters)

    t_start = time.perf_counter()
    t_obj = 0.0
    visited, visited_f = [], []

    def evaluate(X):
        nonlocal t_obj
        t0 = time.perf_counter()
        F = np.asarray(objective(X), dtype=float).reshape(-1)
        t_obj += time.perf_counter() - t0
        if F.shape != (len(X),):
            raise ValueError(f"objective returned shape {F.shape} for {len(X)} positions")
        F = np.where(np.isnan(F), np.inf, F)
        if record:
            visited.append(X.copy())
            visited_f.append(F.copy())
        return F

    d = lo.size
    width = hi - lo
    x = lo + width * rng.random((particles, d))
    v = width * (rng.random((particles, d)) - 0.5)
    if init is not None:
        init = np.atleast_2d(np.asarray(init, dtype=float))
        if init.shape[1] != d or len(init) > particles:
            raise ValueError(f"init must have shape (k <= {particles}, {d}), got {init.shape}")
        x[: len(init)] = np.clip(init, lo, hi)
    f = evaluate(x)
    p, fp = x.copy(), f.copy()
    gi = int(np.argmin(fp))
    g, fg = p[gi].copy(), float(fp[gi])
    history = [fg]
    stale = 0
    it = 0
    stop = "max_iter"
    while it < max_iter:
        it += 1
        r = rng.random((2, particles, d)) if variant == "classic" else None
        improved = False
        for rows in [slice(None)] if gbest_update == "iteration" else [slice(k, k + 1) for k in range(particles)]:
            if variant == "trelea":
                w, eta = parameters
                v[rows] = w * v[rows] + eta * (0.5 * (p[rows] + g) - x[rows])
            else:
                w, c1, c2 = parameters
                v[rows] = w * v[rows] + c1 * r[0][rows] * (p[rows] - x[rows]) + c2 * r[1][rows] * (g - x[rows])
            xr = x[rows] + v[rows]
            out = (xr < lo) | (xr > hi)
            if out.any():
                xr = np.clip(xr, lo, hi)
                v[rows] = np.where(out, 0.0, v[rows])
            x[rows] = xr
            f = evaluate(x[rows])
            better = f < fp[rows]
            pr, fpr = p[rows], fp[rows]
            pr[better], fpr[better] = x[rows][better], f[better]
            p[rows], fp[rows] = pr, fpr
            gi = int(np.argmin(fp))
            if fp[gi] < fg:
                g, fg = p[gi].copy(), float(fp[gi])
                improved = True
        if improved:
            stale = 0
        else:
            stale += 1
        history.append(fg)
        if callback is not None:
            callback(it, g.copy(), fg)
        if stale >= patience:
            stop = "patience"
            break
    return PsoResult(
        x=g,
        fitness=fg,
        iterations=it,
        evaluations=particles * (it + 1),
        stop_reason=stop,
        history=np.array(history),
        parameters=parameters,
        variant=variant,
        seed=int(seed),
        wall_time=time.perf_counter() - t_start,
        objective_time=t_obj,
        visited=np.concatenate(visited) if record else None,
        visited_fitness=np.concatenate(visited_f) if record else None,
    )


# ``rc.pso(...)`` called the function this module now names particle_swarm
_deprecation.callable_module(__name__, particle_swarm, "roacompare.pso(...)", "roacompare.particle_swarm(...)")
