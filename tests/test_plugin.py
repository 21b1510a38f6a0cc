"""A third-party estimator package, installed into the test environment, is found through
the entry-point group, passes the conformance suite and drives a synthesis."""

import pathlib
import subprocess
import sys

import pytest

PKG = pathlib.Path(__file__).parent / "plugin_pkg"

SCRIPT = r"""
import roacompare as rc
from roacompare.testing import check_estimator
assert "ball" in rc.available_estimators(), rc.available_estimators()
est = rc.get_estimator("ball")
assert type(est).__module__ == "roacompare_ball"
check_estimator(est)
s = rc.benchmark("pendulum_a")
r = rc.synthesize(s, "ball", objective="K_max", particles=5, seed=0, grid=rc.StateGrid(s, 31), max_iter=4, patience=2)
assert r.count >= r.count_lqr > 0
print("OK", r.count, r.count_lqr)
"""


@pytest.fixture(scope="module")
def installed_plugin():
    pip = [sys.executable, "-m", "pip"]
    proc = subprocess.run(pip + ["install", "--no-deps", "--no-build-isolation", "--no-index", "-q", str(PKG)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"could not install the plug-in package: {proc.stderr[-2000:]}")
    yield
    subprocess.run(pip + ["uninstall", "-y", "-q", "roacompare-ball"], capture_output=True)


def test_third_party_plugin_end_to_end(installed_plugin):
    # a fresh interpreter: entry points are read once per process
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("OK")
