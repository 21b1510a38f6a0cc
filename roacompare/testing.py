"""Conformance suite for ROA estimators (the built-ins and any plug-in).

Use it from a plug-in's tests::

    from roacompare.testing import parametrize_with_checks

    @parametrize_with_checks([MyEstimator(), MyEstimator(option=2)])
    def test_conformance(estimator, check):
        check(estimator)

or call :func:`check_estimator` for one run of every applicable check. Checks are chosen
by the estimator's declared capabilities (``certified``, ``stochastic``), and run on
reference systems with known answers:

``cubic``
    x' = -x + x^3 + u on [-1.5, 1.5]; with K = 0 the ROA is exactly (-1, 1) (x = +-1
    are equilibria, and RK4 preserves them).
``skewed``
    x' = -x + x^2 + u on the asymmetric domain [-0.4, 1.6]; with K = 0 the ROA in the
    domain is exactly [-0.4, 1) (x = 1 is an equilibrium). Neither the dynamics are odd
    nor the grid symmetric, so an estimator that assumes either (mirrors its mask,
    ``inside[::-1]``) claims states beyond x = 1 that the reference finds outside.
``van_der_pol``
    the reversed-time oscillator; with K = 0 the ROA is the inside of the limit cycle.
"""

from __future__ import annotations

import importlib
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Callable, Iterable

import numpy as np

from .compare import audit, sample_inside
from .estimator import RoaEstimate, RoaEstimator, Status
from .grid import StateGrid
from .lqr import lqr_gain
from .reference import reference_roa
from .registry import get_system, missing_modules
from .systems import ControlSystem

__all__ = [
    "check_estimator",
    "parametrize_with_checks",
    "checks_for",
    "cubic_system",
    "skewed_system",
    "assert_sound",
    "sample_inside",
]


def _cubic_rhs(x, u):
    return -x + x**3 + u


def cubic_system() -> ControlSystem:
    """x' = -x + x^3 + u on [-1.5, 1.5], ``|u| <= 1``: with K = 0 the ROA is (-1, 1)."""
    return ControlSystem(
        "cubic",
        _cubic_rhs,
        ([-1.5], [1.5]),
        [1.0],
        gain_range=([[-1.0]], [[1.0]]),
        state_names=("x",),
        input_names=("u",),
        points_per_dim=61,
        hints={"horizon": 2000, "converge_radius": 0.01},
        polynomial=True,
        description="Scalar reference system with the closed-form ROA (-1, 1) at K = 0.",
    )


def _skewed_rhs(x, u):
    return -x + x**2 + u


def skewed_system() -> ControlSystem:
    """x' = -x + x^2 + u on the asymmetric domain [-0.4, 1.6], ``|u| <= 1``: with K = 0 the
    ROA in the domain is [-0.4, 1) (x = 1 is an unstable equilibrium, states beyond it
    leave the domain)."""
    return ControlSystem(
        "skewed",
        _skewed_rhs,
        ([-0.4], [1.6]),
        [1.0],
        gain_range=([[-1.0]], [[1.0]]),
        state_names=("x",),
        input_names=("u",),
        points_per_dim=61,
        hints={"horizon": 2000, "converge_radius": 0.01},
        polynomial=True,
        description="Scalar reference system, neither odd nor on a symmetric domain, with the "
        "closed-form ROA [-0.4, 1) at K = 0.",
    )


def _vdp():
    return get_system("van_der_pol")


def _vdp_grid(system):
    return StateGrid(system, 41)


