"""Comparison metrics: tightness against the sampled ROA, ranking agreement, soundness
audit, Pareto fronts. Pure functions of estimates and numbers; no I/O, no estimator.
"""

from __future__ import annotations

import numpy as np
import scipy.stats

from .closedloop import ClosedLoop
from .estimator import RoaEstimate
from .systems import ControlSystem

__all__ = ["tightness", "ranking_agreement", "discordant_pairs", "audit", "pareto_front", "sample_inside"]


def tightness(estimate: RoaEstimate, reference: RoaEstimate) -> dict:
    """How close an estimate is to the reference (sampled) ROA on the same grid.

    Returns
    -------
    dict
        ``ratio`` = |E| / |S|, ``coverage`` = |E and S| / |S| (the fraction of the sampled
        ROA the estimate covers), ``outside`` = |E minus S| (grid points the estimate claims
        and simulation refutes). ratio and coverage are NaN when |S| = 0.
    """
    if estimate.inside.shape != reference.inside.shape:
        raise ValueError("estimate and reference are on different grids")
    s = reference.count
    both = int(np.count_nonzero(estimate.inside & reference.inside))
    return {"ratio": estimate.count / s if s else float("nan"),
            "coverage": both / s if s else float("nan"),
            "outside": int(np.count_nonzero(estimate.inside & ~reference.inside))}


def discordant_pairs(a, b) -> tuple[int, int, int]:
    """Brute-force pair count over i < j: (concordant, discordant, tied in either)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    con = dis = tie = 0
    for i in range(len(a)):
        for j in range(i + 1, len(a)):
            s = np.sign(a[i] - a[j]) * np.sign(b[i] - b[j])
            if s > 0:
                con += 1
            elif s < 0:
                dis += 1
            else:
                tie += 1
    return con, dis, tie


def ranking_agreement(sizes, reference_sizes) -> dict:
    """Agreement of two rankings of the same gains by ROA size.

    Returns
    -------
    dict
        ``kendall_tau`` (tau-b, scipy), ``p_value``, ``n_gains``, ``n_pairs``,
        ``wrong_fraction`` (pairs ordered strictly opposite to the reference, over all
        pairs), ``tied_fraction``.
    """
    a, b = np.asarray(sizes, float), np.asarray(reference_sizes, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError("sizes and reference_sizes must be 1-D of the same length")
    n = len(a)
    pairs = n * (n - 1) // 2
    con, dis, tie = discordant_pairs(a, b)
    if n < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        tau, p = float("nan"), float("nan")
    else:
        res = scipy.stats.kendalltau(a, b)
        tau, p = float(res.statistic), float(res.pvalue)
    return {"kendall_tau": tau, "p_value": p, "n_gains": n, "n_pairs": pairs,
            "wrong_fraction": dis / pairs if pairs else float("nan"),
            "tied_fraction": tie / pairs if pairs else float("nan")}


def sample_inside(estimate: RoaEstimate, system: ControlSystem, n: int = 200, seed: int = 0,
                  tries: int = 50) -> np.ndarray:
    """Up to ``n`` states drawn uniformly from the domain box and kept when inside the
    estimate (rejection sampling on ``estimate.contains``): not grid points."""
    rng = np.random.default_rng(seed)
    lo, hi = system.domain
    kept, total = [], 0
    for _ in range(tries):
        x = lo + (hi - lo) * rng.random((20 * n, system.n_states))
        x = x[estimate.contains(x)]
        kept.append(x)
        total += len(x)
        if total >= n:
            break
    return np.concatenate(kept)[:n] if kept else np.zeros((0, system.n_states))


def audit(estimate: RoaEstimate, system: ControlSystem, *, n: int = 200, steps: int = 3000,
          substeps: int = 10, tol: float = 0.02, seed: int = 0) -> dict:
    """Soundness audit: simulate states sampled inside the estimate with a finer
    integrator (RK4 at tau / substeps, input held over tau) for ``steps`` steps.

    Returns
    -------
    dict
        ``n_sampled``, ``n_left_domain``, ``n_not_converged`` (stayed, but not within
        ``tol`` of the origin in domain-scaled norm at the end), ``n_failed``, and
        ``worst_state`` (the first failing initial state, or None).
    """
    x0 = sample_inside(estimate, system, n=n, seed=seed)
    out = {"n_sampled": len(x0), "n_left_domain": 0, "n_not_converged": 0, "n_failed": 0, "worst_state": None}
    if len(x0) == 0:
        return out
    cl = ClosedLoop(system, estimate.K, substeps=substeps)
    x = x0.copy()
    stayed = system.in_domain(x)
    with np.errstate(all="ignore"):  # diverging trajectories are what an audit looks for
        for _ in range(steps):
            x = cl.step(x)
            stayed &= system.in_domain(x)
    final = np.linalg.norm(x / system.scale, axis=1)
    conv = stayed & (final < tol)
    bad = ~conv
    out.update(n_left_domain=int(np.count_nonzero(~stayed)), n_not_converged=int(np.count_nonzero(stayed & ~conv)),
               n_failed=int(np.count_nonzero(bad)))
    if bad.any():
        out["worst_state"] = x0[np.flatnonzero(bad)[0]].tolist()
    return out


def pareto_front(J, sizes) -> np.ndarray:
    """Indices of the non-dominated points of (minimize J, maximize size), sorted by J.

    Infinite J (unstable gains) and negative sizes (failed estimates) are excluded.
    """
    J, sizes = np.asarray(J, float), np.asarray(sizes, float)
    ok = np.flatnonzero(np.isfinite(J) & (sizes >= 0))
    order = ok[np.lexsort((-sizes[ok], J[ok]))]
    front, best = [], -np.inf
    for i in order:
        if sizes[i] > best:
            front.append(i)
            best = sizes[i]
    return np.array(front, dtype=int)
