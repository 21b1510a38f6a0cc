"""A third-party plug-in package, installed into the test environment: its estimator is
found through the entry-point group, passes the conformance suite and drives a
synthesis; its system is a registered system like the built-in benchmarks, and the
tables CLI runs an experiment on it in a process pool."""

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
s = rc.get_system("pendulum_a")
r = rc.synthesize(s, "ball", objective="K_max", particles=5, seed=0, grid=rc.StateGrid(s, 31), max_iter=4, patience=2)
assert r.count >= r.count_lqr > 0
assert "damped_pendulum" in rc.available_systems()
p = rc.get_system("damped_pendulum", g=7.0)
assert p.params == {"g": 7.0} and p.hint("horizon") == 400
e = rc.get_estimator("quadratic").estimate(p, rc.lqr_gain(p), rc.StateGrid(p, 41))
assert e.ok and e.count > 0
print("OK", r.count, r.count_lqr)
"""


@pytest.fixture(scope="module")
def installed_plugin():
    pip = [sys.executable, "-m", "pip"]
    proc = subprocess.run(
        pip + ["install", "--no-deps", "--no-build-isolation", "--no-index", "-q", str(PKG)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.fail(f"could not install the plug-in package: {proc.stderr[-2000:]}")
    yield
    subprocess.run(pip + ["uninstall", "-y", "-q", "roacompare-ball"], capture_output=True)


def test_third_party_plugin_end_to_end(installed_plugin):
    # a fresh interpreter: entry points are read once per process
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("OK")


def test_plugin_system_in_the_tables_cli(installed_plugin, tmp_path):
    out = tmp_path / "plug"
    cmd = [
        sys.executable,
        "-m",
        "roacompare.tables",
        "--experiment",
        "table2",
        "--profile",
        "smoke",
        "--quiet",
        "--system",
        "damped_pendulum",
        "--estimator",
        "ball",
        "--jobs",
        "2",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import pandas as pd

    runs = pd.read_csv(out / "runs.csv")
    assert set(runs["benchmark"]) == {"damped_pendulum"} and (runs["status"] == "ok").all()
    t2 = pd.read_csv(out / "table2_ball.csv")
    assert list(t2["benchmark"].unique()) == ["damped_pendulum"]