def assert_sound(
    estimate: RoaEstimate,
    system: ControlSystem,
    *,
    n: int = 200,
    steps: int = 3000,
    tol: float = 0.02,
    seed: int = 0,
    substeps: int = 1,
    invariant: bool = False,
) -> None:
    """Simulate states sampled inside ``estimate`` (not grid points) for ``steps`` steps:
    every trajectory must stay in the domain and end within ``tol`` (domain-scaled) of
    the origin, i.e. the states belong to the ROA (:func:`roacompare.compare.audit`).
    With ``invariant``, a certified set must also never be left (the stronger claim of a
    Lyapunov certificate, which the grid-mode certifier makes only on grid points).

    Raises
    ------
    AssertionError
        Naming an offending initial state.
    """
    res = audit(estimate, system, n=n, steps=steps, substeps=substeps, tol=tol, seed=seed)
    bad = res["n_left_domain"] + res["n_not_converged"] + (res["n_left_set"] if invariant else 0)
    if bad:
        raise AssertionError(
            f"{estimate.estimator} on {system.name}: of {res['n_sampled']} states inside the estimate, "
            f"{res['n_left_domain']} leave the domain, {res['n_not_converged']} do not converge within {steps} "
            f"steps and {res['n_left_set']} leave the certified set (e.g. x0 = "
            f"{res['worst_state'] or res['worst_unconverged']})"
        )


def _fresh(estimator: RoaEstimator) -> RoaEstimator:
    return type(estimator)(**estimator.get_params())


# ----------------------------------------------------------------------------- checks
def check_capabilities(estimator: RoaEstimator) -> None:
    """Capabilities are declared as class constants of the right types."""
    cls = type(estimator)
    assert isinstance(cls.name, str) and cls.name, "estimator class must declare a non-empty `name`"
    for attr in ("certified", "requires_polynomial", "supports_batch", "supports_device", "stochastic"):
        assert isinstance(getattr(cls, attr), bool), f"capability {attr} must be a bool class constant"
    assert isinstance(cls.required_modules, tuple)
    assert isinstance(cls.certifier_modes, tuple)
    if cls.certifier_modes:
        assert "certifier" in cls.param_names(), "certifier_modes needs a `certifier` hyperparameter"
    assert not missing_modules(cls), f"required modules missing: {missing_modules(cls)}"
    if cls.stochastic:
        assert "seed" in cls.param_names(), "a stochastic estimator must take a `seed`"
    if cls.supports_device:
        assert "device" in cls.param_names(), "supports_device needs a `device` hyperparameter"


def check_params(estimator: RoaEstimator) -> None:
    """get_params reads back every keyword-only hyperparameter; unknown ones are rejected."""
    params = estimator.get_params()
    assert list(params) == type(estimator).param_names()
    clone = _fresh(estimator)
    assert clone.get_params() == params, "constructor must store hyperparameters unchanged"
    try:
        type(estimator)(**params, not_a_parameter=1)
    except TypeError:
        pass
    else:
        raise AssertionError("an unknown hyperparameter must raise TypeError")


def check_origin_inside(estimator: RoaEstimator) -> None:
    """At K_LQR the origin is inside the estimate (grid point and contains())."""
    for system, grid in ((cubic_system(), None), (_vdp(), None)):
        grid = StateGrid(system, 41 if system.n_states > 1 else 61)
        est = estimator.estimate(system, lqr_gain(system), grid)
        assert est.ok, f"{system.name}: status {est.status} ({est.message})"
        o = grid.origin_index
        assert est.inside[o], f"{system.name}: origin not inside"
        assert est.contains(np.zeros(system.n_states))[0], f"{system.name}: contains(0) is False"


