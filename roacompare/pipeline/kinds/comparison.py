"""The ``comparison`` kind: every estimator against the simulated reference ROA.

Stage 1: syntheses per estimator; stage 2: evaluation cells scoring every gain (K_LQR, a
seeded sample of stabilizing gains, the stage-1 K_O and K_max) with every scorer (one per
certifier mode an estimator declares) against the reference, with soundness audits.
"""

from __future__ import annotations

import json
import time

import numpy as np

from ...closedloop import ClosedLoop
from ...compare import audit, audits, tightness
from ...grid import StateGrid
from ...lqr import lqr_cost, lqr_gain
from ...reference import reference_roa
from ...registry import available_estimators, estimator_class, get_estimator, get_system
from ..errors import SpecError
from ..pivots import USABLE, evaluation_tables, mode_label, pareto_tables
from ..schema import NONNEG_INT, POS_INT, grid_points, list_of, per_benchmark, per_key, weight_pair
from .base import cell_seed, check_params, estimate_fields, failed_fields, gain_json
from .synthesis import SYNTHESIS_SCHEMA, SynthesisKind

__all__ = ["ComparisonKind"]


_COMPARISON_SCHEMA = {
    **SYNTHESIS_SCHEMA,
    "sample_gains": NONNEG_INT,
    "pareto_weights": list_of(weight_pair, "pairs [w1, w2] of non-negative numbers, not both 0", nonempty=False),
    "pareto_estimators": list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "evaluators": list_of(lambda x: isinstance(x, str) and x, "strings", nonempty=False),
    "certifier_modes": per_benchmark(
        list_of(lambda x: x in ("grid", "lipschitz", "verified", "clipped"), "certifier modes"),
        "a list of certifier modes",
    ),
    "audit_samples": NONNEG_INT,
    "audit_steps": POS_INT,
    "audit_substeps": POS_INT,
    "reference_horizon": POS_INT,
}


