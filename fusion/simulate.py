"""Simulated registrations from a ground-truth trajectory, as the paper's measured errors suggest.

Per frame: a longitudinal error along the heading (standard deviation ``longitudinal_sigma_m``), a lateral
error across it, a yaw error; a share ``outlier_rate`` of frames is wrong by up to ``outlier_max_m`` in a
random direction while reporting the usual confident covariance. Seeded.

Each error may be correlated in time, as real registrations' are (a stretch of similar road, a wandering
compass): a stationary first-order autoregression per axis, frame to frame coefficient ``*_correlation`` (0:
independent), whose marginal standard deviation stays the axis's sigma; each measurement's covariance states
that honest per-frame marginal, never the correlation.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.geometry import wrap_angle_rad
from sequences.noise import ar1_series


@dataclass(frozen=True)
class RegistrationErrorModel:
    lateral_sigma_m: float = 1.0
    longitudinal_sigma_m: float = 5.0
    yaw_sigma_deg: float = 0.5
    outlier_rate: float = 0.10
    outlier_max_m: float = 20.0
    lateral_correlation: float = 0.0  # AR(1) coefficient from one frame to the next, in [0, 1)
    longitudinal_correlation: float = 0.0
    yaw_correlation: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lateral_correlation", "longitudinal_correlation", "yaw_correlation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"RegistrationErrorModel.{name}: {getattr(self, name)}; expected a number in [0, 1)")


@dataclass(frozen=True)
class SimulatedMeasurements:
    poses: np.ndarray  # (N, 3) measured x, y, yaw
    covariances: np.ndarray  # (N, 3, 3) world frame (x, y, yaw): what the measurement claims
    is_outlier: np.ndarray  # (N,) bool, for scoring only


def simulate_registrations(ground_truth: np.ndarray, model: RegistrationErrorModel, rng: np.random.Generator) -> SimulatedMeasurements:
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    n = len(gt)
    lon = ar1_series(n, model.longitudinal_sigma_m, model.longitudinal_correlation, rng)
    lat = ar1_series(n, model.lateral_sigma_m, model.lateral_correlation, rng)
    yaw = ar1_series(n, model.yaw_sigma_deg, model.yaw_correlation, rng)
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    poses = gt.copy()
    poses[:, 0] += c * lon - s * lat
    poses[:, 1] += s * lon + c * lat
    poses[:, 2] = wrap_angle_rad(gt[:, 2] + np.deg2rad(yaw))
    outlier = rng.random(n) < model.outlier_rate
    k = int(outlier.sum())
    angle = rng.uniform(0, 2 * np.pi, k)
    dist = rng.uniform(0.0, model.outlier_max_m, k)
    poses[outlier, 0] = gt[outlier, 0] + dist * np.cos(angle)
    poses[outlier, 1] = gt[outlier, 1] + dist * np.sin(angle)
    # The claimed covariance: elongated along the (true) heading, as a similarity map's would be.
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1)  # (N, 2, 2)
    local = np.diag([model.longitudinal_sigma_m**2, model.lateral_sigma_m**2])
    cov = np.zeros((n, 3, 3))
    cov[:, :2, :2] = R @ local @ np.transpose(R, (0, 2, 1))
    cov[:, 2, 2] = np.deg2rad(model.yaw_sigma_deg) ** 2
    return SimulatedMeasurements(poses, cov, outlier)


def write_simulated_measurements(
    ground_truth: Path,
    out: Path,
    model: RegistrationErrorModel = RegistrationErrorModel(),
    seed: int = 0,
    every: int = 1,
    times: Path | None = None,
) -> Path:
    """Simulate registrations for every ``every``-th pose of a trajectory file and write them as JSON Lines.

    ``times``: the poses' timestamps (one per line, KITTI odometry keeps them apart); without them a KITTI file's
    poses are taken as 0.1 s apart (10 Hz), the same rule ``g2s fuse`` applies."""
    from fusion.measurement_io import MeasurementRecord, write_measurements
    from fusion.odometry import read_odometry_file

    traj = read_odometry_file(Path(ground_truth), timestamps=times)
    sim = simulate_registrations(traj.poses, model, np.random.default_rng(seed))
    times = traj.timestamps_s if traj.timestamps_s is not None else 0.1 * np.arange(len(traj.poses), dtype=float)
    records = [
        MeasurementRecord(i, float(times[i]), sim.poses[i], sim.covariances[i], {"simulated_outlier": bool(sim.is_outlier[i])})
        for i in range(0, len(traj.poses), every)
    ]
    return write_measurements(Path(out), records)