def check_known_roa(estimator: RoaEstimator) -> None:
    """On the cubic system at K = 0 (ROA (-1, 1)): a certified estimate lies in (-1, 1) and
    is not trivial; an uncertified one matches (-1, 1) up to the grid spacing."""
    system = cubic_system()
    grid = StateGrid(system, 61)
    est = estimator.estimate(system, np.zeros((1, 1)), grid)
    assert est.ok, f"status {est.status} ({est.message})"
    x = grid.points[:, 0]
    h = grid.spacing[0]
    inside = est.inside
    assert not inside[np.abs(x) >= 1.0].any(), (
        f"states with |x| >= 1 marked inside: {x[inside & (np.abs(x) >= 1)].tolist()}"
    )
    if estimator.certified:
        assert inside[np.abs(x) <= 0.5 + 1e-9].all(), (
            "a certified estimate must cover at least |x| <= 0.5 of the ROA (-1, 1)"
        )
    else:
        assert inside[np.abs(x) < 1.0 - 2 * h].all(), "uncertified estimate misses states of (-1, 1)"
    off = np.array([[-1.2], [-0.999], [0.999], [1.05], [0.3]])
    got = est.contains(off)
    assert not got[0] and not got[3], "contains() accepts states outside the ROA"
    # the same on an asymmetric domain with non-odd dynamics (ROA [-0.4, 1))
    system = skewed_system()
    grid = StateGrid(system, 61)
    est = estimator.estimate(system, np.zeros((1, 1)), grid)
    assert est.ok, f"{system.name}: status {est.status} ({est.message})"
    x = grid.points[:, 0]
    assert not est.inside[x >= 1.0].any(), (
        f"{system.name}: states with x >= 1, outside its ROA [-0.4, 1), marked inside: "
        f"{x[est.inside & (x >= 1.0)].tolist()} (a mask mirrored as if the grid were symmetric?)"
    )
    assert not est.contains(np.array([[1.05], [1.5]])).any(), (
        f"{system.name}: contains() accepts states outside the ROA [-0.4, 1)"
    )


def check_certified_sound(estimator: RoaEstimator) -> None:
    """States sampled inside a certified estimate (not grid points) converge in simulation."""
    system = _vdp()
    est = estimator.estimate(system, np.zeros((1, 2)), _vdp_grid(system))
    # an inaccurate solve is still a certified estimate (Status.INACCURATE): audit it too
    assert est.ok and est.certified, f"status {est.status}: {est.message}"
    assert est.count > 1, "certified set on van_der_pol at K = 0 is trivial"
    assert_sound(est, system, n=150, steps=3000)


def check_subset_of_reference(estimator: RoaEstimator) -> None:
    """A certified estimate contains no grid point that the simulated reference ROA
    (:func:`roacompare.reference.reference_roa`) finds outside: on van_der_pol at K_LQR
    and on the asymmetric, non-odd ``skewed`` system at K = 0."""
    vdp, skewed = _vdp(), skewed_system()
    for system, grid, K in ((vdp, _vdp_grid(vdp), lqr_gain(vdp)), (skewed, StateGrid(skewed, 61), np.zeros((1, 1)))):
        est = estimator.estimate(system, K, grid)
        ref = reference_roa(system, K, grid)
        extra = est.inside & ref.outside
        assert not extra.any(), (
            f"{system.name}: {int(extra.sum())} certified grid points are outside the simulated reference "
            f"ROA, e.g. {grid.points[np.flatnonzero(extra)[0]].tolist()}"
        )


def check_deterministic(estimator: RoaEstimator) -> None:
    """Two instances with the same hyperparameters (same seed) give the same estimate."""
    (a, level_a), (b, level_b) = _probe(_fresh(estimator)), _probe(_fresh(estimator))
    assert np.array_equal(a, b), "same hyperparameters, different sets"
    assert (level_a is None and level_b is None) or level_a == level_b


def _probe(estimator: RoaEstimator) -> tuple[np.ndarray, float | None]:
    """What the determinism checks compare: the set and level of van_der_pol at K_LQR."""
    system = _vdp()
    e = estimator.estimate(system, lqr_gain(system), _vdp_grid(system))
    return np.asarray(e.inside), e.level


#: The other process of :func:`check_deterministic_across_processes`: the class by its
#: module path, built from the pickled hyperparameters, its probe pickled to a file.
_CHILD = """
import pickle, sys
from roacompare.testing import _by_path, _probe
with open(sys.argv[1], "rb") as f:
    module, qualname, params = pickle.load(f)
with open(sys.argv[2], "wb") as f:
    pickle.dump(_probe(_by_path(module, qualname)(**params)), f)
"""