class ComparisonKind(SynthesisKind):
    """Every estimator against the simulated reference ROA, in two stages.

    Stage 1 (synthesis cells): each estimator's K_O and K_max and, for the Pareto front,
    a sweep of weights, recording the visited front. Stage 2 (evaluation cells, returned
    by :meth:`expand` once every stage-1 row is on disk): one cell per (benchmark, gain)
    scoring the gain with every scorer (the spec's estimators plus its installed
    ``evaluators``; one per certifier mode the estimator class declares in
    ``certifier_modes``) against :func:`roacompare.reference.reference_roa`. Gains:
    K_LQR, a seeded sample of stabilizing gains from the gain range, the stage-1 K_O and
    K_max.
    """

    name = "comparison"
    schema = _COMPARISON_SCHEMA
    required = (
        "name",
        "kind",
        "benchmarks",
        "objectives",
        "particles",
        "max_iter",
        "patience",
        "points_per_dim",
        "weights",
        "sample_gains",
    )

    def check(self, spec, where):
        """No cross-key checks: a comparison has no ``table`` or ``sweep``."""

    def check_estimators(self, spec, estimators):
        """Every scorer has its certifier modes: a ``certifier_modes`` table without a
        'default' must name every estimator the comparison scores with (else stage 2,
        after every synthesis, would be the first to find out)."""
        super().check_estimators(spec, estimators)
        try:
            scorers = self._scorers(spec, estimators)
        except SpecError as exc:
            raise SpecError(f"{spec.get('source', spec['name'])}: key 'certifier_modes': {exc}") from None
        for est, params in scorers:
            check_params(spec, est, params)

    def _syntheses(self, spec, estimators, seed):
        cells = []
        for est, s, params in self._per_estimator_specs(spec, estimators):
            jobs = [(obj, spec["weights"] if obj == "K_O" else [0.0, 1.0]) for obj in s["objectives"]]
            if est in spec.get("pareto_estimators", [est]):
                jobs += [(f"w={w[0]:g},{w[1]:g}", list(w)) for w in spec.get("pareto_weights", [])]
            p = s["particles"][0]
            for b in s["benchmarks"]:
                grids = self._grids(spec, s, b)
                for obj, w in jobs:
                    cells.append(
                        self._synthesis_cell(
                            spec,
                            s,
                            seed,
                            f"{spec['name']}/{b}/{est}/{obj}/p{p}",
                            b,
                            est,
                            params,
                            obj if obj in ("K_O", "K_max") else None,
                            w,
                            p,
                            0,
                            grids,
                            record_front=True,
                        )
                    )
        return cells

    def _scorers(self, spec, estimators):
        installed = available_estimators(installed_only=True)
        out = []
        for est in dict.fromkeys(estimators + [e for e in spec.get("evaluators", []) if e in installed]):
            params = spec.get("estimator_params", {}).get(est, {})
            declared = estimator_class(est).certifier_modes
            modes = (
                []
                if "certifier" in params
                else [m for m in per_key(spec.get("certifier_modes", ["grid"]), est) if m in declared]
            )
            out += [(est, {**params, "certifier": m}) for m in modes] or [(est, params)]
        return out

    def _gains(self, spec, seed, b, synthesized):
        system = get_system(b)
        gains = [("K_LQR", "K_LQR", lqr_gain(system).tolist())]
        rng = np.random.default_rng(cell_seed(seed, f"{spec['name']}/{b}/sample"))
        lo, hi = system.gain_range
        tries = k = 0
        while k < spec["sample_gains"] and tries < 200 * max(1, spec["sample_gains"]):
            tries += 1
            K = lo + (hi - lo) * rng.random(lo.shape)
            if ClosedLoop(system, K).is_stable:
                gains.append((f"sample{k}", "sample", K.tolist()))
                k += 1
        gains += [(f"{obj}[{est}]", f"{obj}[{est}]", K) for (bb, est, obj), K in sorted(synthesized.items()) if bb == b]
        return gains

    def expand(self, spec, estimators, seed, rows=()):
        stage1 = self._syntheses(spec, estimators, seed)
        rows = list(rows)
        scorers = self._scorers(spec, estimators)
        self._check_scorers(spec, scorers, rows)  # before stage 1 computes anything
        on_disk = {r["cell_id"] for r in rows}
        if not all(c["cell_id"] in on_disk for c in stage1):
            return stage1
        synthesized = {
            (r["benchmark"], r["estimator"], r["objective"]): json.loads(r["K"])
            for r in rows
            if r.get("experiment") == spec["name"]
            and r.get("spec_hash") == spec["spec_hash"]
            and r.get("kind") == "synthesis"
            and r.get("objective") in ("K_O", "K_max")
            and r.get("status") in USABLE
        }
        cells = []
        for b in spec["benchmarks"]:
            for gid, source, K in self._gains(spec, seed, b, synthesized):
                cells.append(
                    self._cell(
                        spec,
                        f"{spec['name']}/{b}/eval/{gid}",
                        seed,
                        kind="evaluation",
                        benchmark=b,
                        gain_id=gid,
                        gain_source=source,
                        K=K,
                        evaluators=scorers,
                        points_per_dim=grid_points(spec["points_per_dim"], b),
                        audit_samples=spec.get("audit_samples", 100),
                        audit_steps=spec.get("audit_steps", 1000),
                        audit_substeps=spec.get("audit_substeps", 10),
                        reference_horizon=spec.get("reference_horizon", 4),
                        estimator="",
                        estimator_params={},
                    )
                )
        return stage1 + cells

    @staticmethod
    def _check_scorers(spec, scorers, rows):
        """An evaluation cell scores a gain with every scorer at once, and its id does not
        name them: evaluations on disk scored by another set (a run with more or fewer
        ``--estimator``s into the same --out) would be read back as done, the new scorers
        never scored on those gains. Refused, naming both sets."""

        def key(name, params):
            params = json.loads(params or "{}") if isinstance(params, str) else params
            return name, json.dumps(params, sort_keys=True)

        want = {key(name, params) for name, params in scorers}
        have: dict[str, set] = {}
        for r in rows:
            if (
                r.get("experiment") == spec["name"]
                and r.get("spec_hash") == spec["spec_hash"]
                and r.get("kind") == "evaluation"
            ):
                have.setdefault(r["cell_id"], set()).add(key(r["estimator"], r.get("estimator_params")))
        for cell_id, scored in have.items():
            if scored != want:
                raise SpecError(
                    f"{spec['name']}: the evaluations in this --out were scored by "
                    f"{sorted({n for n, _ in scored})} ({cell_id}), this run scores by "
                    f"{sorted({n for n, _ in want})}: a comparison's gains are scored by one set of "
                    f"estimators; rerun with the same --estimator set, or use --fresh or another --out"
                )

    def run(self, cell):
        return self._evaluate(cell) if cell["kind"] == "evaluation" else super().run(cell)

    @staticmethod
    def _evaluate(cell):
        system = get_system(cell["benchmark"])
        grid = StateGrid(system, cell["points_per_dim"])
        K = np.array(cell["K"], float)
        # The reference simulates longer than the system's default horizon, so slowly
        # converging gains from the range are decided rather than counted outside.
        ref = reference_roa(system, K, grid, horizon=cell["reference_horizon"] * system.hint("horizon"))
        common = dict(
            n_points=grid.n_points,
            gain_id=cell["gain_id"],
            gain_source=cell["gain_source"],
            K=gain_json(K),
            J=lqr_cost(system, K),
            count_sampling=ref.count,
            undecided=int(ref.n_undecided),
        )
        rows, audited = [], []
        for name, params in cell["evaluators"]:
            t0 = time.perf_counter()
            row = dict(common, estimator=name, estimator_params=params)
            try:
                e = get_estimator(name, **params).estimate(system, K, grid)
                t = tightness(e, ref)
                row.update(
                    estimate_fields(e),
                    tightness=t["ratio"],
                    coverage=t["coverage"],
                    outside=t["outside"],
                    estimate_time_s=e.wall_time,
                )
                if e.certified and cell["audit_samples"] > 0:
                    audited.append((row, e))
            except Exception as exc:
                row.update(failed_fields(exc))
            row["wall_time_s"] = time.perf_counter() - t0
            rows.append(row)
        ComparisonKind._audit(cell, system, audited)
        return rows

    @staticmethod
    def _audit(cell, system, audited):
        """The soundness audits of a cell's certified estimates (one gain), simulated
        together (:func:`roacompare.compare.audits`); each row's ``wall_time_s`` gets its
        share of their time by states sampled. Should that fail, each is audited alone,
        so a failure is its own row's."""
        if not audited:
            return
        kw = dict(
            n=cell["audit_samples"], steps=cell["audit_steps"], substeps=cell["audit_substeps"], seed=cell["seed"]
        )
        t0 = time.perf_counter()
        try:
            results = audits([e for _, e in audited], system, **kw)
        except Exception:
            results = None
        if results is not None:
            dt, total = time.perf_counter() - t0, sum(a["n_sampled"] for a in results)
            for (row, _), a in zip(audited, results):
                row.update(ComparisonKind._audit_fields(a))
                row["wall_time_s"] += dt * (a["n_sampled"] / total if total else 1.0 / len(audited))
            return
        for row, e in audited:
            t0 = time.perf_counter()
            try:
                row.update(ComparisonKind._audit_fields(audit(e, system, **kw)))
            except Exception as exc:
                row.update(failed_fields(exc))
            row["wall_time_s"] += time.perf_counter() - t0

    @staticmethod
    def _audit_fields(a) -> dict:
        return dict(
            audit_n=a["n_sampled"],
            audit_failed=a["n_failed"],
            audit_left_domain=a["n_left_domain"],
            audit_left_set=a["n_left_set"],
            audit_undecided=a["n_undecided"],
            audit_worst="" if a["worst_state"] is None else json.dumps(a["worst_state"]),
        )

    def pivot(self, spec, rows, context):
        ev = rows[rows["kind"] == "evaluation"].copy()
        syn = rows[rows["kind"] == "synthesis"].copy()
        stem = self.output(spec)
        out = {}
        if len(ev):
            ev["label"] = mode_label(ev)
            out.update(evaluation_tables(stem, ev, syn))
        out.update(pareto_tables(syn))
        return out
