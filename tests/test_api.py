"""Meta-tests keeping the public API honest: documented, keyword-strict."""

import inspect
import pathlib

import numpy as np
import pytest

import roacompare as rc
from roacompare import plugin


@pytest.mark.parametrize("name", rc.__all__)
def test_public_objects_documented(name):
    obj = getattr(rc, name)
    if inspect.isclass(obj) or inspect.isfunction(obj):
        assert inspect.getdoc(obj), f"{name} has no docstring"


@pytest.mark.parametrize("name", rc.available_estimators(installed_only=True))
def test_estimator_hyperparameters_documented_and_strict(name):
    cls = rc.estimator_class(name)
    doc = inspect.getdoc(cls) or ""
    for p in cls.param_names():
        assert p in doc, f"{name}: hyperparameter {p!r} not documented in the class docstring"
    with pytest.raises(TypeError):
        cls(definitely_not_a_parameter=1)
    assert cls.__module__.startswith("roacompare.estimators") or cls.__module__.startswith("roacompare_")


def test_framework_does_not_import_estimators():
    import pathlib
    import re

    root = pathlib.Path(rc.__file__).parent
    for path in root.glob("*.py"):
        text = path.read_text()
        assert not re.search(r"^\s*(from|import)\s+(roacompare)?\.?estimators", text, re.M), (
            f"{path.name} imports the estimators package by path"
        )


