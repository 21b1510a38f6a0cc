"""Comparison metrics: tightness against the sampled ROA, ranking agreement, soundness
audit, Pareto fronts. Pure functions of estimates and numbers; no I/O, no estimator.
"""

from __future__ import annotations

import numpy as np
import scipy.stats

from .closedloop import ClosedLoop
from .estimator import RoaEstimate
from .reference import ReferenceRoa
from .systems import ControlSystem

__all__ = [
    "tightness",
    "ranking_agreement",
    "discordant_pairs",
    "audit",
    "audits",
    "invariance",
    "pareto_front",
    "sample_inside",
]


def tightness(estimate: RoaEstimate, reference) -> dict:
    """How close an estimate is to the reference (simulated) ROA on the same grid.

    Parameters
    ----------
    estimate : RoaEstimate
    reference : ReferenceRoa or RoaEstimate
        The three-valued reference (:func:`roacompare.reference.reference_roa`), or a
        two-valued estimate used as the reference (then "not inside" means outside).

    Returns
    -------
    dict
        ``ratio`` = ``|E| / |S|``, ``coverage`` = ``|E and S| / |S|`` (the fraction of the
        reference ROA S the estimate covers), ``outside`` = ``|E and O|`` (grid points the
        estimate claims and simulation refutes: O the reference's outside points;
        undecided points count as neither), ``undecided`` = ``|E and U|``. ratio and
        coverage are NaN when ``|S| = 0``.
    """
    if estimate.inside.shape != reference.inside.shape:
        raise ValueError("estimate and reference are on different grids")
    out_mask = reference.outside if isinstance(reference, ReferenceRoa) else ~reference.inside
    s = reference.count
    both = int(np.count_nonzero(estimate.inside & reference.inside))
    return {
        "ratio": estimate.count / s if s else float("nan"),
        "coverage": both / s if s else float("nan"),
        "outside": int(np.count_nonzero(estimate.inside & out_mask)),
        "undecided": int(np.count_nonzero(estimate.inside & ~reference.inside & ~out_mask)),
    }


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
    return {
        "kendall_tau": tau,
        "p_value": p,
        "n_gains": n,
        "n_pairs": pairs,
        "wrong_fraction": dis / pairs if pairs else float("nan"),
        "tied_fraction": tie / pairs if pairs else float("nan"),
    }


def sample_inside(
    estimate: RoaEstimate, system: ControlSystem, n: int = 200, seed: int = 0, tries: int = 50, oversample: int = 20
) -> np.ndarray:
    """Up to ``n`` states drawn uniformly from the domain box and kept when inside the
    estimate (rejection sampling on ``estimate.contains``, ``oversample * n`` draws per
    try, at most ``tries`` tries): not grid points."""
    rng = np.random.default_rng(seed)
    lo, hi = system.domain
    kept, total = [], 0
    for _ in range(tries):
        x = lo + (hi - lo) * rng.random((int(oversample) * n, system.n_states))
        x = x[estimate.contains(x)]
        kept.append(x)
        total += len(x)
        if total >= n:
            break
    return np.concatenate(kept)[:n] if kept else np.zeros((0, system.n_states))


def audit(
    estimate: RoaEstimate,
    system: ControlSystem,
    *,
    n: int = 200,
    steps: int = 3000,
    substeps: int = 10,
    tol: float = 0.02,
    seed: int = 0,
) -> dict:
    """Soundness audit: simulate states sampled inside the estimate with a finer
    integrator (RK4 at tau / substeps, input held over tau) for ``steps`` steps.

    A certified set {V < c} is forward invariant: a trajectory from inside it that
    reaches V >= c, or leaves the domain, refutes the certificate however slowly it
    converges. That is a *violation*. A trajectory that stays but has not come within
    ``tol`` of the origin (domain-scaled norm) by the horizon is *undecided*: the horizon
    was too short to tell. For an estimate without a Lyapunov function, only leaving the
    domain is a violation.

    Returns
    -------
    dict
        ``n_sampled``, ``n_left_domain``, ``n_left_set`` (V reached the level),
        ``n_failed`` (violations: left the domain or the set), ``n_undecided``,
        ``n_not_converged`` (stayed in the domain, not within ``tol`` at the horizon,
        whether or not it left the set), ``worst_state`` (the first violating initial
        state, or None) and ``worst_unconverged`` (likewise).
    """
    return audits([estimate], system, n=n, steps=steps, substeps=substeps, tol=tol, seed=seed)[0]


