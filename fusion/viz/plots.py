"""PNG plots of a refinement, drawn with OpenCV: the trajectories over the satellite map, and cumulative
error curves (share of frames within an error) of lateral, longitudinal and yaw error for each row."""

from __future__ import annotations

import cv2
import numpy as np

from localizer.metrics import heading_frame_errors
from sequences.files import atomic_write_bytes
from sequences.satellite_map import SatelliteMap

#: RGB colour of each trajectory or comparison row (names as in metrics.json), shared with the rerun recording.
ROW_COLOURS = {
    "ground_truth": (40, 200, 40),
    "gps_prior": (255, 165, 0),
    "per_frame": (0, 120, 255),
    "fused": (230, 40, 40),
    "odometry": (180, 180, 180),
    "gps_odometry": (255, 165, 0),
}


def _bgr(name: str, default: tuple[int, int, int]) -> tuple[int, int, int]:
    r, g, b = ROW_COLOURS.get(name, default)
    return b, g, r


MAX_PLOT_PX = 1600


def _write_png(path, image: np.ndarray):
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: could not encode the plot")
    return atomic_write_bytes(path, data.tobytes())


def write_trajectory_plot(path, satellite: SatelliteMap, trajectories: dict[str, np.ndarray | None], margin_m: float = 25.0):
    """Trajectories ((N, 3) local poses; NaN rows skipped; None skipped) over a north-up cut of the map."""
    finite = [t[np.all(np.isfinite(t[:, :2]), axis=1), :2] for t in trajectories.values() if t is not None]
    xy = np.vstack([f for f in finite if len(f)])
    lo, hi = xy.min(0) - margin_m, xy.max(0) + margin_m
    extent = hi - lo
    mpp = max(float(extent.max()) / MAX_PLOT_PX, 0.25)
    w, h = (int(np.ceil(e / mpp)) for e in extent)
    tile = satellite.cut_tile(tuple((lo + hi) / 2), (h, w), mpp, allow_outside=True)
    canvas = cv2.cvtColor(np.ascontiguousarray(tile.image), cv2.COLOR_RGB2BGR)
    canvas = (0.6 * canvas).astype(np.uint8)  # darken so the lines stand out
    for name, t in trajectories.items():
        if t is None:
            continue
        colour = _bgr(name, (255, 255, 255))
        ok = np.all(np.isfinite(t[:, :2]), axis=1)
        col, row = tile.grid.en_to_pixel(t[ok, 0], t[ok, 1])
        pts = np.stack([col, row], axis=1).round().astype(np.int32)
        if name == "per_frame":
            for c, r in pts:
                cv2.circle(canvas, (int(c), int(r)), 2, colour, -1, cv2.LINE_AA)
        else:
            cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
    for k, name in enumerate(n for n, t in trajectories.items() if t is not None):
        y = 24 + 22 * k
        cv2.rectangle(canvas, (10, y - 12), (26, y + 2), _bgr(name, (255, 255, 255)), -1)
        cv2.putText(canvas, name.replace("_", " "), (32, y), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(
        canvas, f"{mpp:.2f} m/px, north up", (10, canvas.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
    )
    return _write_png(path, canvas)


def cumulative_share(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Share of ``errors`` (absolute values) at or below each threshold."""
    e = np.sort(np.abs(np.asarray(errors, float)))
    return np.searchsorted(e, thresholds, side="right") / max(len(e), 1)


def write_error_curves(path, estimates: dict[str, np.ndarray], ground_truth: np.ndarray, max_error: float = 10.0):
    """Three panels (lateral m, longitudinal m, yaw deg): share of frames within an error, one curve per row."""
    panel_w, panel_h, pad = 420, 320, 50
    canvas = np.full((panel_h + 2 * pad, 3 * (panel_w + pad) + pad, 3), 255, np.uint8)
    thresholds = np.linspace(0, max_error, 201)
    errors = {}
    for name, est in estimates.items():
        ok = np.all(np.isfinite(est), axis=1)
        if ok.any():
            e = heading_frame_errors(est[ok], ground_truth[ok])
            errors[name] = (e["lateral_m"], e["longitudinal_m"], e["yaw_deg"])
    for k, (title, unit) in enumerate((("lateral", "m"), ("longitudinal", "m"), ("yaw", "deg"))):
        x0, y0 = pad + k * (panel_w + pad), pad
        cv2.rectangle(canvas, (x0, y0), (x0 + panel_w, y0 + panel_h), (0, 0, 0), 1)
        cv2.putText(canvas, f"{title} error ({unit})", (x0, y0 - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for tick in range(0, int(max_error) + 1, 2):
            x = x0 + int(tick / max_error * panel_w)
            cv2.line(canvas, (x, y0 + panel_h), (x, y0 + panel_h + 5), (0, 0, 0), 1)
            cv2.putText(canvas, str(tick), (x - 5, y0 + panel_h + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for share in (0.5, 1.0):
            y = y0 + panel_h - int(share * panel_h)
            cv2.line(canvas, (x0, y), (x0 + panel_w, y), (220, 220, 220), 1)
            cv2.putText(canvas, f"{share:.1f}", (x0 - 30, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for name, (lat, lon, yaw) in errors.items():
            values = (lat, lon, yaw)[k]
            share = cumulative_share(values, thresholds)
            pts = np.stack([x0 + thresholds / max_error * panel_w, y0 + panel_h - share * panel_h], axis=1)
            cv2.polylines(canvas, [pts.round().astype(np.int32).reshape(-1, 1, 2)], False, _bgr(name, (0, 0, 0)), 2, cv2.LINE_AA)
    for j, name in enumerate(errors):
        x = pad + j * 160
        cv2.rectangle(canvas, (x, canvas.shape[0] - 22), (x + 14, canvas.shape[0] - 10), _bgr(name, (0, 0, 0)), -1)
        cv2.putText(
            canvas, name.replace("_", " "), (x + 20, canvas.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
        )
    return _write_png(path, canvas)


def write_consistency_plot(
    path, estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray, frames_s: np.ndarray | None = None
):
    """The fused covariances' honesty over the drive: per frame, the squared Mahalanobis distance of the position
    error under its covariance (log scale), with the 95 % line (5.99): honest covariances keep 95 % of the frames
    under it. The title gives the mean NEES and that share."""
    from fusion.metrics import CHI2_2DOF_95, ellipse95_coverage, nees, position_mahalanobis2

    m2 = position_mahalanobis2(estimate, covariances, ground_truth)
    mean_nees = float(np.mean(nees(estimate, covariances, ground_truth)))
    width, height, pad = 900, 300, 60
    canvas = np.full((height + 2 * pad, width + 2 * pad, 3), 255, np.uint8)
    lo, hi = -2.0, 4.0  # log10 range of the axis
    x0, y0 = pad, pad

    def y_of(v: np.ndarray) -> np.ndarray:
        return y0 + height - (np.clip(np.log10(np.maximum(v, 1e-12)), lo, hi) - lo) / (hi - lo) * height

    cv2.rectangle(canvas, (x0, y0), (x0 + width, y0 + height), (0, 0, 0), 1)
    for decade in range(int(lo), int(hi) + 1):
        y = int(y_of(np.array(10.0**decade)))
        cv2.line(canvas, (x0, y), (x0 + width, y), (225, 225, 225), 1)
        cv2.putText(canvas, f"1e{decade}", (x0 - 45, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    y95 = int(y_of(np.array(CHI2_2DOF_95)))
    cv2.line(canvas, (x0, y95), (x0 + width, y95), (0, 0, 200), 1)
    cv2.putText(canvas, "95 %", (x0 + width + 5, y95 + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 200), 1, cv2.LINE_AA)
    n = len(m2)
    xs = x0 + np.arange(n) / max(n - 1, 1) * width
    pts = np.stack([xs, y_of(m2)], axis=1)
    cv2.polylines(canvas, [pts.round().astype(np.int32).reshape(-1, 1, 2)], False, _bgr("fused", (0, 0, 0)), 1, cv2.LINE_AA)
    cover = ellipse95_coverage(estimate, covariances, ground_truth)
    title = f"fused position error / its covariance per frame: mean NEES {mean_nees:.2f} (3 if honest), {100 * cover:.1f} % inside the 95 % ellipse"
    cv2.putText(canvas, title, (x0, y0 - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"frame 0 .. {n - 1}", (x0, y0 + height + 25), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return _write_png(path, canvas)
