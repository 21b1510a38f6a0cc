import numpy as np
import pytest

import roacompare as rc


@pytest.fixture(scope="module")
def pendulum():
    s = rc.get_system("pendulum_a")
    return s, rc.StateGrid(s, 61)


def test_k_lqr_needs_no_search(pendulum):
    s, g = pendulum
    r = rc.synthesize(s, "quadratic", objective="K_LQR", grid=g)
    assert np.allclose(r.K, rc.lqr_gain(s)) and r.iterations == 0 and r.pct_cost == 0 and r.pct_roa == 0


@pytest.mark.parametrize("estimator", ["quadratic", "sampling"])
def test_kmax_and_ko_against_lqr(pendulum, estimator):
    s, g = pendulum
    kw = dict(grid=g, particles=10, seed=3, max_iter=25, patience=8)
    kmax = rc.synthesize(s, estimator, objective="K_max", **kw)
    ko = rc.synthesize(s, estimator, objective="K_O", **kw)
    assert kmax.count >= kmax.count_lqr and kmax.pct_roa >= 0
    assert ko.J <= kmax.J * (1 + 1e-9)
    assert ko.fitness <= 0.0  # never worse than K_LQR's fitness (1 - 1)
    lo, hi = s.gain_range
    assert np.all(kmax.K >= lo) and np.all(kmax.K <= hi)
    # the reported numbers are those of the gain
    assert kmax.J == pytest.approx(rc.lqr_cost(s, kmax.K))
    assert kmax.count == rc.get_estimator(estimator).estimate(s, kmax.K, g).count
    assert ko.estimates <= ko.evaluations + 1  # cache: no gain estimated twice


def test_same_seed_same_result(pendulum):
    s, g = pendulum
    a = rc.synthesize(s, "quadratic", grid=g, particles=6, seed=11, max_iter=10)
    b = rc.synthesize(s, "quadratic", grid=g, particles=6, seed=11, max_iter=10)
    ra, rb = a.to_record(), b.to_record()
    # every timing has its column, and the parts are within the whole
    assert {"wall_time_s", "estimate_time_s", "cost_time_s"} <= set(ra)
    assert 0 < ra["cost_time_s"] and ra["estimate_time_s"] + ra["cost_time_s"] <= ra["wall_time_s"]
    for k in ra:
        if not k.endswith("_time_s"):
            assert ra[k] == rb[k], k


class _Flaky(rc.RoaEstimator):
    """Fails (raises, or returns failed) for gains with K[0, 1] > 3."""

    name = "flaky"
    certified = False

    def __init__(self, *, mode: str = "raise"):
        self.mode = mode

    def _estimate(self, system, loop, grid):
        if loop.K[0, 1] > 3.0:
            if self.mode == "raise":
                raise RuntimeError("boom")
            raise rc.EstimationError("solver said no")
        inside = np.linalg.norm(grid.points, axis=1) < 0.1 * loop.K[0, 0]
        return self.make_estimate(system, loop.K, grid, inside=inside)


@pytest.mark.parametrize("mode", ["raise", "failed"])
def test_failing_estimator_is_recorded_and_search_goes_on(pendulum, mode):
    s, g = pendulum
    r = rc.synthesize(
        s,
        _Flaky(mode=mode),
        objective="K_max",
        grid=g,
        particles=8,
        seed=0,
        max_iter=10,
        include_lqr=False,
        gain_range=([[1.0, 0.5]], [[10.0, 5.0]]),
    )
    assert r.failures > 0 and r.K[0, 1] <= 3.0 and np.isfinite(r.fitness)
    assert r.messages and ("boom" in r.messages[0] or "solver said no" in r.messages[0])


