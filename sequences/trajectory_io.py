"""Trajectory files in the KITTI (3x4 row-major pose per line) and TUM (``t x y z qx qy qz qw``) formats.

Both hold full 6-DoF poses (``T_world_sensor``); planar trajectories (N, 3) [x_m, y_m, yaw_rad] convert
through :func:`planar_to_poses` / :func:`poses_to_planar`. KITTI odometry ground truth is of the left
camera (x right, y down, z forward): :func:`kitti_camera_poses_to_planar` gives its planar pose.
Files are written so that ``evo`` reads them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_text
from sequences.geometry import (
    matrix_to_quaternion_xyzw,
    planar_to_matrix,
    quaternion_xyzw_to_matrix,
)


@dataclass(frozen=True)
class Trajectory:
    """(N, 4, 4) poses ``T_world_sensor`` with optional (N,) timestamps in seconds."""

    poses: np.ndarray
    timestamps_s: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.poses)


def _read_numeric_rows(path: Path, columns: int, what: str) -> np.ndarray:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise DataError(path, f"cannot read trajectory ({e.strerror})") from None
    rows = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.replace(",", " ").split()
        if len(tokens) != columns:
            raise DataError(f"{path}, line {number}", f"expected {columns} numbers ({what}), found {len(tokens)}")
        try:
            row = [float(t) for t in tokens]
        except ValueError:
            raise DataError(f"{path}, line {number}", f"non-numeric value in {what}") from None
        if not np.all(np.isfinite(row)):
            raise DataError(f"{path}, line {number}", f"NaN or infinite value in {what}")
        rows.append(row)
    if not rows:
        raise DataError(path, f"no poses found (expected lines of {what})")
    return np.array(rows)


def read_kitti_trajectory(path: Path, timestamps_path: Path | None = None) -> Trajectory:
    """KITTI format: 12 numbers per line, the top 3x4 of ``T_world_sensor`` row-major."""
    rows = _read_numeric_rows(path, 12, "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    stamps = None
    if timestamps_path is not None:
        stamps = _read_numeric_rows(timestamps_path, 1, "t")[:, 0]
        if len(stamps) != len(poses):
            raise DataError(timestamps_path, f"{len(stamps)} timestamps for {len(poses)} poses in {path}")
    return Trajectory(poses, stamps)


def write_kitti_trajectory(path: Path, poses: np.ndarray) -> Path:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    lines = [" ".join(f"{v:.9e}" for v in T[:3, :].ravel()) for T in poses]
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_tum_trajectory(path: Path) -> Trajectory:
    """TUM format: ``timestamp tx ty tz qx qy qz qw`` per line."""
    rows = _read_numeric_rows(path, 8, "timestamp tx ty tz qx qy qz qw")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quaternion_xyzw_to_matrix(rows[:, 4:8])
    poses[:, :3, 3] = rows[:, 1:4]
    return Trajectory(poses, rows[:, 0])


def write_tum_trajectory(path: Path, poses: np.ndarray, timestamps_s: np.ndarray) -> Path:
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    stamps = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
    if len(stamps) != len(poses):
        raise ValueError(f"write_tum_trajectory({path}): {len(poses)} poses but {len(stamps)} timestamps")
    q = matrix_to_quaternion_xyzw(poses[:, :3, :3])
    lines = [
        f"{t:.9f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {qi[0]:.9f} {qi[1]:.9f} {qi[2]:.9f} {qi[3]:.9f}"
        for t, T, qi in zip(stamps, poses, q)
    ]
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def planar_to_poses(xyyaw: np.ndarray, heights_m: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) [x, y, yaw] -> (N, 4, 4) poses, at z = ``heights_m`` (N,) where given, else in the plane z = 0."""
    xyyaw = np.asarray(xyyaw, dtype=np.float64).reshape(-1, 3)
    z = np.zeros(len(xyyaw)) if heights_m is None else np.nan_to_num(np.asarray(heights_m, np.float64).reshape(-1))
    return np.stack([planar_to_matrix(p, float(h)) for p, h in zip(xyyaw, z)])


def poses_to_planar(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses whose body x axis is forward and z up -> (N, 3) [x, y, yaw]."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return np.stack([poses[:, 0, 3], poses[:, 1, 3], np.arctan2(poses[:, 1, 0], poses[:, 0, 0])], axis=1)


def kitti_camera_poses_to_planar(poses: np.ndarray) -> np.ndarray:
    """KITTI odometry camera poses (x right, y down, z forward) -> (N, 3) planar [x, y, yaw].

    The camera's forward axis z becomes planar x and its right axis becomes planar -y:
    ``x = t_z, y = -t_x, yaw = atan2(-R[0, 2], R[2, 2])``.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return np.stack([poses[:, 2, 3], -poses[:, 0, 3], np.arctan2(-poses[:, 0, 2], poses[:, 2, 2])], axis=1)


def planar_to_kitti_camera_poses(xyyaw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`kitti_camera_poses_to_planar` for poses in the plane (camera y axis vertical)."""
    xyyaw = np.asarray(xyyaw, dtype=np.float64).reshape(-1, 3)
    poses = np.tile(np.eye(4), (len(xyyaw), 1, 1))
    c, s = np.cos(xyyaw[:, 2]), np.sin(xyyaw[:, 2])
    # Rotation about the camera's (downward) y axis by -yaw: forward z turns towards -x (planar left).
    poses[:, 0, 0], poses[:, 0, 2] = c, -s
    poses[:, 2, 0], poses[:, 2, 2] = s, c
    poses[:, 2, 3] = xyyaw[:, 0]
    poses[:, 0, 3] = -xyyaw[:, 1]
    return poses