def test_decoy_estimators_and_experiments_packages_in_the_working_directory(tmp_path):
    # Research code often has its own estimators/ and experiments/ packages: roacompare's
    # are roacompare.estimators and roacompare.experiments, so a user's cannot shadow them.
    import subprocess
    import sys

    for pkg in ("estimators", "experiments"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("raise ImportError('the user decoy was imported')\n")
    code = (
        "import roacompare as rc; names = rc.available_estimators(installed_only=True); "
        "assert {'quadratic', 'sampling', 'neural', 'sos', 'quadratic_sdp'} <= set(names), names; "
        "from roacompare.pipeline.specs import available_experiments; "
        "assert 'table1' in available_experiments(); print('ok')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]
    cli = [
        sys.executable,
        "-m",
        "roacompare.tables",
        "--experiment",
        "table1",
        "--profile",
        "smoke",
        "--quiet",
        "--estimator",
        "quadratic",
        "--out",
        str(tmp_path / "out"),
    ]
    proc = subprocess.run(cli, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "out" / "table1_quadratic.csv").exists()


def test_provenance_inside_another_git_repository(tmp_path):
    # roacompare installed into a venv that lives inside someone else's git repository:
    # the report must not record that repository's commit as roacompare's.
    import shutil
    import subprocess
    import sys

    other = tmp_path / "thesis"
    site = other / "venv" / "lib" / "site-packages"
    site.mkdir(parents=True)
    subprocess.run(["git", "init", "-q", str(other)], check=True)
    (other / "notes.txt").write_text("x")
    subprocess.run(
        ["git", "-C", str(other), "-c", "user.email=a@b", "-c", "user.name=a", "add", "notes.txt"], check=True
    )
    subprocess.run(
        ["git", "-C", str(other), "-c", "user.email=a@b", "-c", "user.name=a", "commit", "-qm", "x"], check=True
    )
    import roacompare

    shutil.copytree(
        pathlib.Path(roacompare.__file__).parent, site / "roacompare", ignore=shutil.ignore_patterns("__pycache__")
    )
    code = (
        "import roacompare.pipeline.provenance as r; p = r.code_provenance(); print(repr(p['git_commit']), p['source'])"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**__import__("os").environ, "PYTHONPATH": str(site)},
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["''", "installed"], proc.stdout
    # from this checkout it is the checkout's own commit
    from roacompare.pipeline.provenance import code_provenance

    mine = code_provenance()
    head = subprocess.run(
        ["git", "-C", str(pathlib.Path(roacompare.__file__).parents[1]), "rev-parse", "HEAD"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    assert mine["git_commit"].startswith(head) and mine["source"].startswith("checkout")


class _Contract(rc.RoaEstimator):
    """An estimator returning whatever ``_estimate`` is given to return (``what``)."""

    name = "contract"

    def __init__(self, *, what: str = "ok"):
        self.what = what

    def _estimate(self, system, loop, grid):
        if self.what == "none":
            return None
        if self.what == "fail":
            raise rc.EstimationError("solver gave up")
        if self.what == "other_grid":
            grid = rc.StateGrid(system, 11)
        return self.make_estimate(
            system, loop.K, grid, inside=np.ones(grid.n_points, bool), membership=lambda x: np.ones(len(x), bool)
        )


class _BatchOf(_Contract):
    def _estimate_batch(self, system, loops, grid):
        one = self._estimate(system, loops[0], grid)
        return {"none": None, "short": [one] * (len(loops) - 1), "tuple": (one,) * len(loops)}[self.what]


def _vdp_and_grid():
    s = rc.get_system("van_der_pol")
    return s, rc.StateGrid(s, 21), rc.lqr_gain(s)


def test_estimate_mask_must_match_the_grid():
    s, grid, K = _vdp_and_grid()
    est = _Contract()
    with pytest.raises(ValueError, match=r"inside has 5 entries but the grid \(21, 21\) has 441 points"):
        est.make_estimate(s, K, grid, inside=np.ones(5))
    with pytest.raises(ValueError, match=r"flat mask .* got shape \(21, 21\)"):
        est.make_estimate(s, K, grid, inside=np.ones((21, 21), bool))
    # the legitimate paths: a full mask, a failed estimate's empty one, dataclasses.replace
    ok = est.make_estimate(s, K, grid, inside=np.ones(441, bool))
    assert ok.n_points == 441 and ok.grid_shape == (21, 21)
    failed = _Contract(what="fail").estimate(s, K, grid)
    assert failed.status == rc.Status.FAILED and failed.count == 0 and failed.n_points == 441
    assert "solver gave up" in failed.message
    unstable = est.estimate(s, -10 * np.ones((1, 2)), grid)
    assert unstable.status == rc.Status.UNSTABLE and unstable.n_points == 441


def test_estimate_refuses_what_is_not_an_estimate_naming_the_class():
    s, grid, K = _vdp_and_grid()
    with pytest.raises(TypeError, match=r"_Contract\._estimate returned NoneType, not a RoaEstimate"):
        _Contract(what="none").estimate(s, K, grid)
    with pytest.raises(
        ValueError,
        match=r"_Contract\._estimate returned an estimate over 121 grid points for a "
        r"grid \(21, 21\) of 441 points",
    ):
        _Contract(what="other_grid").estimate(s, K, grid)
    with pytest.raises(TypeError, match=r"_BatchOf\._estimate_batch returned NoneType, not a list of 1"):
        _BatchOf(what="none").estimate(s, K, grid)
    with pytest.raises(TypeError, match=r"_BatchOf\._estimate_batch returned 1 estimates for 2 gains"):
        _BatchOf(what="short").estimate_batch(s, [K, 0.9 * K], grid)
    out = _BatchOf(what="tuple").estimate_batch(s, [K, 0.9 * K], grid)
    assert len(out) == 2 and all(e.count == 441 and e.wall_time > 0 for e in out)


def test_check_count_is_the_one_count_check():
    assert plugin.check_count("runs", np.int64(3)) == 3 and type(plugin.check_count("runs", np.int64(3))) is int
    assert plugin.check_count("seed", 0, 0) == 0
    for bad in (True, 3.0, "3", None, 0, -2):
        with pytest.raises(ValueError, match=rf"runs must be an integer >= 1, got {bad!r}"):
            plugin.check_count("runs", bad)
    # the estimators', the PSO's and the verified certifier's counts go through it
    for name, key in (
        ("quadratic", "verify_budget"),
        ("quadratic_sdp", "region_candidates"),
        ("sos", "iterations"),
        ("neural", "outer_iters"),
        ("sampling", "check_every"),
        ("sampling", "horizon"),
    ):
        with pytest.raises(ValueError, match=rf"{key} must be an integer >= \d+, got 2.0"):
            rc.get_estimator(name, **{key: 2.0})
    with pytest.raises(ValueError, match="patience must be an integer >= 1, got 2.5"):
        rc.particle_swarm(lambda X: X.sum(axis=1), np.zeros(2), np.ones(2), patience=2.5)


def test_objectives_are_the_papers_weights_and_synthesize_uses_them():
    # rc.OBJECTIVES is public: K_LQR weighs the cost only, K_max the ROA only, K_O both
    # (the paper's default (1, 1)). synthesize(objective=...) must search on exactly those
    # weights: the fitness of every visited gain is recomputed from its J and ROA count.
    assert set(rc.OBJECTIVES) == {"K_LQR", "K_max", "K_O"}
    assert rc.OBJECTIVES["K_LQR"] == (1.0, 0.0) and rc.OBJECTIVES["K_max"] == (0.0, 1.0)
    assert rc.OBJECTIVES["K_O"] == (1.0, 1.0)
    s = rc.get_system("pendulum_a")
    grid = rc.StateGrid(s, 15)
    kw = dict(grid=grid, particles=4, max_iter=3, patience=3, seed=0, record=True)
    lqr = rc.synthesize(s, "quadratic", objective="K_LQR", **kw)
    assert lqr.weights == (1.0, 0.0) and lqr.iterations == 0 and np.array_equal(lqr.K, rc.lqr_gain(s))
    assert lqr.fitness == pytest.approx(1.0)  # w1 J(K_LQR) / J(K_LQR)
    for name, (w1, w2) in (("K_max", (0.0, 1.0)), ("K_O", (1.0, 1.0))):
        res = rc.synthesize(s, "quadratic", objective=name, **kw)
        assert res.objective == name and res.weights == (w1, w2)
        v = res.visited
        ok = np.isfinite(v["fitness"])
        assert ok.sum() >= 4 and np.ptp(v["J"][ok]) > 0 and np.ptp(v["count"][ok]) > 0  # both terms vary
        expected = w1 * v["J"][ok] / res.J_lqr - w2 * v["count"][ok] / res.count_lqr
        np.testing.assert_allclose(v["fitness"][ok], expected, rtol=1e-12)
        assert res.fitness == pytest.approx(w1 * res.J / res.J_lqr - w2 * res.count / res.count_lqr, rel=1e-12)
    # no objective, no weights: K_O's
    assert rc.synthesize(s, "quadratic", **{**kw, "max_iter": 1}).weights == (1.0, 1.0)


def test_old_names_warn_and_still_work():
    # one version of deprecated aliases: each warns, naming its replacement, and gives
    # what the new name gives
    import roacompare.certify
    import roacompare.pso

    s = rc.get_system("pendulum_a")
    with pytest.warns(DeprecationWarning, match="get_system"):
        assert rc.benchmark("pendulum_a").name == s.name
    with pytest.warns(DeprecationWarning, match="available_systems"):
        assert rc.benchmarks() == rc.available_systems()
    for name in ("ModeHandoff", "check_count", "quadratic_form", "as_gain", "rk4_held", "rk4_step"):
        with pytest.warns(DeprecationWarning, match=f"roacompare.plugin.{name}"):
            assert getattr(rc, name) is getattr(plugin, name)
    # the modules are modules again, and the old calls of them still run
    assert isinstance(roacompare.certify, type(np)) and isinstance(roacompare.pso, type(np))
    grid = rc.StateGrid(s, 11)
    V = plugin.quadratic_form(rc.cost_matrix(s, rc.lqr_gain(s)))
    Xn = plugin.rk4_step(s, grid.points, rc.lqr_gain(s))
    with pytest.warns(DeprecationWarning, match="certify_values"):
        old = rc.certify(V(grid.points), V(Xn), grid)
    assert old.level == rc.certify_values(V(grid.points), V(Xn), grid).level
    with pytest.warns(DeprecationWarning, match="particle_swarm"):
        a = rc.pso(lambda X: (X**2).sum(axis=1), -np.ones(2), np.ones(2), particles=4, max_iter=3, seed=0)
    b = rc.particle_swarm(lambda X: (X**2).sum(axis=1), -np.ones(2), np.ones(2), particles=4, max_iter=3, seed=0)
    assert np.array_equal(a.x, b.x)
