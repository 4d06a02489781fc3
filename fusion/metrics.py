"""Trajectory metrics: the paper's lateral/longitudinal/yaw figures, ATE RMSE, NEES."""

from __future__ import annotations

import numpy as np

from localizer.metrics import paper_metrics
from sequences.geometry import wrap_angle_rad


def ate_rmse_m(estimate: np.ndarray, ground_truth: np.ndarray) -> float:
    """Root mean square of the position error (both in the same frame; no alignment)."""
    d = np.asarray(estimate)[:, :2] - np.asarray(ground_truth)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def nees(estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """(N,) normalised estimation error squared of (x, y, yaw) with (N, 3, 3) world covariances."""
    e = np.asarray(estimate, dtype=np.float64) - np.asarray(ground_truth, dtype=np.float64)
    e[:, 2] = wrap_angle_rad(e[:, 2])
    return np.einsum("ni,nij,nj->n", e, np.linalg.inv(covariances), e)


def trajectory_metrics(estimate: np.ndarray, ground_truth: np.ndarray, covariances: np.ndarray | None = None) -> dict[str, float]:
    out = paper_metrics(estimate, ground_truth)
    out["ate_rmse_m"] = ate_rmse_m(estimate, ground_truth)
    if covariances is not None:
        out["nees_mean"] = float(np.mean(nees(estimate, covariances, ground_truth)))
    return out
