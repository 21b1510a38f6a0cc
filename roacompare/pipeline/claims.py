"""The paper's claims, checked against this run's tables (with the pendulum physics that
decides where a claim cannot hold for the model).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..estimator import Status
from ..registry import get_system
from .kinds import KINDS
from .outputs import per_estimator_tables
from .pivots import MIN_SEARCH_ITERATIONS, searched

__all__ = ["claims_table"]


HOLDS, FAILS, CANNOT = "holds", "does not hold", "cannot hold for this model"
#: The verdict of a claim about synthesized gains whose PSO did not search.
NO_SEARCH = "no verdict: no search"


def _unsearched(d: pd.DataFrame, suffixes=("",)) -> str:
    """Why rows ``d`` of a synthesis table support no verdict ('' where every run searched):
    the iterations of the runs that stopped before MIN_SEARCH_ITERATIONS. Tables written
    before the budget columns existed count as searched (nothing says otherwise)."""
    short = []
    for suf in suffixes:
        if f"searched{suf}" not in d:
            continue
        for _, r in d.iterrows():
            if not searched(r[f"searched{suf}"]):
                label = " ".join(str(r[k]) for k in ("policy", "benchmark", "particles", "value") if k in r)
                short.append(f"{label}{suf.replace('_', ' ')}: {r.get(f'iterations_min{suf}', '?')} it")
    if not short:
        return ""
    return (
        f"the PSO stopped before {MIN_SEARCH_ITERATIONS} iterations ({'; '.join(short[:4])}"
        f"{'; ...' if len(short) > 4 else ''}), so its gains are K_LQR's neighbours, not a search's"
    )


def _pendulum_facts():
    """The arithmetic behind the claims that cannot hold for pendulum_a (from its own
    parameters, so it follows the model)."""
    s = get_system("pendulum_a")
    p = s.params
    m, g, l, u_max = p["mass"], p["gravity"], p["length"], p["u_max"]
    torque = m * g * l * np.sin(5 * np.pi / 12)
    k1_max = float(s.gain_range[1][0, 0])
    # upright linearization in normalized coordinates: u_max K1 / pi must exceed m g l
    per_kg = np.pi * g * l / u_max
    return dict(
        torque=torque,
        u_max=u_max,
        m=m,
        g=g,
        l=l,
        per_kg=per_kg,
        k1_max=k1_max,
        m_limit=k1_max / per_kg,
        theta_limit=float(np.degrees(np.arcsin(min(u_max / (m * g * l), 1.0)))),
    )


def _find(specs, tables, pred):
    for spec in specs.values():
        if pred(spec):
            kind = KINDS[spec["kind"]]
            stem = kind.output(spec)
            return spec, (
                per_estimator_tables(tables, stem, specs)
                if spec["kind"] != "trajectories"
                else tables.get(f"{stem}.csv")
            )
    return None, None


def claims_table(tables: dict[str, pd.DataFrame], specs: dict[str, dict]) -> pd.DataFrame:
    """The paper's claims, per estimator: "holds", "does not hold" or "cannot hold for
    this model", with the measured numbers and a one-line reason (Tables 1-2, Figs. 1-3,
    and the neural certificate against the LQR quadratic)."""
    rows = []

    def add(claim, est, verdict, numbers, reason):
        rows.append(dict(claim=claim, estimator=est, verdict=verdict, measured=numbers, reason=reason))

    synth = KINDS["synthesis"]
    facts = _pendulum_facts()
    _, t1 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "policies")
    for est, d in (t1 or {}).items():
        if "policy" not in d:  # no columns: a table written before 0.2 without rows
            continue
        r = d.set_index("policy")
        if not {"K_O", "K_max"} <= set(r.index):
            continue
        co, cm = r.loc["K_O", "pct_cost"], r.loc["K_max", "pct_cost"]
        ro, rm = r.loc["K_O", "pct_roa"], r.loc["K_max", "pct_roa"]
        close = abs(ro - rm) <= 0.25 * max(abs(rm), 1.0)
        ok = co < cm and close
        numbers = f"dJ K_O {co:.1f} % vs K_max {cm:.1f} %; dR K_O {ro:.1f} % vs K_max {rm:.1f} %"
        claim = "(a) K_O's ROA close to K_max's at a lower LQR cost"
        unsearched = _unsearched(d[d["policy"].isin(["K_O", "K_max"])])
        if unsearched:
            add(claim, est, NO_SEARCH, numbers, unsearched)
            continue
        add(
            claim,
            est,
            HOLDS if ok else FAILS,
            numbers,
            "close: within 25 % of K_max's increase"
            + (
                ""
                if ok
                else "; " + ("K_O does not cost less than K_max" if co >= cm else "K_O's ROA is not close to K_max's")
            ),
        )
    _, t2 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "benchmarks")
    for est, d in (t2 or {}).items():
        if d["particles"].nunique() < 2:
            continue
        grows, parts = [], []
        for b, dd in d.groupby("benchmark", sort=False):
            dd = dd.sort_values("particles")
            lo, hi = dd.iloc[0], dd.iloc[-1]
            grows.append(hi["pct_roa_K_max"] >= lo["pct_roa_K_max"])
            parts.append(f"{b} {lo['pct_roa_K_max']:.1f}->{hi['pct_roa_K_max']:.1f} %")
        numbers = "dR K_max, smallest -> largest swarm: " + "; ".join(parts)
        unsearched = _unsearched(d, ("_K_max",))
        if unsearched:
            add("(b) ROA grows with swarm size", est, NO_SEARCH, numbers, unsearched)
            continue
        add(
            "(b) ROA grows with swarm size",
            est,
            HOLDS if all(grows) else FAILS,
            numbers,
            f"on {sum(grows)} of {len(grows)} benchmarks; the PSO starts from K_LQR and keeps its best, so a larger "
            f"swarm can only help through more evaluations",
        )
    s2, f2 = _find(specs, tables, lambda s: s["kind"] == "synthesis" and synth.table(s) == "sweep")
    for est, d in (f2 or {}).items():
        if "value" not in d:  # no columns: a table written before 0.2 without rows
            continue
        d = d.sort_values("value")
        if len(d) < 2 or d["parameter"].iloc[0] != "mass":
            continue
        counts = d["count"].to_numpy(float)
        falls = bool(np.all(np.diff(counts) <= 0))
        heavy = d[d["value"] >= facts["m_limit"]]
        reason = (
            f"stabilizing the linearization needs K1 > {facts['per_kg']:.1f} m, so no gain of the range "
            f"(K1 <= {facts['k1_max']:g}) stabilizes a mass above {facts['m_limit']:.3f} kg: its ROA is 0, "
            f"not the paper's ~16000 points"
        )
        numbers = "count: " + ", ".join(f"{v:g} kg {c:.0f}" for v, c in zip(d["value"], counts))
        unsearched = _unsearched(d[d["value"] < facts["m_limit"]])  # beyond m_limit no gain stabilizes
        add(
            "(c) ROA falls as the pendulum's mass grows",
            est,
            NO_SEARCH if unsearched else (HOLDS if falls else FAILS),
            numbers,
            unsearched or reason,
        )
        if len(heavy):
            add(
                "(c') the paper's nonzero ROA at the heaviest masses",
                est,
                CANNOT,
                ", ".join(
                    f"{v:g} kg: {int(n)} of {int(t)} runs stabilized"
                    for v, n, t in zip(heavy["value"], heavy["n_stabilized"], heavy["n_runs"])
                ),
                reason,
            )
    _, f3 = _find(specs, tables, lambda s: s["kind"] == "grid_sweep")
    for est, d in (f3 or {}).items():
        d = d[d["status"] != Status.FAILED]  # a failed estimate has no count to compare
        parts, grows, slower, flat = [], [], [], []
        for b, dd in d.groupby("benchmark", sort=False):
            dd = dd.sort_values("points_per_dim")
            if len(dd) < 2:
                continue
            lo, hi = dd.iloc[0], dd.iloc[-1]
            grows.append(hi["count"] >= lo["count"])
            slower.append(hi["estimate_time_s"] >= lo["estimate_time_s"])
            flat.append(abs(hi["fraction"] - lo["fraction"]) <= 0.05 * max(lo["fraction"], 1e-9) + 0.005)
            parts.append(
                f"{b}: count {lo['count']:.0f}->{hi['count']:.0f}, fraction {lo['fraction']:.3f}->"
                f"{hi['fraction']:.3f}, time {lo['estimate_time_s']:.2f}->{hi['estimate_time_s']:.2f} s"
            )
        if grows:
            add(
                "(d) a finer grid gives a larger ROA and takes longer",
                est,
                HOLDS if all(grows) and all(slower) else FAILS,
                "; ".join(parts),
                "the count grows by construction (more grid points in the same set); the meaningful number, the "
                f"fraction of the domain, {'stays' if all(flat) else 'does not stay'} within 5 % ({sum(flat)} of "
                f"{len(flat)} benchmarks)",
            )
    s1, f1 = _find(specs, tables, lambda s: s["kind"] == "trajectories")
    if f1 is not None and len(f1):
        for est, d in f1[f1["benchmark"] == "pendulum_a"].groupby("estimator"):
            last = d.sort_values("step").groupby(["controller", "initial"]).last()
            recovered = {k: bool(np.hypot(r["x0"], r["x1"]) < 0.02) for k, r in last.iterrows()}
            at = {c: recovered.get((c, "5pi/12")) for c in ("K_LQR", "K_O", "K_max")}
            add(
                "(e) K_LQR fails from 5pi/12 while K_O and K_max succeed",
                est,
                CANNOT if not (at["K_O"] or at["K_max"]) else (HOLDS if not at["K_LQR"] else FAILS),
                "from 5pi/12: "
                + ", ".join(f"{c} {'recovers' if v else 'falls'}" for c, v in at.items() if v is not None),
                f"gravity torque m g l sin(5pi/12) = {facts['torque']:.4f} N m exceeds "
                f"u_max = {facts['u_max']:.4f} N m, "
                f"so from rest at 5pi/12 no gain recovers",
            )
            extra = [lab for lab in dict.fromkeys(d["initial"]) if lab not in ("pi/6", "5pi/12", "pi/2")]
            for lab in extra:
                v = {c: recovered.get((c, lab)) for c in ("K_LQR", "K_O", "K_max")}
                ok = (v["K_O"] or v["K_max"]) and not v["K_LQR"]
                add(
                    f"(e') the same claim from {lab}, the largest theta0 some gain of the range recovers from",
                    est,
                    HOLDS if ok else FAILS,
                    ", ".join(f"{c} {'recovers' if x else 'falls'}" for c, x in v.items() if x is not None),
                    f"below {facts['theta_limit']:.2f} deg the torque limit exceeds gravity from rest",
                )
    rank = next((v for k, v in tables.items() if k.endswith("_ranking.csv")), None)
    if rank is not None and len(rank):
        cov = rank.set_index(["benchmark", "estimator_mode"])["coverage_median"]
        parts, more = [], []
        for b in dict.fromkeys(rank["benchmark"]):
            n = next((cov[(b, m)] for m in ("neural[grid]", "neural") if (b, m) in cov), None)
            q = next((cov[(b, m)] for m in ("quadratic[grid]", "quadratic") if (b, m) in cov), None)
            if n is None or q is None or not (np.isfinite(n) and np.isfinite(q)):
                continue
            more.append(n >= 1.5 * q)
            parts.append(f"{b} {n:.2f} vs {q:.2f}")
        if more:
            add(
                "(f) the neural certificate covers far more of the true ROA than the LQR quadratic",
                "neural",
                HOLDS if all(more) else FAILS,
                "median coverage neural vs quadratic (grid mode): " + "; ".join(parts),
                f"far more: at least 1.5x; on {sum(more)} of {len(more)} benchmarks",
            )
    return pd.DataFrame(rows, columns=["claim", "estimator", "verdict", "measured", "reason"])
