"""Trajectory metrics: the paper's lateral/longitudinal/yaw figures, ATE (unaligned RMSE), consistency (NEES and
the share of frames whose 95 % position ellipse holds the truth), and the comparison table."""

from __future__ import annotations

import numpy as np

from localizer.metrics import RECALL_HEADER, paper_metrics, recall_cells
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


#: Chi-square with 2 degrees of freedom at 95 %: the squared Mahalanobis radius of a 95 % position ellipse.
CHI2_2DOF_95 = 5.991


def position_mahalanobis2(estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """(N,) squared Mahalanobis distance of each position error under its (2, 2) position covariance."""
    d = np.asarray(estimate, dtype=np.float64)[:, :2] - np.asarray(ground_truth, dtype=np.float64)[:, :2]
    return np.einsum("ni,nij,nj->n", d, np.linalg.inv(np.asarray(covariances)[:, :2, :2]), d)


def ellipse95_coverage(estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> float:
    """Share of frames whose 95 % position ellipse holds the true position (0.95 when the covariances are honest)."""
    return float(np.mean(position_mahalanobis2(estimate, covariances, ground_truth) <= CHI2_2DOF_95))


def trajectory_metrics(estimate: np.ndarray, ground_truth: np.ndarray, covariances: np.ndarray | None = None) -> dict[str, float]:
    out = paper_metrics(estimate, ground_truth)
    out["ate_rmse_m"] = ate_rmse_m(estimate, ground_truth)
    if covariances is not None:
        out["nees_mean"] = float(np.mean(nees(estimate, covariances, ground_truth)))
        out["ellipse95_coverage"] = ellipse95_coverage(estimate, covariances, ground_truth)
    return out


def comparison_rows(estimates: dict[str, np.ndarray], gt: np.ndarray, fused_covariances: np.ndarray) -> dict[str, dict[str, float]]:
    """The comparison table's figures for each row of ``estimates`` ((N, 3), NaN where a row has no estimate);
    the ``fused`` row also gets the NEES of its covariances."""
    rows = {}
    for name, est in estimates.items():
        ok = np.all(np.isfinite(est), axis=1)
        rows[name] = trajectory_metrics(est[ok], gt[ok], fused_covariances[ok] if name == "fused" else None)
    return rows


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """The comparison table; ATE is the unaligned RMSE of the position error, recalls in %; NEES and the 95 %
    ellipse's coverage for the rows that carry covariances."""
    resolved = any("along_resolved_share" in m for m in rows.values())
    lines = [f"{'row':14} {'ATE m':>7} {RECALL_HEADER} {'NEES':>7} {'in 95%':>7}" + (f" {'resolved':>8}" if resolved else "")]
    for name, m in rows.items():
        nees_cell = f"{m['nees_mean']:7.2f}" if "nees_mean" in m else f"{'-':>7}"
        cover_cell = f"{100 * m['ellipse95_coverage']:7.1f}" if "ellipse95_coverage" in m else f"{'-':>7}"
        resolved_cell = ""
        if resolved:
            resolved_cell = f" {100 * m['along_resolved_share']:8.1f}" if "along_resolved_share" in m else f" {'-':>8}"
        lines.append(f"{name:14} {m['ate_rmse_m']:7.2f} {recall_cells(m)} {nees_cell} {cover_cell}{resolved_cell}")
    lines.append(
        "(ATE: RMSE of the position error, unaligned; lat / lon / yaw: % of frames within 1 / 3 / 5 m or deg; NEES: mean of "
        "(x, y, yaw), 3 when honest; in 95%: % of frames whose 95 % position ellipse holds the truth, 95 when honest"
        + ("; resolved: % of frames the registrations pinned along the road, the others follow the GPS there)" if resolved else ")")
    )
    return "\n".join(lines)
