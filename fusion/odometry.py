"""Odometry as relative planar poses with covariances.

From a trajectory file (another odometry or SLAM system's output, KITTI or TUM format) with a
configurable noise model for its relative poses. (KISS-ICP on lidar and OXTS dead reckoning: to come.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.geometry import wrap_angle_rad
from sequences.trajectory_io import kitti_camera_poses_to_planar, poses_to_planar, read_kitti_trajectory, read_tum_trajectory


@dataclass(frozen=True)
class OdometryNoise:
    """Standard deviation of one relative pose: a floor plus a share of the motion."""

    xy_floor_m: float = 0.02
    xy_per_m: float = 0.02
    yaw_floor_rad: float = float(np.deg2rad(0.05))
    yaw_per_rad: float = 0.02
    yaw_per_m_rad: float = float(np.deg2rad(0.02))

    def covariance(self, step_m: float, turn_rad: float) -> np.ndarray:
        """(3, 3) covariance of a relative pose (x, y, yaw in the first pose's frame)."""
        s_xy = self.xy_floor_m + self.xy_per_m * step_m
        s_yaw = self.yaw_floor_rad + self.yaw_per_rad * abs(turn_rad) + self.yaw_per_m_rad * step_m
        return np.diag([s_xy**2, s_xy**2, s_yaw**2])


@dataclass(frozen=True)
class Odometry:
    """(N, 3) planar poses of an odometry source in its own frame, and their timestamps (or None)."""

    poses: np.ndarray
    timestamps_s: np.ndarray | None

    def relative(self) -> np.ndarray:
        """(N - 1, 3) pose i+1 in the frame of pose i."""
        return relative_poses(self.poses)


def relative_poses(poses: np.ndarray) -> np.ndarray:
    """(N, 3) world poses -> (N - 1, 3) relative poses (x, y in the earlier pose's frame, yaw difference)."""
    p = np.asarray(poses, dtype=np.float64)
    d = p[1:, :2] - p[:-1, :2]
    c, s = np.cos(p[:-1, 2]), np.sin(p[:-1, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle_rad(p[1:, 2] - p[:-1, 2])], axis=1)


def compose_relative(start: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Chain (N - 1, 3) relative poses from a (3,) start -> (N, 3) world poses."""
    out = [np.asarray(start, dtype=np.float64)]
    for dx, dy, dyaw in np.asarray(relative, dtype=np.float64):
        x, y, yaw = out[-1]
        c, s = np.cos(yaw), np.sin(yaw)
        out.append(np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle_rad(yaw + dyaw)]))
    return np.stack(out)


def read_odometry_file(path: Path, kitti_camera_convention: bool = True, timestamps: Path | None = None) -> Odometry:
    """A KITTI (``.txt``/``.kitti``) or TUM (``.tum``) trajectory file -> planar odometry.

    KITTI odometry files are camera poses (x right, y down, z forward): with ``kitti_camera_convention``
    their planar pose is taken as x = t_z, y = -t_x, yaw = atan2(-R[0, 2], R[2, 2]).
    """
    path = Path(path)
    if path.suffix == ".tum":
        traj = read_tum_trajectory(path)
        return Odometry(poses_to_planar(traj.poses), traj.timestamps_s)
    traj = read_kitti_trajectory(path, timestamps)
    planar = kitti_camera_poses_to_planar(traj.poses) if kitti_camera_convention else poses_to_planar(traj.poses)
    return Odometry(planar, traj.timestamps_s)
