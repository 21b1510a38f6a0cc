import warnings
from importlib.metadata import EntryPoint

import numpy as np
import pytest

import roacompare as rc
from roacompare import registry


class _Toy(rc.RoaEstimator):
    name = "toy_registry"

    def __init__(self, *, width: float = 1.0):
        self.width = width

    def _estimate(self, system, loop, grid):
        inside = np.linalg.norm(grid.points / system.scale, axis=1) < 0.1 * self.width
        return self.make_estimate(system, loop.K, grid, inside=inside)


class _Clash(_Toy):
    name = "quadratic"


def test_unknown_name_lists_available():
    with pytest.raises(ValueError, match="unknown estimator 'nope'; available: .*quadratic.*sampling"):
        rc.get_estimator("nope")


def test_instance_passthrough_and_param_errors():
    q = rc.get_estimator("quadratic")
    assert rc.get_estimator(q) is q
    with pytest.raises(TypeError, match="instance"):
        rc.get_estimator(q, certifier="grid")
    with pytest.raises(TypeError, match="no hyperparameter"):
        rc.get_estimator("quadratic", bogus=1)
    with pytest.raises(TypeError, match="name or a RoaEstimator"):
        rc.get_estimator(3)


def test_register_and_clash(monkeypatch):
    monkeypatch.setattr(registry, "_ESTIMATORS", registry._ESTIMATORS.copy())
    rc.register_estimator(_Toy)
    assert "toy_registry" in rc.available_estimators()
    est = rc.get_estimator("toy_registry", width=2.0)
    assert est.get_params() == {"width": 2.0}
    rc.register_estimator(_Toy)  # same class again: fine

    class Other(_Toy):
        name = "toy_registry"

    with pytest.raises(ValueError, match="clashes"):
        rc.register_estimator(Other)


def test_malformed_classes_refused():
    class NoSub:
        name = "x"

    with pytest.raises(TypeError, match="not a RoaEstimator"):
        rc.register_estimator(NoSub)

    class Positional(_Toy):
        name = "positional"

        def __init__(self, width=1.0):
            self.width = width

    with pytest.raises(TypeError, match="keyword-only"):
        rc.register_estimator(Positional)

    class Stochastic(_Toy):
        name = "stoch"
        stochastic = True

    with pytest.raises(TypeError, match="seed"):
        rc.register_estimator(Stochastic)


def test_broken_entry_points_are_refused_with_warning(monkeypatch):
    eps = [
        EntryPoint("quadratic", "roacompare.estimators.quadratic:QuadraticEstimator", registry.ENTRY_POINT_GROUP),
        EntryPoint("ghost", "no_such_module_xyz:Est", registry.ENTRY_POINT_GROUP),
        EntryPoint("misnamed", "roacompare.estimators.quadratic:QuadraticEstimator", registry.ENTRY_POINT_GROUP),
        EntryPoint("quadratic", f"{__name__}:_Clash", registry.ENTRY_POINT_GROUP),
    ]
    monkeypatch.setattr(registry, "entry_points", lambda group: eps)
    fresh = registry._ESTIMATORS
    monkeypatch.setattr(registry, "_ESTIMATORS", registry._Group(fresh.kind, fresh.group, fresh.validate))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        listed = rc.available_estimators()  # names only: nothing loaded yet
        names = rc.available_estimators(installed_only=True)
    assert listed == ["ghost", "misnamed", "quadratic"]
    assert names == ["quadratic"]
    messages = " ".join(str(w.message) for w in caught)
    assert "ghost" in messages and "misnamed" in messages and "clashes" in messages
    assert set(registry.rejected_plugins()) == {"ghost", "misnamed", "quadratic"}
    assert rc.estimator_class("quadratic").__module__ == "roacompare.estimators.quadratic"
    with pytest.raises(ValueError, match="refused at registration: ModuleNotFoundError"):
        rc.get_estimator("ghost")


def test_missing_required_module(monkeypatch):
    class NeedsGhost(_Toy):
        name = "needs_ghost"
        required_modules = ("no_such_module_xyz",)

    monkeypatch.setattr(registry, "_ESTIMATORS", registry._ESTIMATORS.copy())
    rc.register_estimator(NeedsGhost)
    assert "needs_ghost" not in rc.available_estimators(installed_only=True)
    with pytest.raises(ImportError, match="no_such_module_xyz"):
        rc.get_estimator("needs_ghost")


def test_listing_imports_no_estimator_module():
    import subprocess
    import sys

    code = (
        "import sys, roacompare as rc; names = rc.available_estimators(); "
        "bad = sorted(m for m in sys.modules if m.startswith('roacompare.estimators') or m == 'torch'); "
        "assert {'neural', 'quadratic', 'sampling', 'sos', 'quadratic_sdp'} <= set(names), names; "
        "assert not bad, bad; rc.available_systems(); "
        "assert 'torch' not in sys.modules; rc.estimator_class('neural'); "
        "assert 'torch' not in sys.modules, 'loading the neural class imported torch'; print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
