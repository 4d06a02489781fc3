"""Tests of the camera renderer: known-answer geometry, reprojection, depth and moving cars."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.camera_view import render_camera
from sequences.synthetic.labels import Label
from sequences.synthetic.rasters import town_grid
from sequences.synthetic.raycast import build_scene
from sequences.synthetic.town import TownConfig, flat_town, generate_town

SMALL = TownConfig(
    size_m=200.0,
    ground_metres_per_pixel=0.1,
    block_length_range_m=(45.0, 70.0),
    block_width_range_m=(40.0, 60.0),
    drive_margin_m=10.0,
    moving_car_count=6,
)
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: camera axes in body


def T_world_cam(x: float, y: float, yaw: float, height: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_BODY_CAM
    T[:3, 3] = [x, y, height]
    return T


def K_matrix(f: float, w: int, h: int) -> np.ndarray:
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def town():
    return generate_town(2, SMALL)


@pytest.mark.parametrize("distance_m", [6.0, 10.0, 18.0])
def test_stripe_on_flat_ground_lands_on_the_predicted_row(distance_m):
    mpp, size, h, f = 0.05, 100.0, 1.65, 500.0
    grid = town_grid(size, mpp)
    albedo = np.full(grid.size_hw + (3,), 30, np.uint8)
    x0 = -30.0
    cols, _ = grid.en_to_pixel(np.array([x0 + distance_m - 0.1, x0 + distance_m + 0.1]), np.zeros(2))
    albedo[:, int(math.ceil(cols[0])) : int(math.floor(cols[1])) + 1] = 250
    town = flat_town(albedo, np.full(grid.size_hw, int(Label.ROAD), np.uint8), mpp)
    W, H = 320, 360
    K = K_matrix(f, W, H)
    view = render_camera(town, T_world_cam(x0, 0.0, 0.0, h), K, W, H, 0.0, 1.0, np.random.default_rng(0))
    profile = view.rgb[:, W // 2 - 10 : W // 2 + 10].astype(np.float64).mean(axis=(1, 2))
    below = int(K[1, 2]) + 3  # search under the horizon
    row = below + int(np.argmax(profile[below:]))
    expected = K[1, 2] + f * h / distance_m
    assert abs(row - expected) <= 1.0
    assert (view.labels[: int(K[1, 2]) - 2] == Label.SKY).all()
    assert (view.labels[int(K[1, 2]) + 2 :] == Label.ROAD).all()


def _lane_pose(town, k: int = 0) -> tuple[float, float, float]:
    lane = town.road_graph.lanes[k]
    p = lane.centreline_xy
    d = p[1] - p[0]
    return float(p[0, 0]), float(p[0, 1]), math.atan2(d[1], d[0])


def test_points_reproject_to_their_pixels_and_depth_is_camera_z(town):
    W, H = 256, 64
    K = K_matrix(W / 2 / math.tan(math.radians(41.0)), W, H)
    x, y, yaw = _lane_pose(town)
    T = T_world_cam(x, y, yaw, 1.65)
    view = render_camera(town, T, K, W, H, 0.0, 1.0, np.random.default_rng(1))
    assert view.rgb.shape == (H, W, 3) and view.rgb.dtype == np.uint8
    assert view.labels.shape == (H, W) and view.depth_m.dtype == np.float32
    hit = np.isfinite(view.depth_m)
    assert (np.isnan(view.points_world[~hit]).all()) and (view.labels[~hit] == Label.SKY).all()
    ground = hit & (np.abs(view.points_world[..., 2]) < 1e-3)
    assert ground.sum() > 0.2 * W * H
    rows, cols = np.nonzero(hit)
    p = view.points_world[rows, cols].astype(np.float64)
    pc = (p - T[:3, 3]) @ T[:3, :3]
    uv = pc @ K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    g = ground[rows, cols]
    assert np.abs(u[g] - cols[g]).max() < 0.5 and np.abs(v[g] - rows[g]).max() < 0.5
    np.testing.assert_allclose(view.depth_m[rows, cols], pc[:, 2], rtol=1e-3, atol=1e-3)
    # same rng seed -> identical image
    again = render_camera(town, T, K, W, H, 0.0, 1.0, np.random.default_rng(1))
    np.testing.assert_array_equal(view.rgb, again.rgb)
    brighter = render_camera(town, T, K, W, H, 0.0, 1.5, np.random.default_rng(1))
    assert brighter.rgb.mean() > view.rgb.mean() + 10


def test_moving_car_appears_in_the_camera(town):
    car = town.moving_cars[0]
    t = 7.0
    x, y, yaw = car.pose_at(t)
    W, H = 128, 64
    K = K_matrix(100.0, W, H)
    T = T_world_cam(x - 12.0 * math.cos(yaw), y - 12.0 * math.sin(yaw), yaw, 1.65)
    view = render_camera(town, T, K, W, H, t, 1.0, np.random.default_rng(0))
    centre = view.labels[H // 2 - 2 : H // 2 + 8, W // 2 - 4 : W // 2 + 4]
    assert (centre == Label.CAR).mean() > 0.5
    n_all = build_scene(town, t).boxes.count
    n_static = build_scene(town, t, include_moving_cars=False).boxes.count
    assert n_all - n_static == 2 * len(town.moving_cars)  # body + cabin each
