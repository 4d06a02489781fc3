"""Odometry as relative planar poses with covariances.

From a trajectory file (another odometry or SLAM system's output, KITTI or TUM format) with a
configurable noise model for its relative poses; from KISS-ICP on a log's lidar scans; from OXTS
velocities (dead reckoning).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sequences.errors import DataError
from sequences.geometry import matrix_to_planar, wrap_angle_rad
from sequences.oxts import OXTS_INDEX
from sequences.trajectory_io import kitti_camera_poses_to_planar, poses_to_planar, read_kitti_trajectory, read_tum_trajectory

if TYPE_CHECKING:
    from sequences.drive_log import DriveLog
    from sequences.kitti_raw import KittiRawLog


@dataclass(frozen=True)
class OdometryNoise:
    """Standard deviation of one relative pose: a floor plus a share of the motion."""

    xy_floor_m: float = 0.02
    xy_per_m: float = 0.02
    yaw_floor_rad: float = float(np.deg2rad(0.05))
    yaw_per_rad: float = 0.02
    yaw_per_m_rad: float = float(np.deg2rad(0.02))

    def scaled(self, factor: float) -> OdometryNoise:
        """Every standard deviation times ``factor`` (an odometry noisier than the default model, e.g. S-PTAM on KITTI 00)."""
        if not factor > 0:
            raise ValueError(f"odometry noise scale: {factor}; expected a positive number")
        return OdometryNoise(
            *(factor * v for v in (self.xy_floor_m, self.xy_per_m, self.yaw_floor_rad, self.yaw_per_rad, self.yaw_per_m_rad))
        )

    def covariance(self, step_m: float, turn_rad: float) -> np.ndarray:
        """(3, 3) covariance of a relative pose (x, y, yaw in the first pose's frame)."""
        return np.diag(self.sigmas(np.array([[step_m, 0.0, turn_rad]]))[0] ** 2)

    def sigmas(self, relative: np.ndarray) -> np.ndarray:
        """(K, 3) relative poses (x, y, yaw) -> (K, 3) standard deviations of each (x, y in metres, yaw in radians)."""
        relative = np.asarray(relative, dtype=np.float64).reshape(-1, 3)
        step_m = np.hypot(relative[:, 0], relative[:, 1])
        s_xy = self.xy_floor_m + self.xy_per_m * step_m
        s_yaw = self.yaw_floor_rad + self.yaw_per_rad * np.abs(relative[:, 2]) + self.yaw_per_m_rad * step_m
        return np.stack([s_xy, s_xy, s_yaw], axis=1)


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


def oxts_dead_reckoning(log: KittiRawLog) -> Odometry:
    """Integrate the OXTS forward speed ``vf`` and yaw rate ``wu`` (midpoint rule) -> planar odometry from (0, 0, 0)."""
    o, t = log.oxts_values, log.timestamps_s
    vf, wu = o[:, OXTS_INDEX["vf"]], o[:, OXTS_INDEX["wu"]]
    poses = np.zeros((len(t), 3))
    for i in range(1, len(t)):
        dt = t[i] - t[i - 1]
        v, w = 0.5 * (vf[i] + vf[i - 1]), 0.5 * (wu[i] + wu[i - 1])
        yaw_mid = poses[i - 1, 2] + 0.5 * w * dt
        poses[i] = poses[i - 1] + [v * dt * np.cos(yaw_mid), v * dt * np.sin(yaw_mid), w * dt]
    poses[:, 2] = wrap_angle_rad(poses[:, 2])
    return Odometry(poses, t.copy())


def kiss_icp_poses(
    scans: Iterable[np.ndarray],
    T_lidar_body: np.ndarray,
    max_range_m: float | None = None,
    ground_band_m: float | None = None,
    lidar_height_m: float = 1.73,
) -> np.ndarray:
    """KISS-ICP over (N, 4) lidar scans -> (N, 3) planar body poses relative to the first body pose.

    Scans are registered in the lidar frame (no deskewing: timestamps are not passed) and the lidar poses
    are brought into the body frame through the calibration: T_body0_body = T_body_lidar T_lidar0_lidar T_lidar_body.
    ``ground_band_m`` drops the returns within that distance of the road plane (``lidar_height_m`` below the
    lidar): on a perfectly flat road the rings of ground returns look the same from every pose and hold
    ICP at zero motion (seen on the synthetic towns, whose roads are flat and curbs painted).
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)  # KISS-ICP's defaults (max range 100 m, voxel size max_range / 100)
    if max_range_m is not None:
        config.data.max_range = max_range_m
        config.mapping.voxel_size = max_range_m / 100.0
    odometry = KissICP(config)
    T_body_lidar = np.linalg.inv(T_lidar_body)
    out = []
    for scan in scans:
        points = np.asarray(scan[:, :3], dtype=np.float64)
        if ground_band_m is not None:
            points = points[np.abs(points[:, 2] + lidar_height_m) > ground_band_m]
        odometry.register_frame(points, np.array([]))
        out.append(matrix_to_planar(T_body_lidar @ odometry.last_pose @ T_lidar_body))
    return np.stack(out)


def kiss_icp_odometry(log: DriveLog, ground_band_m: float | None = None, frames: int | None = None) -> Odometry:
    """KISS-ICP over a log's velodyne scans (the first ``frames``, or all), in the body frame, each scan read once;
    a log without lidar, or a frame without its scan, is an error naming it."""
    if not log.has_lidar:
        raise DataError(log.path, "KISS-ICP odometry needs lidar scans, which this log lacks")
    n = len(log) if frames is None else min(frames, len(log))

    def scans():
        for i in range(n):
            scan = log.lidar(i)
            if scan is None:
                raise DataError(log.path, f"frame {i} has no lidar scan")
            yield scan

    body_height = log.camera_height_m - np.linalg.inv(log.T_cam_body)[2, 3]
    lidar_height = body_height + np.linalg.inv(log.T_lidar_body)[2, 3]
    poses = kiss_icp_poses(scans(), log.T_lidar_body, ground_band_m=ground_band_m, lidar_height_m=lidar_height)
    return Odometry(poses, log.timestamps_s[:n].copy())
