"""Writing a synthetic drive in the KITTI raw layout, so that every reader downstream is the real one.

``oxts/`` holds the ground truth (an RTK-grade INS: exact lat, lon, yaw) with realistic noise on the
velocity and angular-rate fields (what dead reckoning would integrate); ``oxts_noisy/`` holds the same
records with the GPS/compass prior's lat, lon and yaw.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.files import atomic_write_text
from sequences.geometry import wrap_angle_rad
from sequences.local_frame import LocalFrame
from sequences.oxts import OXTS_DATAFORMAT, OXTS_INDEX, write_kitti_timestamps, write_oxts_file

GRAVITY_MPS2 = 9.81
ALTITUDE_M = 115.0


@dataclass(frozen=True)
class OxtsRateNoise:
    """Noise on the OXTS velocity and rate fields: a scale error and white noise on speed, a bias on yaw rate."""

    speed_scale_error: float = 0.005
    speed_white_mps: float = 0.02
    yaw_rate_bias_deg_s: float = 0.05
    yaw_rate_white_deg_s: float = 0.05


def drive_folder_name(date: str, index: int) -> str:
    return f"{date}_drive_{index:04d}_sync"


def motion_fields(poses: np.ndarray, times_s: np.ndarray) -> dict[str, np.ndarray]:
    """Velocities, accelerations and yaw rate of a planar trajectory by central differences."""
    t = np.asarray(times_s, dtype=np.float64)
    xy = poses[:, :2]
    yaw = np.unwrap(poses[:, 2])
    if len(t) < 2:
        zero = np.zeros(len(t))
        return {"v_east": zero, "v_north": zero, "speed": zero, "accel": zero, "yaw_rate": zero}
    v = np.gradient(xy, t, axis=0)
    yaw_rate = np.gradient(yaw, t)
    heading = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)
    speed = np.sum(v * heading, axis=1)
    return {"v_east": v[:, 0], "v_north": v[:, 1], "speed": speed, "accel": np.gradient(speed, t), "yaw_rate": yaw_rate}


def oxts_records(
    poses: np.ndarray,
    times_s: np.ndarray,
    local_frame: LocalFrame,
    noise: OxtsRateNoise,
    rng: np.random.Generator,
    accurate: bool,
) -> np.ndarray:
    """(N, 3) planar body poses in ``local_frame`` -> (N, 30) OXTS records."""
    n = len(poses)
    m = motion_fields(poses, times_s)
    lat, lon = local_frame.to_latlon(poses[:, 0], poses[:, 1])
    scale = 1.0 + rng.normal(0.0, noise.speed_scale_error)
    speed = m["speed"] * scale + rng.normal(0.0, noise.speed_white_mps, n)
    yaw_rate = (
        m["yaw_rate"] + np.deg2rad(rng.normal(0.0, noise.yaw_rate_bias_deg_s)) + np.deg2rad(rng.normal(0.0, noise.yaw_rate_white_deg_s, n))
    )
    lateral_accel = m["speed"] * m["yaw_rate"]
    rec = np.zeros((n, len(OXTS_INDEX)))
    rec[:, OXTS_INDEX["lat"]] = lat
    rec[:, OXTS_INDEX["lon"]] = lon
    rec[:, OXTS_INDEX["alt"]] = ALTITUDE_M
    rec[:, OXTS_INDEX["yaw"]] = wrap_angle_rad(poses[:, 2])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    rec[:, OXTS_INDEX["vn"]] = speed * s
    rec[:, OXTS_INDEX["ve"]] = speed * c
    rec[:, OXTS_INDEX["vf"]] = speed
    for name, value in (("ax", m["accel"]), ("af", m["accel"]), ("ay", lateral_accel), ("al", lateral_accel)):
        rec[:, OXTS_INDEX[name]] = value
    rec[:, OXTS_INDEX["az"]] = GRAVITY_MPS2
    rec[:, OXTS_INDEX["au"]] = GRAVITY_MPS2
    rec[:, OXTS_INDEX["wz"]] = yaw_rate
    rec[:, OXTS_INDEX["wu"]] = yaw_rate
    rec[:, OXTS_INDEX["pos_accuracy"]] = 0.02 if accurate else 2.5
    rec[:, OXTS_INDEX["vel_accuracy"]] = 0.02 if accurate else 0.2
    rec[:, OXTS_INDEX["navstat"]] = 4
    rec[:, OXTS_INDEX["numsats"]] = 10 if accurate else 7
    rec[:, OXTS_INDEX["posmode"]] = 6 if accurate else 1
    rec[:, OXTS_INDEX["velmode"]] = 6 if accurate else 1
    rec[:, OXTS_INDEX["orimode"]] = 6 if accurate else 1
    return rec


def write_oxts_folder(folder: Path, records: np.ndarray, times_s: np.ndarray) -> None:
    (folder / "data").mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "dataformat.txt", OXTS_DATAFORMAT)
    write_kitti_timestamps(folder / "timestamps.txt", times_s)
    for i, rec in enumerate(records):
        write_oxts_file(folder / "data" / f"{i:010d}.txt", rec)


def frame_stem(index: int) -> str:
    return f"{index:010d}"