def audits(
    estimates,
    system: ControlSystem,
    *,
    n: int = 200,
    steps: int = 3000,
    substeps: int = 10,
    tol: float = 0.02,
    seed: int = 0,
) -> list[dict]:
    """:func:`audit` of several estimates of one system: the same dicts, in order.

    The states sampled inside the estimates of one gain are simulated as one array, one
    integrator call per sub-step for all of them (on an audit's few states a model call's
    overhead, not its arithmetic, is most of the time), each estimate's rows checked
    against its own V and level; each estimate's states are those :func:`audit` samples.
    """
    estimates = list(estimates)
    out = [None] * len(estimates)
    groups: dict = {}
    for i, e in enumerate(estimates):
        x0 = sample_inside(e, system, n=n, seed=seed)
        out[i] = {
            "n_sampled": len(x0),
            "n_left_domain": 0,
            "n_left_set": 0,
            "n_failed": 0,
            "n_undecided": 0,
            "n_not_converged": 0,
            "worst_state": None,
            "worst_unconverged": None,
        }
        if len(x0):
            K = np.asarray(e.K, float)
            groups.setdefault((K.shape, K.tobytes()), (K, []))[1].append((i, x0))
    for K, members in groups.values():
        edges = np.cumsum([0] + [len(x0) for _, x0 in members])
        checks = []
        for (i, _), a, b in zip(members, edges[:-1], edges[1:]):
            e = estimates[i]
            if e.certified and e.level is not None:
                checks.append((a, b, e.lyapunov, e.level))
        x0 = np.concatenate([x0 for _, x0 in members])
        left_set, left_domain, x = _invariance(system, K, x0, checks, steps=steps, substeps=substeps)
        final = np.linalg.norm(x / system.scale, axis=1)
        for (i, x0_i), a, b in zip(members, edges[:-1], edges[1:]):
            stayed, in_set, conv = ~left_domain[a:b], ~left_set[a:b], final[a:b] < tol
            violated = ~stayed | ~in_set
            not_conv = stayed & ~conv
            res = out[i]
            res.update(
                n_left_domain=int(np.count_nonzero(~stayed)),
                n_left_set=int(np.count_nonzero(stayed & ~in_set)),
                n_failed=int(np.count_nonzero(violated)),
                n_undecided=int(np.count_nonzero(~violated & ~conv)),
                n_not_converged=int(np.count_nonzero(not_conv)),
            )
            if violated.any():
                res["worst_state"] = x0_i[np.flatnonzero(violated)[0]].tolist()
            if not_conv.any():
                res["worst_unconverged"] = x0_i[np.flatnonzero(not_conv)[0]].tolist()
    return out


def invariance(system: ControlSystem, K, V, level, x0, *, steps: int, substeps: int = 10):
    """Simulate states ``x0`` (M, n) on the closed loop with RK4 at tau / substeps, the
    input held over tau, for ``steps`` steps, checking after every step: which leave the
    set {V < level} (never, with ``V`` None) and which leave the domain.

    Returns ``(left_set, left_domain, x_final)``: two bool arrays (M,) and the end states.
    """
    x0 = np.asarray(x0, dtype=float)
    checks = [] if V is None else [(0, len(x0), V, level)]
    return _invariance(system, K, x0, checks, steps=steps, substeps=substeps)


def _invariance(system, K, x0, checks, *, steps, substeps):
    """:func:`invariance` of stacked states, rows ``a:b`` checked against their own set
    {V < level} for each ``(a, b, V, level)`` of ``checks``."""
    cl = ClosedLoop(system, K, substeps=substeps)
    x = np.array(x0, dtype=float)
    left_domain = ~system.in_domain(x)
    left_set = np.zeros(len(x), bool)
    with np.errstate(all="ignore"):  # diverging trajectories are what an audit looks for
        for _ in range(steps):
            x = cl.step(x)
            left_domain |= ~system.in_domain(x)
            for a, b, V, level in checks:
                left_set[a:b] |= ~(V(x[a:b]) < level)
    return left_set & ~left_domain, left_domain, x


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
