"""Meta-tests keeping the public API honest: documented, keyword-strict."""

import inspect
import pathlib

import pytest

import roacompare as rc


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
        assert not re.search(r"^\s*(from|import)\s+(roacompare)?\.?estimators", text, re.M), \
            f"{path.name} imports the estimators package by path"


def test_decoy_estimators_and_experiments_packages_in_the_working_directory(tmp_path):
    # Research code often has its own estimators/ and experiments/ packages: roacompare's
    # are roacompare.estimators and roacompare.experiments, so a user's cannot shadow them.
    import subprocess
    import sys

    for pkg in ("estimators", "experiments"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("raise ImportError('the user decoy was imported')\n")
    code = ("import roacompare as rc; names = rc.available_estimators(installed_only=True); "
            "assert {'quadratic', 'sampling', 'neural', 'sos', 'quadratic_sdp'} <= set(names), names; "
            "from roacompare.runner import available_experiments; "
            "assert 'table1' in available_experiments(); print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]
    cli = [sys.executable, "-m", "roacompare.tables", "--experiment", "table1", "--profile", "smoke", "--quiet",
           "--estimator", "quadratic", "--out", str(tmp_path / "out")]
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
    subprocess.run(["git", "-C", str(other), "-c", "user.email=a@b", "-c", "user.name=a", "add", "notes.txt"],
                   check=True)
    subprocess.run(["git", "-C", str(other), "-c", "user.email=a@b", "-c", "user.name=a", "commit", "-qm", "x"],
                   check=True)
    import roacompare

    shutil.copytree(pathlib.Path(roacompare.__file__).parent, site / "roacompare",
                    ignore=shutil.ignore_patterns("__pycache__"))
    code = "import roacompare.report as r; p = r.code_provenance(); print(repr(p['git_commit']), p['source'])"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                          env={**__import__("os").environ, "PYTHONPATH": str(site)}, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["''", "installed"], proc.stdout
    # from this checkout it is the checkout's own commit
    from roacompare.report import code_provenance

    mine = code_provenance()
    head = subprocess.run(["git", "-C", str(pathlib.Path(roacompare.__file__).parents[1]), "rev-parse", "HEAD"],
                          capture_output=True, text=True).stdout.strip()
    assert mine["git_commit"].startswith(head) and mine["source"].startswith("checkout")