def test_unstable_gains_have_infinite_fitness(pendulum):
    s, g = pendulum
    fit = rc.synthesis.RoaFitness(s, rc.get_estimator("quadratic"), g, (1.0, 1.0))
    F = fit(np.array([[0.0, 0.0], rc.lqr_gain(s).ravel()]))
    assert F[0] == np.inf and F[1] == pytest.approx(0.0)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"objective": "K_best"}, "objective"),
        ({"weights": (0, 0)}, "weights"),
        ({"weights": (-1, 1)}, "weights"),
        ({"weights": "ab"}, "weights"),
        ({"weights": "12"}, "weights"),
        ({"gain_range": ([0.0], [1.0])}, "gain_range"),
        ({"gain_range": ([0, 0], [1, 1], [2, 2])}, "gain_range"),
        ({"parameters": (float("nan"), 1.6)}, "parameters"),
        ({"particles": 3.0}, "particles"),
        ({"seed": None}, "seed"),
        ({"objective": "K_LQR", "variant": "bogus"}, "variant"),
        ({"objective": "K_LQR", "weights": (1, 1)}, "K_LQR"),
    ],
)
def test_bad_synthesis_arguments(pendulum, kwargs, word):
    s, g = pendulum
    with pytest.raises(ValueError, match=word):
        rc.synthesize(s, "quadratic", grid=g, **kwargs)


class _Counting(rc.RoaEstimator):
    """quadratic's estimate, counting the calls."""

    name = "counting"
    certified = False

    def __init__(self):
        self.calls = 0
        self._store_params({})

    def _estimate(self, system, loop, grid):
        self.calls += 1
        return rc.get_estimator("quadratic")._estimate(system, loop, grid)


@pytest.mark.parametrize(
    "kwargs, word",
    [({"particles": -3}, "particles"), ({"variant": "bogus"}, "variant"), ({"grid": "other"}, "does not cover")],
)
def test_bad_settings_are_refused_before_any_estimate(pendulum, kwargs, word):
    # the K_LQR estimate comes first (minutes with sos or neural at 251 points): a bad PSO
    # setting or a grid of another system is refused before it; the grid's error is a
    # ValueError naming both, not an estimator failure "at K_LQR"
    s, g = pendulum
    est = _Counting()
    if kwargs.get("grid") == "other":
        kwargs = {"grid": rc.StateGrid(rc.get_system("pendulum_b"), 15)}
    with pytest.raises(ValueError, match=word):
        rc.synthesize(s, est, **{"grid": g, **kwargs})
    assert est.calls == 0


def test_weights_alone_always_search(pendulum):
    # weights (1, 0) are K_LQR's, but without objective="K_LQR" they run the search in
    # the given range (they used to return the Riccati gain, outside the range, unsearched)
    s, g = pendulum
    lo, hi = np.array([[5.0, 1.0]]), np.array([[6.0, 2.0]])
    r = rc.synthesize(s, "quadratic", weights=(1, 0), gain_range=(lo, hi), grid=g, particles=4, max_iter=3, patience=3)
    assert r.objective == "custom" and r.iterations == 3
    assert np.all(r.K >= lo) and np.all(r.K <= hi)
    assert rc.synthesize(s, "quadratic", weights=(0, 1), grid=g, particles=3, max_iter=1).objective == "K_max"


def test_unknown_estimator_name(pendulum):
    s, g = pendulum
    with pytest.raises(ValueError, match="unknown estimator"):
        rc.synthesize(s, "neuralish", grid=g)


def test_recorded_failed_estimates_have_no_roa_size(pendulum):
    # a failed estimate's count was 0, a genuine empty set to the Pareto front (which
    # drops negative sizes, "failed estimates"): now -1, as an unstable gain's
    s, g = pendulum
    r = rc.synthesize(
        s,
        _Flaky(mode="failed"),
        objective="K_max",
        grid=g,
        particles=8,
        seed=0,
        max_iter=6,
        include_lqr=False,
        gain_range=([[1.0, 0.5]], [[10.0, 5.0]]),
        record=True,
    )
    v = r.visited
    failed = np.isfinite(v["J"]) & (v["K"][:, 0, 1] > 3.0)
    assert failed.any() and (v["count"][failed] == -1).all()
    assert (v["count"][np.isfinite(v["J"]) & ~failed] >= 0).all()
    from roacompare.compare import pareto_front

    assert not failed[pareto_front(v["J"], v["count"])].any()


@pytest.mark.parametrize("bad", [float("nan"), -1.0, "x"])
def test_strict_cost_matrix_names_a_bad_regularize(pendulum, bad):
    from roacompare.lqr import strict_cost_matrix

    s, _ = pendulum
    with pytest.raises(ValueError, match="regularize"):
        strict_cost_matrix(s, rc.lqr_gain(s), bad)
