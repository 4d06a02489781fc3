"""The paper's metrics: errors rotated into the ground-truth heading, recalls within 1/3/5 m and deg.

Longitudinal error is along the ground-truth heading (+ forward), lateral across it (+ left); yaw error
is wrapped to [-180, 180) degrees. Figure names are those of ``metrics.json`` (see the design notes).
"""

from __future__ import annotations

import numpy as np

from sequences.geometry import wrap_angle_rad

THRESHOLDS_M = (1, 3, 5)
THRESHOLDS_DEG = (1, 3, 5)


def point_on_body(poses: np.ndarray, point_body_m: np.ndarray) -> np.ndarray:
    """(N, 3) body poses [x, y, yaw] -> (N, 2) world position of a point fixed on the body ((N, 2) or (2,): x forward,
    y left), e.g. the camera."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    p = np.broadcast_to(np.asarray(point_body_m, dtype=np.float64), (len(poses), 2))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.stack([poses[:, 0] + c * p[:, 0] - s * p[:, 1], poses[:, 1] + s * p[:, 0] + c * p[:, 1]], axis=1)


def heading_frame_errors(estimate: np.ndarray, ground_truth: np.ndarray, point_body_m: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """(N, 3) [x, y, yaw] estimates and truths -> per-frame lateral_m, longitudinal_m, yaw_deg (signed).

    Position errors are those of the body origin, or with ``point_body_m`` ((N, 2) or (2,), x forward, y left) of
    that point on the body: the camera, where the cross-view KITTI protocol measures them."""
    est = np.asarray(estimate, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    if est.shape != gt.shape:
        raise ValueError(f"heading_frame_errors: {len(est)} estimates for {len(gt)} ground-truth poses")
    if point_body_m is None:
        d = est[:, :2] - gt[:, :2]
    else:
        d = point_on_body(est, point_body_m) - point_on_body(gt, point_body_m)
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    longitudinal = c * d[:, 0] + s * d[:, 1]
    lateral = -s * d[:, 0] + c * d[:, 1]
    yaw = np.rad2deg(wrap_angle_rad(est[:, 2] - gt[:, 2]))
    return {"lateral_m": lateral, "longitudinal_m": longitudinal, "yaw_deg": yaw}


def paper_metrics(
    estimate: np.ndarray, ground_truth: np.ndarray, with_yaw: bool = True, point_body_m: np.ndarray | None = None
) -> dict[str, float]:
    """Recalls (fractions, 0 to 1), means and medians of the absolute errors, and the frame count (position errors
    at ``point_body_m`` as :func:`heading_frame_errors`)."""
    errors = heading_frame_errors(estimate, ground_truth, point_body_m)
    out: dict[str, float] = {"frames": float(len(errors["lateral_m"]))}
    for name in ("lateral", "longitudinal"):
        e = np.abs(errors[f"{name}_m"])
        for t in THRESHOLDS_M:
            out[f"{name}_within_{t}m"] = float(np.mean(e <= t))
        out[f"{name}_mean_m"] = float(np.mean(e))
        out[f"{name}_median_m"] = float(np.median(e))
    if with_yaw:
        e = np.abs(errors["yaw_deg"])
        for t in THRESHOLDS_DEG:
            out[f"yaw_within_{t}deg"] = float(np.mean(e <= t))
        out["yaw_mean_deg"] = float(np.mean(e))
        out["yaw_median_deg"] = float(np.median(e))
    return out


RECALL_HEADER = f"{'lat 1m':>7} {'3m':>6} {'5m':>6} {'lon 1m':>7} {'3m':>6} {'5m':>6} {'yaw 1d':>7} {'3d':>6} {'5d':>6}"


def recall_cells(figures: dict[str, float]) -> str:
    """The nine recalls of a metrics row (lateral, longitudinal at 1/3/5 m; yaw at 1/3/5 deg) in percent,
    aligned under :data:`RECALL_HEADER`."""
    recalls = [
        100 * figures[f"{axis}_within_{t}{unit}"]
        for axis, unit in (("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))
        for t in (1, 3, 5)
    ]
    return " ".join(f"{v:{7 if k % 3 == 0 else 6}.1f}" for k, v in enumerate(recalls))
