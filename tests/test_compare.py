import itertools

import numpy as np
import pytest

import roacompare as rc
from roacompare.compare import audit, audits, discordant_pairs, pareto_front, ranking_agreement, tightness


def test_kendall_matches_brute_force_pairs():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.integers(0, 6, 12).astype(float)
        b = rng.integers(0, 6, 12).astype(float)
        con = dis = 0
        tx = ty = 0
        for i, j in itertools.combinations(range(12), 2):
            da, db = np.sign(a[i] - a[j]), np.sign(b[i] - b[j])
            con += da * db > 0
            dis += da * db < 0
            tx += (da == 0) and (db != 0)
            ty += (db == 0) and (da != 0)
        assert discordant_pairs(a, b)[:2] == (con, dis)
        r = ranking_agreement(a, b)
        if np.isfinite(r["kendall_tau"]):
            tau_b = (con - dis) / np.sqrt((con + dis + tx) * (con + dis + ty))
            assert r["kendall_tau"] == pytest.approx(tau_b)
        assert r["wrong_fraction"] == pytest.approx(dis / 66)


def test_ranking_of_sampling_against_itself_is_one():
    s = rc.get_system("pendulum_b")
    g = rc.StateGrid(s, 31)
    rng = np.random.default_rng(1)
    lo, hi = s.gain_range
    Ks = [K for K in (lo + (hi - lo) * rng.random((40,) + lo.shape)) if rc.ClosedLoop(s, K).is_stable][:8]
    sizes = [e.count for e in rc.get_estimator("sampling").estimate_batch(s, Ks, g)]
    assert len(set(sizes)) > 1
    r = ranking_agreement(sizes, sizes)
    assert r["kendall_tau"] == pytest.approx(1.0) and r["wrong_fraction"] == 0.0


@pytest.mark.parametrize("name", ["pendulum_a", "vehicle_steering", "van_der_pol"])
def test_tightness_at_most_one_for_certified(name):
    s = rc.get_system(name)
    g = rc.StateGrid(s, 61)
    rng = np.random.default_rng(2)
    lo, hi = s.gain_range
    Ks = [rc.lqr_gain(s)] + [
        K for K in (lo + (hi - lo) * rng.random((30,) + lo.shape)) if rc.ClosedLoop(s, K).is_stable
    ][:4]
    refs = rc.get_estimator("sampling").estimate_batch(s, Ks, g)
    for est in rc.available_estimators(installed_only=True):
        cls = rc.estimator_class(est)
        if not cls.certified or est == "neural":  # neural: see tests/test_neural.py
            continue
        n = 1 if est == "sos" else len(Ks)  # SOS programs take seconds per gain
        for K, ref in zip(Ks[:n], refs[:n]):
            t = tightness(rc.get_estimator(est).estimate(s, K, g), ref)
            assert t["ratio"] <= 1.0 + 1e-12 and t["outside"] == 0 and t["coverage"] == pytest.approx(t["ratio"])


class _Unsound(rc.RoaEstimator):
    """Claims the quadratic sublevel set at 30 times its certified level."""

    name = "unsound"
    certified = True

    def __init__(self, *, blow_up: float = 30.0):
        self.blow_up = blow_up

    def _estimate(self, system, loop, grid):
        q = rc.get_estimator("quadratic").estimate(system, loop.K, grid)
        V, level = q.lyapunov, q.level * self.blow_up
        return self.make_estimate(system, loop.K, grid, inside=V(grid.points) < level, level=level, lyapunov=V)


def test_audit_catches_an_unsound_estimator():
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, 61)
    K = rc.lqr_gain(s)
    bad = _Unsound().estimate(s, K, g)
    res = audit(bad, s, n=200, steps=1500, substeps=2)
    assert res["n_failed"] > 0 and res["worst_state"] is not None
    x0 = np.array([res["worst_state"]])
    assert bad.contains(x0)[0]  # the offending state is inside the claimed set
    good = audit(rc.get_estimator("quadratic").estimate(s, K, g), s, n=200, steps=1500, substeps=2)
    assert good["n_failed"] == 0 and good["n_sampled"] == 200


def test_audits_together_are_the_audits_one_by_one():
    # states of one gain are simulated as one array, each estimate's rows against its own
    # V and level: an unsound set beside sound ones, another gain, an uncertified estimate
    # and an empty one must each get exactly the audit it gets alone
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, 41)
    K = rc.lqr_gain(s)
    K2 = 1.3 * K
    quad = rc.get_estimator("quadratic")
    empty = quad.make_estimate(
        s, K, g, inside=np.zeros(g.n_points, bool), level=0.0, lyapunov=quad.estimate(s, K, g).lyapunov
    )
    ests = [
        quad.estimate(s, K, g),
        _Unsound().estimate(s, K, g),
        quad.estimate(s, K2, g),
        rc.get_estimator("sampling").estimate(s, K, g),
        empty,
        _Unsound(blow_up=10.0).estimate(s, K2, g),
    ]
    kw = dict(n=60, steps=400, substeps=2, seed=3)
    together = audits(ests, s, **kw)
    alone = [audit(e, s, **kw) for e in ests]
    assert together == alone
    assert together[1]["n_failed"] > 0 and together[0]["n_failed"] == 0 and together[4]["n_sampled"] == 0


class _RaisingV(_Unsound):
    """A certified estimate whose V fails when the audit evaluates it off the grid."""

    name = "raising_v"

    def _estimate(self, system, loop, grid):
        e = super()._estimate(system, loop, grid)

        def V(x):
            if len(x) != grid.n_points:
                raise RuntimeError("V broke")
            return e.lyapunov(x)

        return self.make_estimate(system, loop.K, grid, inside=e.inside, level=e.level, lyapunov=V)


def test_a_failing_audit_fails_its_own_row_only(monkeypatch):
    from roacompare.pipeline import kinds as kinds_pkg
    from roacompare.pipeline.kinds import comparison as comparison_kind

    made = {"quadratic": lambda: rc.get_estimator("quadratic"), "raising_v": _RaisingV, "unsound": _Unsound}
    monkeypatch.setattr(comparison_kind, "get_estimator", lambda name, **params: made[name]())
    s = rc.get_system("pendulum_a")
    cell = dict(
        benchmark="pendulum_a",
        points_per_dim=21,
        K=rc.lqr_gain(s).tolist(),
        reference_horizon=1,
        gain_id="K_LQR",
        gain_source="lqr",
        seed=0,
        audit_samples=30,
        audit_steps=50,
        audit_substeps=1,
        evaluators=[["quadratic", {}], ["raising_v", {}], ["unsound", {}]],
    )
    rows = kinds_pkg.ComparisonKind._evaluate(cell)
    assert [r["status"] for r in rows] == [rc.Status.OK, rc.Status.FAILED, rc.Status.OK]
    assert "V broke" in rows[1]["message"] and rows[1]["count"] > 0  # the estimate's fields stay
    assert rows[0]["audit_n"] == 30 and rows[0]["audit_failed"] == 0
    assert rows[2]["audit_n"] == 30 and rows[2]["audit_failed"] > 0
    assert all(r["wall_time_s"] >= r["estimate_time_s"] for r in rows)


def test_pareto_front():
    J = np.array([1.0, 2.0, 2.0, 3.0, np.inf, 1.5, 0.5])
    R = np.array([10, 20, 15, 18, 99, 10, -1])
    front = pareto_front(J, R)
    assert list(front) == [0, 1]
