"""quadratic_sdp: LDI construction, SDP against quadratic and sampling, soundness, failures."""

import numpy as np
import pytest

import roacompare as rc
from roacompare import plugin
from roacompare.testing import assert_sound, cubic_system, parametrize_with_checks

cp = pytest.importorskip("cvxpy")

from roacompare.estimators.sdp import (  # noqa: E402  (after the importorskip)
    QuadraticSdpEstimator,
    active_coordinates,
    secant_ldi,
    solve_status,
)


@pytest.fixture(scope="module")
def pendulum():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 101)
    K = rc.lqr_gain(system)
    sampling = rc.get_estimator("sampling").estimate(system, K, grid)
    return system, grid, K, sampling


@pytest.fixture(scope="module")
def sdp_pendulum(pendulum):
    system, grid, K, _ = pendulum
    return rc.get_estimator("quadratic_sdp").estimate(system, K, grid)


def test_registered():
    assert isinstance(rc.get_estimator("quadratic_sdp"), QuadraticSdpEstimator)


def test_secant_ldi_is_the_pendulum_sector_bound():
    # acc/(2 pi) = (g / l) sin(pi x1) / (2 pi) + ...: the secant of x1 is
    # (g / (2 l)) sin(th)/th, so on |th| <= pi r it spans [(g/2l) sin(pi r)/(pi r), g/2l].
    system = rc.get_system("pendulum_a")
    g_l = system.params["gravity"] / system.params["length"]
    for r in (0.3, 0.6, 1.0):
        verts, varying = secant_ldi(system, [r, 1.0], points=41)
        assert varying == [(1, 0)]
        vals = sorted(A[1, 0] for A, _ in verts)
        th = np.pi * r
        assert vals[0] == pytest.approx(0.5 * g_l * np.sin(th) / th, abs=1e-6)
        assert vals[1] == pytest.approx(0.5 * g_l, rel=1e-6)
    assert active_coordinates(system).tolist() == [True, False]
    # the aircraft model is linear: no varying entry, no active coordinate
    air = rc.get_system("aircraft_pitch")
    assert secant_ldi(air, np.ones(3))[1] == [] and not active_coordinates(air).any()


def test_secants_reproduce_the_dynamics():
    # f(x, w) = Mx x + Mw w must hold exactly at any state for the LDI to contain f.
    from roacompare.estimators.sdp import _secants

    rng = np.random.default_rng(1)
    for name in ("pendulum_a", "vehicle_steering", "van_der_pol"):
        s = rc.get_system(name)
        n = s.n_states
        z = np.concatenate([rng.uniform(-1, 1, (50, n)) * s.scale, rng.uniform(-1, 1, (50, 1)) * s.u_max], axis=1)
        for kind in ("staircase", "segment"):
            M = _secants(s, z, kind)
            f = s.f(z[:, :n], z[:, n:])
            assert np.allclose(np.einsum("sij,sj->si", M, z), f, atol=1e-6), (name, kind)


def test_sdp_beats_quadratic_and_stays_in_sampling(pendulum, sdp_pendulum):
    system, grid, K, sampling = pendulum
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    est = sdp_pendulum
    assert est.status == rc.Status.OK and est.certified
    # measured: 21 % vs 8 % of the grid; a P no better than the LQR cost's would fail
    assert est.count >= 2 * quad.count
    assert not (est.inside & ~sampling.inside).any()
    assert est.diagnostics["sdp_level"] == 1.0 and 0 < est.diagnostics["region_scale"] <= 1


def test_sdp_sound_in_simulation(pendulum, sdp_pendulum):
    system = pendulum[0]
    assert_sound(sdp_pendulum, system, n=150, steps=2000)


def test_certified_level_is_the_shared_certifiers(pendulum, sdp_pendulum):
    system, grid, K, _ = pendulum
    P = sdp_pendulum.lyapunov.P
    X = grid.points
    V = np.sum((X @ P) * X, axis=1)
    Xn = plugin.rk4_step(system, X, K)
    cert = rc.certify_values(V, np.sum((Xn @ P) * Xn, axis=1), grid)
    assert float(cert.level) == pytest.approx(sdp_pendulum.level, rel=1e-12)
    assert np.array_equal(cert.inside, sdp_pendulum.inside)


