"""Meta-tests keeping the public API honest: documented, keyword-strict."""

import inspect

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