def _by_path(module: str, qualname: str):
    """The object at ``module``.``qualname`` (None where there is none)."""
    try:
        obj = importlib.import_module(module)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError):
        return None
    return obj


def check_deterministic_across_processes(estimator: RoaEstimator) -> None:
    """Another Python process gives the same estimate as this one. A resumed run (a later
    command), Dask workers and worker processes started by spawn (macOS, Windows) each have
    another ``PYTHONHASHSEED``: an estimator seeded from ``hash(name)`` or iterating a set
    of strings passes :func:`check_deterministic` and differs between them (forked workers
    inherit the parent's seed and would not show it). The other process imports the class
    by its module path;
    a class it cannot import (defined in ``__main__``, a function or an ``exec``) or
    hyperparameters that do not pickle are not checked, with a warning."""
    cls = type(estimator)
    try:
        if cls.__module__ == "__main__" or _by_path(cls.__module__, cls.__qualname__) is not cls:
            raise ValueError(f"{cls.__qualname__} is not importable by its module path")
        payload = pickle.dumps((cls.__module__, cls.__qualname__, estimator.get_params()))
    except (ValueError, pickle.PicklingError, TypeError, AttributeError) as exc:
        warnings.warn(f"{exc}: the determinism of {cls.__qualname__} across processes was not checked", stacklevel=2)
        return
    mine = _probe(_fresh(estimator))
    env = dict(
        os.environ,
        PYTHONHASHSEED="2" if os.environ.get("PYTHONHASHSEED") == "1" else "1",
        PYTHONPATH=os.pathsep.join(p for p in sys.path if p),
    )
    with tempfile.TemporaryDirectory() as tmp:
        args, result = os.path.join(tmp, "args.pkl"), os.path.join(tmp, "result.pkl")
        with open(args, "wb") as f:
            f.write(payload)
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _CHILD, args, result], env=env, capture_output=True, text=True, timeout=900
            )
        except subprocess.TimeoutExpired:
            raise AssertionError("the estimate in another process took more than 900 s") from None
        if proc.returncode != 0 and f"No module named {cls.__module__.split('.')[0]!r}" in proc.stderr:
            warnings.warn(
                f"{cls.__module__} is not importable in another process: the determinism of "
                f"{cls.__qualname__} across processes was not checked",
                stacklevel=2,
            )
            return
        assert proc.returncode == 0, f"the estimate failed in another process:\n{proc.stderr[-2000:]}"
        with open(result, "rb") as f:
            inside, level = pickle.load(f)
    assert np.array_equal(inside, mine[0]), (
        f"same hyperparameters, another process (another PYTHONHASHSEED): different sets "
        f"({int(np.sum(inside))} against {int(np.sum(mine[0]))} grid points)"
    )
    assert (level is None and mine[1] is None) or level == mine[1], (
        f"same hyperparameters, another process: level {level} against {mine[1]}"
    )


def check_record(estimator: RoaEstimator) -> None:
    """to_record() is flat (scalars only), complete, and JSON-decodable where it is JSON."""
    system = _vdp()
    est = estimator.estimate(system, lqr_gain(system), _vdp_grid(system))
    rec = est.to_record()
    for key in (
        "estimator",
        "system",
        "K",
        "status",
        "certified",
        "count",
        "fraction",
        "n_points",
        "level",
        "params",
        "wall_time",
        "message",
    ):
        assert key in rec, f"record lacks {key!r}"
    for k, v in rec.items():
        assert isinstance(v, (str, bool, int, float)), f"record field {k!r} is not a scalar: {type(v)}"
    assert rec["estimator"] == estimator.name
    assert json.loads(rec["params"]) == json.loads(json.dumps(estimator.get_params(), default=str))
    assert np.allclose(json.loads(rec["K"]), est.K)
    assert rec["count"] == est.count and math.isclose(rec["fraction"], est.count / est.n_points)
    assert est.wall_time > 0.0, "wall_time must be measured"


