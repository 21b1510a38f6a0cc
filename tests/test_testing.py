"""The conformance suite must catch broken estimators (a suite that cannot fail is no suite)."""

import numpy as np
import pytest

import roacompare as rc
from roacompare import testing
from roacompare.reference import reference_roa


class _Base(rc.RoaEstimator):
    name = "broken"
    certified = True

    def __init__(self, *, scale: float = 1.0):
        self.scale = scale


class Everything(_Base):
    """Claims the whole box is certified."""

    def _estimate(self, system, loop, grid):
        V = lambda x: np.sum(np.asarray(x) ** 2, axis=-1)
        return self.make_estimate(system, loop.K, grid, inside=np.ones(grid.n_points, bool), level=1e9, lyapunov=V)


class Random(_Base):
    """Not deterministic."""

    certified = False

    def _estimate(self, system, loop, grid):
        inside = np.random.random(grid.n_points) < 0.5
        inside[grid.origin_index] = True
        return self.make_estimate(system, loop.K, grid, inside=inside, membership=lambda x: np.ones(len(x), bool))


class HashSeeded(_Base):
    """Seeded from hash(system name): the same in one process, another set in the next
    (str hashes follow PYTHONHASHSEED)."""

    certified = False

    def _estimate(self, system, loop, grid):
        rng = np.random.default_rng(hash(system.name) % 2**32)
        inside = rng.random(grid.n_points) < 0.5
        inside[grid.origin_index] = True
        return self.make_estimate(system, loop.K, grid, inside=inside, membership=lambda x: np.ones(len(x), bool))


class RenamesParams(_Base):
    def __init__(self, *, scale: float = 1.0):
        self.scale = scale * 2  # does not store unchanged

    def _estimate(self, system, loop, grid):
        return self.make_estimate(system, loop.K, grid, inside=np.zeros(grid.n_points, bool))


@pytest.mark.parametrize(
    "estimator, check",
    [
        (Everything(), testing.check_known_roa),
        (Everything(), testing.check_certified_sound),
        (Everything(), testing.check_subset_of_reference),
        (Random(), testing.check_deterministic),
        (Random(), testing.check_contains_matches_grid),
        (RenamesParams(), testing.check_params),
        (RenamesParams(), testing.check_origin_inside),
    ],
)
def test_checks_catch_broken_estimators(estimator, check):
    with pytest.raises(AssertionError):
        check(estimator)


def test_determinism_across_processes_is_its_own_check():
    testing.check_deterministic(HashSeeded())  # one process cannot see it
    with pytest.raises(AssertionError, match="another process .another PYTHONHASHSEED.: different sets"):
        testing.check_deterministic_across_processes(HashSeeded())
    testing.check_deterministic_across_processes(rc.get_estimator("quadratic"))


def test_a_class_another_process_cannot_import_is_not_checked_with_a_warning():
    class Local(HashSeeded):
        pass

    with pytest.warns(UserWarning, match="not importable by its module path"):
        testing.check_deterministic_across_processes(Local())
    with pytest.warns(UserWarning, match="across processes was not checked"):  # a lambda does not pickle
        testing.check_deterministic_across_processes(HashSeeded(scale=lambda: 1.0))


def test_checks_chosen_by_capabilities():
    names = {c.__name__ for c in testing.checks_for(rc.get_estimator("sampling"))}
    assert "check_certified_sound" not in names and "check_deterministic" in names
    names = {c.__name__ for c in testing.checks_for(rc.get_estimator("quadratic"))}
    assert "check_certified_sound" in names


def test_parametrize_ids():
    mark = testing.parametrize_with_checks([rc.get_estimator("quadratic")])
    ids = mark.kwargs["ids"]
    assert "quadratic-check_known_roa" in ids and len(ids) == len(set(ids))


def test_check_estimator_passes_builtin():
    testing.check_estimator(rc.get_estimator("quadratic"))


class Mirrored(rc.estimator_class("quadratic")):
    """quadratic with its certified mask mirrored, ``inside | inside[::-1]``: right on a
    symmetric grid with odd dynamics, wrong anywhere else."""

    def _estimate(self, system, loop, grid):
        est = super()._estimate(system, loop, grid)
        return self.make_estimate(
            system,
            loop.K,
            grid,
            inside=est.inside | est.inside[::-1],
            level=est.level,
            lyapunov=est.lyapunov,
            diagnostics=est.diagnostics,
        )


def test_mirrored_mask_on_an_asymmetric_domain_fails_the_kit():
    # every kit system but skewed is symmetric and odd: the mirror changes nothing there
    bad = Mirrored()
    testing.check_certified_sound(bad)
    with pytest.raises(
        AssertionError,
        match=r"skewed: \d+ certified grid points are outside the simulated "
        r"reference ROA",
    ):
        testing.check_subset_of_reference(bad)
    with pytest.raises(AssertionError, match=r"skewed: states with x >= 1, outside its ROA"):
        testing.check_known_roa(bad)
    with pytest.raises(AssertionError):
        testing.check_estimator(bad)


def test_skewed_system_has_its_closed_form_roa():
    s = testing.skewed_system()
    grid = rc.StateGrid(s, 61)
    assert not grid.symmetric
    x = grid.points[:, 0]
    ref = reference_roa(s, np.zeros((1, 1)), grid)
    assert np.array_equal(ref.inside, x < 1.0 - 1e-9) and np.array_equal(ref.outside, x > 1.0 + 1e-9)
