"""Verified mode on systems written about an operating point: an equilibrium that holds by
cancellation (``sin(x1 + a) - sin(a)``) is enclosed a few ulps wide, not as 0, so the
origin's proof needs the system's declaration (``equilibrium="declared"``), which the
verifier checks and then proves ``Phi - Phi(0)``."""

import numpy as np
import pytest

import roacompare as rc
from roacompare.verify import EQUILIBRIUM_TOLERANCE


def _tilted(x, u, trim=0.6):
    # a damped pendulum about a tilted trim angle, in deviation coordinates
    return np.stack([x[..., 1], -0.8 * x[..., 1] - 2.0 * (np.sin(x[..., 0] + 0.6) - np.sin(trim)) + u[..., 0]], axis=-1)


def _offset_oscillator(x, u):
    # a damped oscillator with an offset arctan spring
    return np.stack(
        [x[..., 1], -x[..., 0] - 0.6 * x[..., 1] + 0.8 * (np.arctan(x[..., 0] + 0.4) - np.arctan(0.4)) + u[..., 0]],
        axis=-1,
    )


def _system(f, equilibrium, name="offset"):
    return rc.ControlSystem(name, f, ([-3.0, -3.0], [3.0, 3.0]), [1.0], tau=0.02, equilibrium=equilibrium)


K0 = np.zeros((1, 2))


def test_the_declaration_is_validated():
    with pytest.raises(ValueError, match="equilibrium must be one of 'exact', 'declared'"):
        _system(_tilted, "assumed")
    assert rc.get_system("pendulum_a").equilibrium == "exact"
    assert _system(_tilted, "declared").key() != _system(_tilted, "exact").key()


def test_without_the_declaration_nothing_is_proved_and_the_diagnostics_say_why():
    s = _system(_tilted, "exact")
    est = rc.get_estimator("quadratic", certifier="verified").estimate(s, K0, rc.StateGrid(s, 41))
    assert est.ok and est.count == 0 and est.diagnostics["limited_by"] == "origin"
    assert est.diagnostics["equilibrium"] == "inexact" and 0 < est.diagnostics["equilibrium_shift"] < 1e-14


@pytest.mark.parametrize("f", [_tilted, _offset_oscillator], ids=["tilted_pendulum", "offset_oscillator"])
@pytest.mark.parametrize("name", ["quadratic", "quadratic_sdp", "sos"])
def test_a_declared_equilibrium_is_proved_near_the_grid_level(f, name):
    s = _system(f, "declared")
    grid = rc.StateGrid(s, 61)
    plain = rc.get_estimator(name).estimate(s, K0, grid)
    est = rc.get_estimator(name, certifier="verified").estimate(s, K0, grid)
    assert plain.ok and plain.count > 0.1 * grid.n_points
    assert est.ok and est.diagnostics["verified"] and est.diagnostics["equilibrium"] == "declared"
    assert 0 < est.diagnostics["equilibrium_shift"] <= EQUILIBRIUM_TOLERANCE * 3.0
    assert 0.9 * plain.level <= est.level <= plain.level
    assert est.count >= 0.85 * plain.count


def test_the_neural_certificate_of_a_declared_equilibrium_is_proved_too():
    pytest.importorskip("torch")
    s = _system(_tilted, "declared")
    grid = rc.StateGrid(s, 61)
    plain = rc.get_estimator("neural", seed=0).estimate(s, K0, grid)
    est = rc.get_estimator("neural", seed=0, certifier="verified").estimate(s, K0, grid)
    assert plain.ok and est.ok and est.diagnostics["equilibrium"] == "declared"
    assert 0.9 * plain.level <= est.level <= plain.level


def test_the_proved_set_of_a_declared_equilibrium_is_invariant_in_a_fine_simulation():
    # an independent check of the claim: states the verified set contains, simulated with
    # 8 RK4 sub-steps per step (the certificate's model has one), never leave the set's
    # sublevel and end near the origin
    s = _system(_tilted, "declared")
    est = rc.get_estimator("sos", certifier="verified").estimate(s, K0, rc.StateGrid(s, 61))
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (20000, 2))
    x = x[est.contains(x)][:3000]
    assert len(x) == 3000
    fine = rc.ClosedLoop(s, K0, substeps=8)
    V = est.lyapunov
    for _ in range(600):
        x = fine.step(x)
        assert np.all(np.abs(x) <= 3.0) and np.all(V(x) < est.level)
    assert np.abs(x).max() < 0.05


def test_a_wrong_declaration_is_refused_by_name():
    # the trim is off by 1e-12 rad: f(0, 0) = 1.6e-12 passes the system's own check (f(0,
    # 0) = 0 up to 1e-9), but the enclosure of Phi(0) does not hold 0
    s = _system(lambda x, u: _tilted(x, u, trim=0.6 + 1e-12), "declared", name="wrong_trim")
    est = rc.get_estimator("quadratic", certifier="verified").estimate(s, K0, rc.StateGrid(s, 21))
    assert est.status == "failed"
    assert "declares its equilibrium" in est.message and "not its equilibrium" in est.message
    # grid mode has no such proof to make: the estimate is as before
    assert rc.get_estimator("quadratic").estimate(s, K0, rc.StateGrid(s, 21)).status != "failed"