def check_bad_gains(estimator: RoaEstimator) -> None:
    """Malformed gains raise ValueError naming the problem; nothing is estimated."""
    system = _vdp()
    grid = _vdp_grid(system)
    for bad, word in (
        ([1.0, 2.0, 3.0], "shape"),
        ([[np.nan, 1.0]], "non-finite"),
        ([[np.inf, 0.0]], "non-finite"),
        ("abc", ""),
    ):
        try:
            estimator.estimate(system, bad, grid)
        except ValueError as exc:
            assert word in str(exc), f"error for {bad!r} does not say {word!r}: {exc}"
        else:
            raise AssertionError(f"gain {bad!r} was accepted")


def check_unstable_gain(estimator: RoaEstimator) -> None:
    """A non-stabilizing gain gives status 'unstable' and an empty set, no exception."""
    system = cubic_system()
    grid = StateGrid(system, 61)
    est = estimator.estimate(system, [[-5.0]], grid)  # u = 5 x: x' = 4 x near 0
    assert est.status == Status.UNSTABLE and est.count == 0 and not est.certified
    assert not est.contains(np.zeros(1))[0]


def check_batch_matches_single(estimator: RoaEstimator) -> None:
    """estimate_batch gives the same sets as one estimate per gain, unstable ones included."""
    system = _vdp()
    grid = _vdp_grid(system)
    Ks = np.array([lqr_gain(system), [[0.0, 0.0]], [[-3.0, -3.0]], [[0.5, 1.0]]])
    batch = _fresh(estimator).estimate_batch(system, Ks, grid)
    assert len(batch) == len(Ks)
    for K, b in zip(Ks, batch):
        s = _fresh(estimator).estimate(system, K, grid)
        assert b.status == s.status, f"K={K.tolist()}: batch {b.status} vs single {s.status}"
        assert np.array_equal(b.inside, s.inside), f"K={K.tolist()}: batch and single sets differ"
        assert np.array_equal(b.K, K)


def check_contains_matches_grid(estimator: RoaEstimator) -> None:
    """contains() on the grid points reproduces the inside mask."""
    system = _vdp()
    grid = _vdp_grid(system)
    est = estimator.estimate(system, lqr_gain(system), grid)
    agree = est.contains(grid.points) == est.inside
    assert agree.mean() >= 0.999, f"contains() disagrees with inside on {int((~agree).sum())} grid points"


_ALL: list[tuple[Callable[[RoaEstimator], None], Callable[[type], bool]]] = [
    (check_capabilities, lambda c: True),
    (check_params, lambda c: True),
    (check_origin_inside, lambda c: True),
    (check_known_roa, lambda c: True),
    (check_certified_sound, lambda c: c.certified),
    (check_subset_of_reference, lambda c: c.certified),
    (check_deterministic, lambda c: True),
    (check_deterministic_across_processes, lambda c: True),
    (check_record, lambda c: True),
    (check_bad_gains, lambda c: True),
    (check_unstable_gain, lambda c: True),
    (check_batch_matches_single, lambda c: True),
    (check_contains_matches_grid, lambda c: True),
]


def checks_for(estimator: RoaEstimator) -> list[Callable[[RoaEstimator], None]]:
    """The checks that apply to ``estimator``, by its declared capabilities."""
    return [chk for chk, applies in _ALL if applies(type(estimator))]


def check_estimator(estimator: RoaEstimator) -> None:
    """Run every applicable check; raises AssertionError at the first failure."""
    for chk in checks_for(estimator):
        chk(estimator)


def parametrize_with_checks(estimators: Iterable[RoaEstimator]):
    """pytest decorator: one test case per (estimator, check), ids ``name-check``."""
    import pytest

    cases, ids = [], []
    for est in estimators:
        for chk in checks_for(est):
            cases.append((est, chk))
            ids.append(f"{est.name}-{chk.__name__}")
    return pytest.mark.parametrize("estimator, check", cases, ids=ids)
