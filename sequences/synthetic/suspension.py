"""The body's pitch and roll on its suspension: the camera and the lidar are not level over the road.

A car's nose rises when it accelerates and dips when it brakes, its body rolls out of a turn, the road's
unevenness rocks it, and its load tilts it for the whole drive. The ground truth stays the planar pose (x, y,
heading); the sensors ride on the tilted body, so a flat-ground homography built from the nominal mounting is
wrong in the far field by about as much as on a real car. Angles follow the OXTS convention: pitch positive nose
down, roll positive left side up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sequences.noise import ar1_series

from .writer import motion_fields


@dataclass(frozen=True)
class SuspensionModel:
    """Gains (deg per m/s^2) and the road's rocking (AR(1), sd in deg, persistence per frame)."""

    pitch_per_accel_deg: float = 0.45
    roll_per_lateral_accel_deg: float = 0.5
    load_pitch_sd_deg: float = 0.3
    load_roll_sd_deg: float = 0.2
    road_pitch_sd_deg: float = 0.25
    road_roll_sd_deg: float = 0.2
    road_persistence: float = 0.85


def body_attitude(
    poses: np.ndarray, times_s: np.ndarray, rng: np.random.Generator, model: SuspensionModel = SuspensionModel()
) -> np.ndarray:
    """(N, 2) pitch and roll (rad) of the body along planar ``poses`` (N, 3) at ``times_s`` (N,)."""
    m = motion_fields(np.asarray(poses, dtype=np.float64), np.asarray(times_s, dtype=np.float64))
    n = len(poses)
    road = np.stack(
        [
            ar1_series(n, model.road_pitch_sd_deg, model.road_persistence, rng),
            ar1_series(n, model.road_roll_sd_deg, model.road_persistence, rng),
        ],
        axis=1,
    )
    load = rng.normal(0.0, 1.0, 2) * [model.load_pitch_sd_deg, model.load_roll_sd_deg]
    pitch = -model.pitch_per_accel_deg * m["accel"] + load[0] + road[:, 0]  # accelerating: nose up
    roll = model.roll_per_lateral_accel_deg * m["speed"] * m["yaw_rate"] + load[1] + road[:, 1]  # left turn: left side up
    return np.deg2rad(np.stack([pitch, roll], axis=1))


def tilt_matrix(pitch_rad: float, roll_rad: float) -> np.ndarray:
    """(4, 4) rotation of the body about its own y (pitch, nose down positive) and x (roll, left side up) axes."""
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx
    return T
