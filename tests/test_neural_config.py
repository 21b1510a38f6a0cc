"""Tests of the ``neural`` estimator's configuration: registration and capabilities, the
faithful defaults, validation of its hyperparameters, device selection and pickling.
"""

import dataclasses
import importlib.util
import pickle
import subprocess
import sys

import pytest
from _neural_helpers import FAST

pytestmark = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="the neural estimator needs torch")

import roacompare as rc  # noqa: E402


def test_registered_with_capabilities():
    cls = rc.estimator_class("neural")
    assert cls.__name__ == "NeuralEstimator"
    assert cls.certified and cls.supports_batch and cls.supports_device and cls.stochastic
    assert cls.required_modules == ("torch",)
    assert "seed" in cls.param_names() and "device" in cls.param_names()


def test_faithful_defaults():
    p = rc.get_estimator("neural").get_params()
    assert tuple(p["layers"]) == (64, 64, 64) and p["activation"] == "tanh" and p["eps"] == 1e-8
    assert p["dtype"] == "float64" and p["initial_radius"] == 0.1
    assert (p["pretrain_steps"], p["pretrain_lr"], p["pretrain_batch"]) == (300, 0.1, 1000)
    assert (p["outer_iters"], p["inner_steps"], p["lr"], p["batch_size"]) == (20, 10, 5e-3, 1000)
    # the gap horizon comes from the system's neural_horizon hint (the reference's 100
    # unless the system says otherwise)
    assert (p["level_multiplier"], p["horizon"], p["decrease_weight"]) == (1.3, None, 1000.0)
    assert p["classifier_level"] == 1.0 and p["pretrain_target"] == "reference"
    # Warm starts (the in-loop cost of a swarm) train in float32, certified in float64.
    assert p["warm_dtype"] == "float32" and p["warm_iters"] == 3
    # and stop after an iterate that does not enlarge the set
    assert p["warm_patience"] == 1


def test_gap_horizon_from_the_system_hint():
    for name, horizon in (("pendulum_a", 100), ("aircraft_pitch", 1000)):
        s = rc.get_system(name)
        assert s.hint("neural_horizon") == horizon
        grid = rc.StateGrid(s, 9 if s.n_states == 3 else 21)
        kw = dict(outer_iters=1, pretrain_steps=5, layers=(8, 8))
        est = rc.get_estimator("neural", **kw).estimate(s, rc.lqr_gain(s), grid)
        assert est.diagnostics["horizon"] == horizon
        est = rc.get_estimator("neural", horizon=7, **kw).estimate(s, rc.lqr_gain(s), grid)
        assert est.diagnostics["horizon"] == 7


def test_package_and_estimator_do_not_import_torch():
    # The registry lists and constructs estimators on machines without torch; only an
    # estimate imports the network and the trainer.
    code = (
        "import sys, roacompare as rc; from roacompare.estimators.neural import NeuralEstimator; "
        "NeuralEstimator(layers=[8, 8]); rc.estimator_class('neural'); print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


def test_config_is_frozen_and_normalized():
    from roacompare.estimators.neural.config import NeuralConfig

    est = rc.get_estimator("neural", layers=[8, 16])
    assert est.layers == [8, 16]  # the hyperparameter is stored unchanged
    cfg = NeuralConfig(**est.get_params())
    assert cfg.layers == (8, 16) and cfg.certifier == "grid"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0


@pytest.mark.parametrize(
    "kw, word",
    [
        (dict(layers=(64, 32)), "non-decreasing"),
        (dict(layers=()), "layers"),
        (dict(layers="64"), "layers"),
        (dict(activation="relu"), "activation"),
        (dict(dtype="float16"), "dtype"),
        (dict(warm_dtype="float16"), "warm_dtype"),
        (dict(warm_patience=0), "warm_patience"),
        (dict(warm_patience=1.5), "warm_patience"),
        (dict(warm_patience=True), "warm_patience"),
        (dict(level_multiplier=1.0), "level_multiplier"),
        (dict(lr=-1.0), "lr"),
        (dict(lr=float("nan")), "lr"),
        (dict(outer_iters=2.5), "outer_iters"),
        (dict(batch_size=0), "batch_size"),
        (dict(classifier_level="c_k"), "classifier_level"),
        (dict(certifier="exact"), "certifier"),
        (dict(keep="first"), "keep"),
        (dict(seed=-1), "seed"),
        (dict(seed=1.5), "seed"),
        (dict(device="gpu"), "device"),
        (dict(threads=0), "threads"),
        (dict(threads="all"), "threads"),
        (dict(warm_start="yes"), "warm_start"),
        (dict(boundary_outside=1), "boundary_outside"),
        (dict(pretrain_target="quadratic"), "pretrain_target"),
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(verify_budget=0), "verify_budget"),
    ],
)
def test_bad_hyperparameters(kw, word):
    with pytest.raises(ValueError, match=word):
        rc.get_estimator("neural", **kw)


def test_unknown_hyperparameter():
    with pytest.raises(TypeError):
        rc.get_estimator("neural", learning_rate=0.1)


def test_first_layer_narrower_than_state():
    system = rc.get_system("aircraft_pitch")
    est = rc.get_estimator("neural", layers=(2, 8), **FAST).estimate(
        system, rc.lqr_gain(system), rc.StateGrid(system, 5)
    )
    assert est.status == "failed" and "narrower" in est.message


def test_device_selection():
    import torch

    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 21)
    K = rc.lqr_gain(system)
    auto = rc.get_estimator("neural", device="auto", **FAST).estimate(system, K, grid)
    assert auto.diagnostics["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        est = rc.get_estimator("neural", device="cuda", **FAST).estimate(system, K, grid)
        assert est.status == "ok"
    else:
        with pytest.raises(RuntimeError, match="CUDA"):
            rc.get_estimator("neural", device="cuda", **FAST).estimate(system, K, grid)


def test_pickles_without_its_cache():
    system = rc.get_system("pendulum_a")
    grid = rc.StateGrid(system, 21)
    est = rc.get_estimator("neural", **FAST)
    est.estimate(system, rc.lqr_gain(system), grid)
    clone = pickle.loads(pickle.dumps(est))
    assert len(est._cache) == 1
    assert clone.get_params() == est.get_params() and len(clone._cache) == 0
