"""Relief displacement: the lean of a point with its height, and which walls an off-nadir satellite sees."""

import math

import numpy as np
import pytest

from sequences.synthetic.relief import SatelliteView, draw_satellite_view, visible_walls

SQUARE_CCW = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def test_a_point_leans_by_its_height_times_the_tangent_of_the_off_nadir_angle():
    view = SatelliteView(20.0, math.radians(90.0))  # leaning north
    moved = view.shift(np.array([[3.0, 4.0]]), 12.0)
    assert moved[0] == pytest.approx([3.0, 4.0 + 12.0 * math.tan(math.radians(20.0))], abs=1e-9)
    assert np.array_equal(SatelliteView.nadir().shift(SQUARE_CCW, 30.0), SQUARE_CCW)


def test_only_the_walls_facing_the_satellite_show_between_footprint_and_roof():
    view = SatelliteView(45.0, 0.0)  # satellite to the west: tops lean east by their height
    walls = visible_walls(SQUARE_CCW, view, 0.0, 8.0)
    assert len(walls) == 1
    quad, normal = walls[0]
    assert normal == pytest.approx([-1.0, 0.0])  # the west wall
    assert quad == pytest.approx(np.array([[0.0, 10.0], [0.0, 0.0], [8.0, 0.0], [8.0, 10.0]]))
    diagonal = SatelliteView(30.0, math.radians(225.0))  # leaning south-west: the north and east walls show
    normals = sorted(tuple(np.round(n, 6)) for _, n in visible_walls(SQUARE_CCW, diagonal, 0.0, 5.0))
    assert normals == [(0.0, 1.0), (1.0, 0.0)]
    assert visible_walls(SQUARE_CCW, SatelliteView.nadir(), 0.0, 8.0) == []


def test_a_towns_view_is_seeded_and_within_the_range():
    views = [draw_satellite_view(np.random.default_rng(s)) for s in range(50)]
    assert all(3.0 <= v.off_nadir_deg <= 25.0 for v in views)
    assert draw_satellite_view(np.random.default_rng(7)) == draw_satellite_view(np.random.default_rng(7))
