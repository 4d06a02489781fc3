"""Tests of the lidar: flat-ground geometry, format, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.labels import Label
from sequences.synthetic.lidar import cast_lidar
from sequences.synthetic.rasters import town_grid
from sequences.synthetic.town import TownConfig, flat_town, generate_town

SMALL = TownConfig(
    size_m=200.0,
    ground_metres_per_pixel=0.1,
    block_length_range_m=(45.0, 70.0),
    block_width_range_m=(40.0, 60.0),
    drive_margin_m=10.0,
    moving_car_count=3,
)


def _pose(x: float, y: float, yaw: float, z: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, z]
    return T


def test_flat_ground_returns_lie_at_minus_lidar_height():
    grid = town_grid(400.0, 0.5)
    town = flat_town(np.full(grid.size_hw + (3,), 100, np.uint8), np.full(grid.size_hw, int(Label.ROAD), np.uint8), 0.5)
    h = 1.73
    n_beams, n_az = 32, 360
    pts = cast_lidar(town, _pose(5.0, -3.0, 0.7, h), 0.0, n_beams, n_az, np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    np.testing.assert_allclose(pts[:, 2], -h, atol=4 * 0.02)
    el = np.linspace(2.0, -24.8, n_beams)
    hitting = (el < 0) & (h / np.tan(np.radians(-np.minimum(el, -1e-9))) <= 120.0)
    assert pts.shape[0] == int(hitting.sum()) * n_az
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.max() <= 120.0 + 0.1
    assert ((pts[:, 3] >= 0) & (pts[:, 3] <= 1)).all()
    # the nearest ring is at h / tan(24.8 deg)
    assert np.hypot(pts[:, 0], pts[:, 1]).min() == pytest.approx(h / math.tan(math.radians(24.8)), abs=0.1)


def test_town_scan_is_deterministic_and_sees_structures():
    town = generate_town(3, SMALL)
    lane = town.road_graph.lanes[0].centreline_xy
    T = _pose(float(lane[0, 0]), float(lane[0, 1]), 0.3, 1.73)
    a = cast_lidar(town, T, 1.0, 16, 256, np.random.default_rng(5))
    b = cast_lidar(town, T, 1.0, 16, 256, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert (a[:, 2] > 0.5).sum() > 50  # facades, trees, cars above the sensor's ground level
    near_ground = np.abs(a[:, 2] + 1.73) < 0.1
    assert near_ground.mean() > 0.3
