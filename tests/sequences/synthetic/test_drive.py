"""Tests of the drive planner: stays on the road, yaw follows the path, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from sequences.synthetic.drive import path_heading_error_rad, plan_drive, plan_drives
from sequences.synthetic.labels import DRIVABLE_LABELS
from sequences.synthetic.town import TownConfig, generate_town

SMALL = TownConfig(
    size_m=200.0,
    ground_metres_per_pixel=0.1,
    block_length_range_m=(45.0, 70.0),
    block_width_range_m=(40.0, 60.0),
    drive_margin_m=10.0,
    moving_car_count=0,
)


@pytest.fixture(scope="module")
def town():
    return generate_town(5, SMALL)


def test_drive_stays_on_road_and_yaw_follows_path(town):
    for seed in range(4):
        tr = plan_drive(town, 400, 10.0, seed)
        g = town.ground_grid
        for xy in (tr.path_xy, tr.poses[:, :2]):
            c, r = g.en_to_index(xy[:, 0], xy[:, 1])
            assert np.isin(town.ground_labels[r, c], list(DRIVABLE_LABELS)).all()
        assert np.abs(np.degrees(path_heading_error_rad(tr))).max() < 1.0
        # no U-turns: consecutive lanes are on different segments
        segs = [town.road_graph.lanes[k].segment_id for k in tr.lane_ids]
        assert all(a != b for a, b in zip(segs, segs[1:]))


def test_timing_and_speed(town):
    tr = plan_drive(town, 600, 10.0, 3, speed_mps=9.0)
    np.testing.assert_allclose(tr.times_s, np.arange(600) / 10.0)
    assert tr.poses.shape == (600, 3)
    step = np.hypot(*np.diff(tr.poses[:, :2], axis=0).T)
    assert step.min() > 0.1 and step.max() < 1.3 * 9.0 / 10.0 * 1.2
    np.testing.assert_allclose(step, 0.5 * (tr.speeds_mps[1:] + tr.speeds_mps[:-1]) / 10.0, rtol=0.1, atol=0.02)
    turned = np.abs(np.diff(tr.poses[:, 2])).sum() > np.pi / 2
    assert turned
    # slows down in turns
    yaw_rate = np.abs(np.diff(tr.poses[:, 2])) * 10.0
    assert tr.speeds_mps[1:][yaw_rate > 0.5].max() < tr.speeds_mps.max() * 0.8


def test_deterministic_and_seeds_differ(town):
    a = plan_drive(town, 200, 10.0, 11)
    b = plan_drive(town, 200, 10.0, 11)
    np.testing.assert_array_equal(a.poses, b.poses)
    c = plan_drive(town, 200, 10.0, 12)
    assert not np.allclose(a.poses, c.poses)
    drives = plan_drives(town, 3, 100, 10.0, seed=7)
    assert len(drives) == 3
    assert not np.allclose(drives[0].poses, drives[1].poses)
