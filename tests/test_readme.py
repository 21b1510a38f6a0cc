"""The Python examples of the README and of the docs run as written."""

import pathlib
import re

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def _blocks(path):
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


def _run(path, word, ns=None):
    """Execute the one python block of ``path`` that contains ``word``."""
    found = [b for b in _blocks(path) if word in b]
    where = path.relative_to(ROOT)
    assert len(found) == 1, f"{where}: {len(found)} python blocks contain {word!r}, expected 1"
    ns = {} if ns is None else ns
    exec(compile(found[0], str(where), "exec"), ns)
    return ns


def _check_pendulum_estimate(ns):
    est = ns["est"]
    assert est.status == "ok"
    assert est.count == 5181 and abs(est.level - 9.55) < 0.01  # the numbers the examples show
    np.testing.assert_allclose(ns["K"], [[7.260, 2.554]], atol=1e-3)


def test_readme_example_runs():
    _check_pendulum_estimate(_run(README, 'rc.get_system("pendulum_a")'))


def test_getting_started_example_runs():
    ns = _run(DOCS / "getting_started.md", "reference_roa(")
    _check_pendulum_estimate(ns)
    assert np.isfinite(ns["J"]) and ns["J"] > 0
    assert len(ns["many"]) == 2 and ns["many"][0].count == ns["est"].count


def test_plugin_example_passes_conformance():
    import roacompare as rc
    from roacompare.testing import check_estimator

    ns = _run(DOCS / "plugins.md", "class BallEstimator")
    est = ns["BallEstimator"]()
    with pytest.warns(UserWarning, match="not importable"):  # exec'd: another process cannot import it
        check_estimator(est)
    assert est.get_params() == {"certifier": "grid"}
    assert np.isfinite(est.estimate(rc.get_system("van_der_pol"), [[0.0, 0.0]]).level)


def test_own_system_example_runs(monkeypatch):
    import roacompare as rc
    from roacompare import registry

    monkeypatch.setattr(registry, "_SYSTEMS", registry._SYSTEMS.copy())
    ns = _run(DOCS / "user_guide" / "systems.md", 'rc.ControlSystem("my_pendulum"')
    plant = ns["plant"]
    assert ns["r"].count >= ns["r"].count_lqr > 0

    # the registered factory builds the example's system: name, parameters, dynamics
    assert "my_pendulum" in rc.available_systems()
    x, u = np.array([[0.3, -0.2]]), np.array([[0.5]])
    for g, built in ((4.0, rc.get_system("my_pendulum")), (5.0, rc.get_system("my_pendulum", g=5.0))):
        assert built.name == plant.name == "my_pendulum"
        assert dict(built.params) == {"g": g}
        expected = [[-0.2, g * np.sin(0.3) + 0.2 + 0.5]]
        np.testing.assert_allclose(built.f(x, u), expected, rtol=1e-12)
    np.testing.assert_allclose(plant.f(x, u), rc.get_system("my_pendulum").f(x, u), rtol=0)
    np.testing.assert_array_equal(rc.get_system("my_pendulum").domain, plant.domain)
    np.testing.assert_array_equal(rc.get_system("my_pendulum").u_max, plant.u_max)


def test_results_from_python_example(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns = _run(DOCS / "user_guide" / "reports.md", "rc.run_experiment(")
    assert list(ns["res"]["table1_quadratic"]["policy"]) == ["K_max", "K_O"]
    assert set(ns["again"]) == set(ns["res"])
    assert (tmp_path / "results-py" / "report.md").exists()


def test_examples_use_the_current_names():
    """The deprecated aliases stay one version; the README and the docs show the new names."""
    old = re.compile(r"\brc\.(benchmarks?|certify|pso)\(")
    pages = [README, *sorted(p for p in DOCS.rglob("*.md") if "_build" not in p.parts)]
    stale = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p in pages for m in old.finditer(p.read_text())]
    assert not stale, stale
