import numpy as np
import pytest

from roacompare.pso import TRELEA_PARAMETER_SETS, particle_swarm


def sphere(X):
    return np.sum((X - 0.3) ** 2, axis=1)


def rosenbrock(X):
    return np.sum(100.0 * (X[:, 1:] - X[:, :-1] ** 2) ** 2 + (1 - X[:, :-1]) ** 2, axis=1)


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("variant", ["trelea", "classic"])
def test_sphere(d, variant):
    res = particle_swarm(
        sphere, -5 * np.ones(d), 5 * np.ones(d), particles=20, max_iter=2000, patience=100, variant=variant, seed=1
    )
    assert np.allclose(res.x, 0.3, atol=1e-5) and res.fitness < 1e-9


@pytest.mark.parametrize("d", [2, 3])
def test_rosenbrock(d):
    best = min(
        (
            particle_swarm(
                rosenbrock, -2 * np.ones(d), 2 * np.ones(d), particles=30, max_iter=5000, patience=300, seed=s
            )
            for s in range(3)
        ),
        key=lambda r: r.fitness,
    )
    assert np.allclose(best.x, 1.0, atol=2e-2), best.x
    assert best.fitness < 1e-3


def test_box_is_respected():
    # minimum outside the box: the answer is the nearest corner, no visit leaves the box
    lo, hi = np.array([1.0, -1.0]), np.array([2.0, 0.5])
    res = particle_swarm(
        lambda X: np.sum((X - np.array([-3.0, 3.0])) ** 2, axis=1),
        lo,
        hi,
        particles=10,
        max_iter=300,
        seed=0,
        record=True,
    )
    assert np.all(res.visited >= lo) and np.all(res.visited <= hi)
    assert np.allclose(res.x, [1.0, 0.5], atol=1e-6)


def test_determinism_and_parameter_draw():
    a = particle_swarm(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), particles=8, max_iter=50, seed=7, record=True)
    b = particle_swarm(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), particles=8, max_iter=50, seed=7, record=True)
    assert np.array_equal(a.visited, b.visited) and np.array_equal(a.history, b.history)
    c = particle_swarm(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), particles=8, max_iter=50, seed=8, record=True)
    assert not np.array_equal(a.visited, c.visited)
    drawn = {
        particle_swarm(sphere, -np.ones(2), np.ones(2), particles=2, max_iter=1, seed=s).parameters for s in range(20)
    }
    assert drawn == set(TRELEA_PARAMETER_SETS)


def test_stopping_and_counts():
    res = particle_swarm(
        lambda X: np.zeros(len(X)), -np.ones(2), np.ones(2), particles=5, max_iter=1000, patience=7, seed=0
    )
    assert res.stop_reason == "patience" and res.iterations == 7 and res.evaluations == 5 * 8
    assert len(res.history) == 8
    res = particle_swarm(sphere, -np.ones(2), np.ones(2), particles=5, max_iter=3, patience=100, seed=0)
    assert res.stop_reason == "max_iter" and res.iterations == 3


def test_infeasible_and_nan_fitness():
    def f(X):
        out = sphere(X)
        out[X[:, 0] < 0] = np.inf
        out[X[:, 1] < -0.9] = np.nan
        return out

    res = particle_swarm(f, -np.ones(2), np.ones(2), particles=10, max_iter=200, seed=3)
    assert res.x[0] >= 0 and np.isfinite(res.fitness)


def test_init_positions_guarantee():
    res = particle_swarm(
        rosenbrock, -2 * np.ones(2), 2 * np.ones(2), particles=4, max_iter=0, seed=0, init=[[1.0, 1.0]]
    )
    assert res.fitness == 0.0 and np.allclose(res.x, 1.0)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"particles": 0}, "particles"),
        ({"max_iter": -1}, "max_iter"),
        ({"patience": 0}, "patience"),
        ({"variant": "swarmy"}, "variant"),
        ({"parameters": (0.5,)}, "parameters"),
        ({"init": [[0.0, 0.0, 0.0]]}, "init"),
        # each of these used to run (a NaN swarm returned its initial best; seed None ran
        # unseeded, then failed building the result) or fail with a bare TypeError/OverflowError
        ({"parameters": (float("nan"), 1.6)}, "parameters .* must be finite"),
        ({"parameters": 0.7}, "parameters"),
        ({"particles": 3.0}, "particles must be an integer"),
        ({"particles": float("nan")}, "particles"),
        ({"max_iter": float("inf")}, "max_iter"),
        ({"seed": None}, "seed must be an integer"),
        ({"seed": -1}, "seed"),
        ({"variant": "classic", "parameters": (0.7, 1.5, float("inf"))}, "finite"),
    ],
)
def test_bad_arguments(kwargs, word):
    with pytest.raises(ValueError, match=word):
        particle_swarm(sphere, -np.ones(2), np.ones(2), **kwargs)


def test_bad_box_and_objective_shape():
    with pytest.raises(ValueError, match="box"):
        particle_swarm(sphere, [1.0, 0.0], [0.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        particle_swarm(lambda X: np.zeros(1), -np.ones(2), np.ones(2), particles=3)


def test_gbest_update_inside_the_particle_loop_as_algorithm_1():

    calls = []

    def sphere(X):
        calls.append(len(X))
        return np.sum((X - 0.3) ** 2, axis=1)

    a = particle_swarm(sphere, [-1, -1], [1, 1], particles=6, max_iter=30, patience=30, seed=3, gbest_update="particle")
    assert set(calls[1:]) == {1}  # one objective call per particle after the first evaluation
    b = particle_swarm(sphere, [-1, -1], [1, 1], particles=6, max_iter=30, patience=30, seed=3, gbest_update="particle")
    assert np.array_equal(a.x, b.x) and a.fitness == b.fitness
    c = particle_swarm(sphere, [-1, -1], [1, 1], particles=6, max_iter=30, patience=30, seed=3)
    assert not np.array_equal(a.history, c.history)  # a different order of updates
    assert a.fitness < 1e-2 and np.all(np.diff(a.history) <= 0)
    with pytest.raises(ValueError, match="gbest_update"):
        particle_swarm(sphere, [-1], [1], gbest_update="swarm")
