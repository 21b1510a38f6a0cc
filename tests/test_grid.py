import numpy as np
import pytest

import roacompare as rc


def test_grid_layout():
    s = rc.get_system("pendulum_a")
    g = rc.StateGrid(s, 5)
    assert g.shape == (5, 5) and g.n_points == 25 and g.points.shape == (25, 2)
    assert np.allclose(g.spacing, [0.5, 0.5])
    assert np.allclose(g.points[1], [-1.0, -0.5])  # last axis fastest
    assert g.boundary.sum() == 25 - 9
    assert np.allclose(g.points[g.origin_index], 0.0)
    assert g.cell_radius == pytest.approx(0.5 * np.hypot(0.5, 0.5))


def test_default_and_per_axis_resolution():
    s = rc.get_system("aircraft_pitch")
    assert rc.StateGrid(s).shape == (41, 41, 41)
    g = rc.StateGrid(s, (3, 5, 7))
    assert g.shape == (3, 5, 7) and g.points.shape == (105, 3)
    assert rc.StateGrid(rc.get_system("pendulum_a")).shape == (251, 251)


@pytest.mark.parametrize("bad", [1, 0, (5, 1), (5, 5, 5), 2.5, "ten"])
def test_bad_resolution(bad):
    with pytest.raises(ValueError, match="points"):
        rc.StateGrid(rc.get_system("pendulum_a"), bad)


def test_symmetric_means_point_n_minus_1_minus_i_is_minus_x_i():
    s = rc.get_system("pendulum_a")
    for n in (5, 6, 251):
        g = rc.StateGrid(s, n)
        assert g.symmetric and np.array_equal(g.points[::-1], -g.points)
    shifted = rc.ControlSystem("shifted", s.f, ([-1.0, -1.0], [1.0, 0.5]), [1.0])
    assert not rc.StateGrid(shifted, 5).symmetric
