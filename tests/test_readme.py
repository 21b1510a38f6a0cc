"""The README's Python examples run as written."""

import pathlib
import re

import numpy as np
import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def _block(word):
    return next(b for b in _blocks() if word in b)


def test_api_example_runs():
    code = _block('rc.benchmark("pendulum_a")')
    ns: dict = {}
    exec(compile(code, "README-api", "exec"), ns)
    est = ns["est"]
    assert est.count == 5181 and abs(est.level - 9.55) < 0.01  # the numbers the README shows


def test_plugin_example_passes_conformance():
    code = _block("class BallEstimator")
    ns: dict = {}
    exec(compile(code, "README-plugin", "exec"), ns)
    from roacompare.testing import check_estimator

    est = ns["BallEstimator"]()
    with pytest.warns(UserWarning, match="not importable"):  # exec'd: another process cannot import it
        check_estimator(est)
    assert est.get_params() == {"certifier": "grid"}
    assert np.isfinite(est.estimate(__import__("roacompare").benchmark("van_der_pol"), [[0.0, 0.0]]).level)


def test_own_system_example_runs(monkeypatch):
    from roacompare import systems

    monkeypatch.setattr(systems, "_FACTORIES", dict(systems._FACTORIES))
    ns: dict = {}
    exec(compile(_block('rc.ControlSystem("my_pendulum"'), "README-system", "exec"), ns)
    import roacompare as rc

    assert ns["r"].count >= ns["r"].count_lqr > 0
    assert rc.benchmark("my_pendulum") is ns["plant"] or rc.benchmark("my_pendulum").name == "my_pendulum"


def test_results_from_python_example(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile("import roacompare as rc\n" + _block("rc.run_experiment("), "README-results", "exec"), ns)
    assert list(ns["res"]["table1_quadratic"]["policy"]) == ["K_max", "K_O"]
    assert set(ns["again"]) == set(ns["res"])
