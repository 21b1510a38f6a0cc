"""The README's Python examples run as written."""

import pathlib
import re

import numpy as np

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), re.S)


def test_api_example_runs():
    code = _blocks()[0]
    ns: dict = {}
    exec(compile(code, "README-api", "exec"), ns)
    est = ns["est"]
    assert est.count == 5181 and abs(est.level - 9.55) < 0.01  # the numbers the README shows


def test_plugin_example_passes_conformance():
    code = _blocks()[1]
    ns: dict = {}
    exec(compile(code, "README-plugin", "exec"), ns)
    from roacompare.testing import check_estimator

    est = ns["BallEstimator"]()
    check_estimator(est)
    assert est.get_params() == {"certifier": "grid"}
    assert np.isfinite(est.estimate(__import__("roacompare").benchmark("van_der_pol"),
                                    [[0.0, 0.0]]).level)