def test_program_is_built_once_per_system(pendulum):
    system, grid, K, _ = pendulum
    est = QuadraticSdpEstimator(region_candidates=2, region_refine=0)
    est.estimate(system, K, grid)
    prob = est._model(system).program.problem
    est.estimate(system, 0.8 * K, grid)
    assert est._model(system).program.problem is prob
    assert prob.is_dpp()


def test_cubic_system_known_roa():
    system = cubic_system()
    grid = rc.StateGrid(system, 61)
    est = rc.get_estimator("quadratic_sdp").estimate(system, [[0.0]], grid)
    x = grid.points[:, 0]
    assert est.ok and not est.inside[np.abs(x) >= 1].any()
    assert est.inside[np.abs(x) <= 0.9 + 1e-9].all()


def test_solve_status_maps_infeasible_to_estimation_error():
    x = cp.Variable()
    prob = cp.Problem(cp.Minimize(x), [x >= 1, x <= 0])
    with pytest.raises(rc.EstimationError, match="CLARABEL: infeasible"):
        solve_status(prob, "CLARABEL", None)
    with pytest.raises(rc.EstimationError, match="SCS: infeasible"):
        solve_status(prob, "CLARABEL", "SCS")


def test_clarabel_failure_is_retried_regularized_before_the_fallback(monkeypatch):
    x = cp.Variable(2)
    prob = cp.Problem(cp.Minimize(cp.sum(x)), [x >= 1])
    calls = []
    real = cp.Problem.solve

    def flaky(self, *args, **kwargs):
        calls.append((kwargs.get("solver"), kwargs.get("static_regularization_constant")))
        if kwargs.get("solver") == "CLARABEL" and "static_regularization_constant" not in kwargs:
            raise cp.error.SolverError("simulated numerical failure")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(cp.Problem, "solve", flaky)
    status, message = solve_status(prob, "CLARABEL", "SCS")
    assert status == rc.Status.OK and prob.value == pytest.approx(2.0, rel=1e-6)
    assert calls == [("CLARABEL", None), ("CLARABEL", 1e-7)]  # SCS never needed
    assert "CLARABEL: solver error (simulated numerical failure)" in message
    assert message.endswith("CLARABEL (regularized): optimal")


def test_solver_failure_gives_failed_estimate(pendulum, monkeypatch):
    system, grid, K, _ = pendulum

    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("simulated breakdown")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    est = QuadraticSdpEstimator(region_candidates=2, region_refine=0).estimate(system, K, grid)
    assert est.status == rc.Status.FAILED and est.count == 0 and not est.certified
    assert "CLARABEL: solver error (simulated breakdown)" in est.message
    assert "SCS: solver error" in est.message


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(solver="MOSEK"), "unknown solver"),
        (dict(solver="clarabel"), "unknown solver"),
        (dict(fallback_solver="ECOS"), "unknown fallback_solver"),
        (dict(shape="round"), "unknown shape"),
        (dict(secant="chord"), "unknown secant"),
        (dict(certifier="exact"), "unknown certifier"),
        (dict(region_candidates=0), "region_candidates"),
        (dict(ldi_points=2.5), "ldi_points"),
        (dict(lqr_candidate="yes"), "lqr_candidate"),
        (dict(decrease_margin=1.0), "decrease_margin"),
        (dict(decrease_margin=-0.1), "decrease_margin"),
        # of the wrong type: refused naming the hyperparameter, not a TypeError later
        (dict(decrease_margin="0.1"), "decrease_margin"),
        (dict(decrease_margin=float("nan")), "decrease_margin"),
        (dict(decrease_margin=True), "decrease_margin"),
        (dict(region_candidates=None), "region_candidates"),
        (dict(region_refine="2"), "region_refine"),
        (dict(ldi_points=float("inf")), "ldi_points"),
        (dict(region_candidates=5.0), "region_candidates"),
    ],
)
def test_bad_hyperparameters(kwargs, word):
    with pytest.raises(ValueError, match=word):
        QuadraticSdpEstimator(**kwargs)
    with pytest.raises(ValueError, match=word):
        rc.get_estimator("quadratic_sdp", **kwargs)


