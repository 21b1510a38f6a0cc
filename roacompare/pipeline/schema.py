"""The spec validation language: checkers of spec values, the keys every kind accepts,
and the per-benchmark values (given once, or per benchmark name with a 'default').

A checker takes a value and returns ``None`` or what was expected (a phrase for the
error message); kinds declare their schema as key -> checker.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from ..registry import get_system
from .errors import SpecError

__all__ = ["COMMON_SCHEMA", "per_key", "grid_points"]


def is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def is_num(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def list_of(pred, what, nonempty=True):
    def check(v):
        if not isinstance(v, list) or (nonempty and not v) or not all(pred(x) for x in v):
            return f"a {'non-empty ' if nonempty else ''}list of {what}"
        return None

    return check


def scalar(pred, what):
    return lambda v: None if pred(v) else what


def per_benchmark(check_value, what):
    def check(v):
        if isinstance(v, dict):
            if not v or not all(isinstance(k, str) for k in v) or any(check_value(x) is not None for x in v.values()):
                return f"{what}, or a table of benchmark name (or 'default') -> {what}"
            return None
        return check_value(v)

    return check


def sweep_value(v):
    if (
        not isinstance(v, dict)
        or set(v) != {"parameter", "values"}
        or not isinstance(v["parameter"], str)
        or not isinstance(v["values"], list)
        or not v["values"]
        or not all(is_num(x) for x in v["values"])
    ):
        return "a table {parameter = NAME, values = [numbers, ...]} with a non-empty list"
    return None


def estimator_params_table(v):
    if not isinstance(v, dict) or not all(isinstance(k, str) and isinstance(p, dict) for k, p in v.items()):
        return "a table of estimator name -> table of hyperparameters"
    return None


def weight_pair(x):
    return isinstance(x, list) and len(x) == 2 and all(is_num(y) and y >= 0 for y in x) and any(y > 0 for y in x)


STR = scalar(lambda v: isinstance(v, str) and v != "", "a non-empty string")


POS_INT = scalar(lambda v: is_int(v) and v >= 1, "an integer >= 1")


NONNEG_INT = scalar(lambda v: is_int(v) and v >= 0, "an integer >= 0")


STRS = list_of(lambda x: isinstance(x, str) and x, "strings")


INTS_GE2 = list_of(lambda x: is_int(x) and x >= 2, "integers >= 2")


PPD = per_benchmark(scalar(lambda v: is_int(v) and v >= 2, "an integer >= 2"), "an integer >= 2")


#: Keys every kind accepts. ``output``: the stem of the output file names (default: the
#: spec's name); ``run_by_default = false``: run only when named with ``--experiment``.
COMMON_SCHEMA: dict[str, Callable] = {
    "name": STR,
    "kind": STR,
    "description": STR,
    "benchmarks": STRS,
    "estimators": STRS,
    "estimator_params": estimator_params_table,
    "output": STR,
    "run_by_default": scalar(lambda v: isinstance(v, bool), "true or false"),
}


def per_key(value, key):
    """A spec value given once, or per benchmark / estimator name with a 'default'."""
    if isinstance(value, dict):
        if key in value:
            return value[key]
        if "default" in value:
            return value["default"]
        raise SpecError(f"no value for {key!r} and no 'default' in {value!r}")
    return value


def grid_points(value, name: str, n_states: int | None = None):
    """Points per axis of a grid key (``points_per_dim``, ``search_grid``, ``report_grid``;
    ``points``, a list, entry by entry) for benchmark ``name``. A value listed under the
    benchmark's own name is used as given; one given once for every benchmark or under
    'default' is a 2-state resolution, and a system with n states gets about as many grid
    points in all: ``v^(2/n)`` per axis, rounded to an odd number when v is odd (a
    symmetric domain keeps the origin on the grid), at least 3 (``--system`` with a
    4-state system asked the quick profile's 251 points per axis, 4e9 states, before).
    ``n_states``: the system's, where the caller has it (building the system to read it
    costs more than the rest; a loop over cells passes it)."""
    listed = isinstance(value, dict) and name in value
    v = per_key(value, name)
    n = get_system(name).n_states if n_states is None else n_states
    if listed or n == 2:
        return v

    def scale(p):
        x = float(p) ** (2.0 / n)
        q = 2 * int(round((x - 1.0) / 2.0)) + 1 if p % 2 else int(round(x))
        return max(3, q)

    return list(dict.fromkeys(scale(p) for p in v)) if isinstance(v, list) else scale(v)
