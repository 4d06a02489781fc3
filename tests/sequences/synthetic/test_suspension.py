"""The body's pitch and roll: nose up when accelerating, left side up in a left turn, a few tenths of a degree."""

import numpy as np
import pytest

from sequences.synthetic.suspension import SuspensionModel, body_attitude, tilt_matrix

STILL = SuspensionModel(load_pitch_sd_deg=0.0, load_roll_sd_deg=0.0, road_pitch_sd_deg=0.0, road_roll_sd_deg=0.0)


def test_accelerating_raises_the_nose_and_braking_dips_it():
    t = np.arange(100) * 0.1
    x = 0.5 * 2.0 * t**2  # 2 m/s^2 forward
    poses = np.stack([x, np.zeros_like(t), np.zeros_like(t)], axis=1)
    pitch, roll = np.rad2deg(body_attitude(poses, t, np.random.default_rng(0), STILL)).T
    assert np.median(pitch) == pytest.approx(-0.45 * 2.0, abs=0.02)
    assert np.abs(roll).max() < 1e-9
    braking = np.stack([20.0 * t - 0.5 * 3.0 * t**2, np.zeros_like(t), np.zeros_like(t)], axis=1)
    assert np.median(np.rad2deg(body_attitude(braking, t, np.random.default_rng(0), STILL))[:, 0]) == pytest.approx(1.35, abs=0.03)


def test_a_left_turn_rolls_the_body_out_of_it():
    t = np.arange(200) * 0.1
    radius, speed = 30.0, 10.0
    a = speed * t / radius
    poses = np.stack([radius * np.sin(a), radius * (1 - np.cos(a)), a], axis=1)
    pitch, roll = np.rad2deg(body_attitude(poses, t, np.random.default_rng(0), STILL)).T
    assert np.median(roll) == pytest.approx(0.5 * speed**2 / radius, rel=0.02)  # left side up
    rocking = np.rad2deg(body_attitude(poses, t, np.random.default_rng(1)))
    assert 0.05 < float(np.std(rocking[:, 0])) < 1.0 and np.abs(rocking).max() < 4.0


def test_the_tilt_follows_the_oxts_signs():
    nose_down = tilt_matrix(np.deg2rad(10.0), 0.0)
    assert (nose_down[:3, :3] @ [1.0, 0.0, 0.0])[2] < 0.0  # the forward axis points down
    left_up = tilt_matrix(0.0, np.deg2rad(10.0))
    assert (left_up[:3, :3] @ [0.0, 1.0, 0.0])[2] > 0.0  # the left axis points up
    assert np.allclose(tilt_matrix(0.3, -0.2)[:3, :3] @ tilt_matrix(0.3, -0.2)[:3, :3].T, np.eye(3))