def test_good_hyperparameters_of_numpy_types():
    est = QuadraticSdpEstimator(region_candidates=np.int64(3), decrease_margin=np.float64(0.1))
    assert est.decrease_margin == 0.1 and QuadraticSdpEstimator(decrease_margin=0).decrease_margin == 0


@pytest.mark.parametrize("shape", ["box", "ball"])
def test_shape_sets_also_beat_quadratic(pendulum, shape):
    system, grid, K, sampling = pendulum
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    est = QuadraticSdpEstimator(shape=shape).estimate(system, K, grid)
    assert est.ok and est.count > quad.count
    assert not (est.inside & ~sampling.inside).any()


# the defaults run in tests/test_conformance.py; here a non-default setting
@parametrize_with_checks([QuadraticSdpEstimator(shape="box", secant="segment", region_candidates=3)])
def test_conformance(estimator, check):
    check(estimator)


def test_lipschitz_certifier_is_stricter(pendulum, sdp_pendulum):
    system, grid, K, _ = pendulum
    est = QuadraticSdpEstimator(certifier="lipschitz").estimate(system, K, grid)
    assert est.ok and 0 < est.count <= sdp_pendulum.count


@pytest.mark.parametrize("K", [[[1.96992095, 3.52848298]], [[1.10048454, 3.44568708]]])
def test_verified_strict_candidate_never_proves_less(K):
    # vehicle_steering: with the strict candidate among the ranked ones, a region-scale
    # candidate that the margin-free run proves was never tried (73 vs 83, 141 vs 155
    # points); the strict candidate's proof comes in addition
    system = rc.get_system("vehicle_steering")
    grid = rc.StateGrid(system, 21)
    K = np.array(K)
    est = {
        dm: QuadraticSdpEstimator(certifier="verified", decrease_margin=dm).estimate(system, K, grid)
        for dm in (0.05, 0.0)
    }
    assert all(e.ok and e.diagnostics["verified"] for e in est.values())
    assert est[0.05].count >= est[0.0].count > 0
    assert est[0.05].diagnostics["proofs"] <= est[0.0].diagnostics["proofs"] + 1
    if est[0.05].diagnostics["candidate"] != "strict":
        assert np.array_equal(est[0.05].inside, est[0.0].inside)


# ----------------------------------------------------------------------------- vs quadratic
def test_never_below_quadratic_the_lqr_ellipsoid_is_a_candidate():
    # van_der_pol at K_LQR: the SDP's best P certifies less than the LQR cost's P
    # (measured 399 vs 549 points on this grid), so the LQR candidate wins
    system = rc.get_system("van_der_pol")
    grid = rc.StateGrid(system, 41)
    K = rc.lqr_gain(system)
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    est = QuadraticSdpEstimator().estimate(system, K, grid)
    only_sdp = QuadraticSdpEstimator(lqr_candidate=False).estimate(system, K, grid)
    # (the strict SDP candidate, 403 points, beats the non-strict one here)
    assert only_sdp.count < quad.count and only_sdp.diagnostics["candidate"] in ("sdp", "strict")
    assert est.ok and est.count == quad.count and est.diagnostics["candidate"] == "lqr"
    assert np.array_equal(est.inside, quad.inside)
    assert np.allclose(est.lyapunov.P, rc.cost_matrix(system, K))


def test_no_sdp_solution_reports_the_lqr_ellipsoid():
    # a stabilizing pendulum gain of the range where every region scale gives a
    # singular Q: the LQR candidate is reported (status ok), not a failed estimate
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 41)
    K = np.array([[5.91425603, -0.90098588]])
    quad = rc.get_estimator("quadratic").estimate(system, K, grid)
    est = QuadraticSdpEstimator(region_candidates=2, region_refine=0).estimate(system, K, grid)
    assert est.ok and est.diagnostics["candidate"] == "lqr" and est.count == quad.count > 0
    assert "reported the LQR-cost ellipsoid" in est.message
    with pytest.raises(rc.EstimationError, match="no region scale"):
        QuadraticSdpEstimator(region_candidates=2, region_refine=0, lqr_candidate=False)._estimate(
            system, rc.ClosedLoop(system, K), grid
        )
