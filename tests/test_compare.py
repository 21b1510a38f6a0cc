import itertools

import numpy as np
import pytest

import roacompare as rc
from roacompare.compare import audit, discordant_pairs, pareto_front, ranking_agreement, tightness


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
    s = rc.benchmark("pendulum_b")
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
    s = rc.benchmark(name)
    g = rc.StateGrid(s, 61)
    rng = np.random.default_rng(2)
    lo, hi = s.gain_range
    Ks = [rc.lqr_gain(s)] + [K for K in (lo + (hi - lo) * rng.random((30,) + lo.shape))
                             if rc.ClosedLoop(s, K).is_stable][:4]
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
    s = rc.benchmark("pendulum_a")
    g = rc.StateGrid(s, 61)
    K = rc.lqr_gain(s)
    bad = _Unsound().estimate(s, K, g)
    res = audit(bad, s, n=200, steps=1500, substeps=2)
    assert res["n_failed"] > 0 and res["worst_state"] is not None
    x0 = np.array([res["worst_state"]])
    assert bad.contains(x0)[0]  # the offending state is inside the claimed set
    good = audit(rc.get_estimator("quadratic").estimate(s, K, g), s, n=200, steps=1500, substeps=2)
    assert good["n_failed"] == 0 and good["n_sampled"] == 200


def test_pareto_front():
    J = np.array([1.0, 2.0, 2.0, 3.0, np.inf, 1.5, 0.5])
    R = np.array([10, 20, 15, 18, 99, 10, -1])
    front = pareto_front(J, R)
    assert list(front) == [0, 1]
