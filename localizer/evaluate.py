"""``g2s evaluate``: the paper's table on held-out frames, for the prior, a no-learning baseline, the
rotation stage's regressor and the full method.

Rows (names as in ``metrics.json``): ``prior`` (the coarse pose itself), ``baseline_raw_ncc`` (raw
pixels projected by the same homography and correlated the same way, no learning: at the prior heading, or
at the method's heading where that is a no-learning one -- ``structure`` or ``edges`` -- since it learns nothing either),
``regressor`` (the rotation stage's own translation and heading), ``method`` (the estimated heading -- the
rotation stage's, or the edge-orientation estimate with ``heading="structure"``, or that aligned in place with
``heading="edges"`` -- and the similarity map's peak).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from localizer.config import HEADINGS_FROM_TILE_PIXELS, GeometryConfig
from localizer.correlation import subpixel_peak, weighted_ncc
from localizer.data import LogWithMap, body_height_m, open_datasets
from localizer.metrics import RECALL_HEADER, paper_metrics, recall_cells
from localizer.model import central_crop, correlation_grid, project_ground
from localizer.registration import Localizer
from sequences.drive_log import Frame
from sequences.files import atomic_write_text
from sequences.satellite_map import SatelliteTile, TileGrid

ROWS = ("prior", "baseline_raw_ncc", "regressor", "method")
Progress = Callable[[str, int, int], None]


class PooledPixels(torch.nn.Module):
    """The baseline's "features": pixels average-pooled to the feature resolution (1/4), centred on their mean colour."""

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, None]:
        pooled = F.avg_pool2d(image, 4)
        return pooled - pooled.mean(dim=(2, 3), keepdim=True), None


def raw_pixel_ncc(
    frame_image: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height: float,
    yaw_rad: float,
    tile: SatelliteTile,
    geometry: GeometryConfig,
) -> tuple[float, float]:
    """The no-learning baseline: (east, north) offset of the best raw-pixel NCC from the tile centre.

    The same homography projection, kernel crop, weighted NCC and peak as the method, on pooled pixels.
    """
    pixels = PooledPixels()
    ground = torch.from_numpy(frame_image).permute(2, 0, 1)[None].float() / 255.0
    proj, _, mask = project_ground(
        pixels,
        geometry,
        ground,
        torch.from_numpy(K)[None].float(),
        torch.from_numpy(T_cam_body)[None].float(),
        torch.tensor([body_height]),
        torch.tensor([yaw_rad]),
    )
    sat, _ = pixels(torch.from_numpy(tile.image).permute(2, 0, 1)[None].float() / 255.0)
    sim = weighted_ncc(sat, central_crop(proj, geometry), central_crop(mask, geometry))[0, 0]
    row, col, _ = subpixel_peak(sim)
    east, north = correlation_grid(geometry).cell_to_offset_m(float(row), float(col))
    return float(east), float(north)


def frames_with_tiles(
    data: list[Path],
    geometry: GeometryConfig,
    every: int = 1,
    prior: str = "uniform",
    prior_seed: int = 0,
    max_frames: int | None = None,
    progress: Progress | None = None,
    label: str = "evaluate",
) -> Iterator[tuple[LogWithMap, Frame, SatelliteTile]]:
    """Every ``every``-th frame (with ground truth and a prior, its tile inside the map) of the towns in
    ``data``, with the tile cut around its prior.

    ``prior``: ``uniform`` is the paper's protocol (+-20 m per axis along and across the heading, +-10 deg,
    drawn from ``prior_seed``); ``file`` uses the log's own noisy GPS (``oxts_noisy/``).
    """
    g = geometry
    items = open_datasets([Path(d) for d in data], g, prior=prior, prior_seed=prior_seed)
    jobs = [(item, i) for item in items for i in range(0, len(item.log), every)]
    if max_frames is not None:
        jobs = jobs[:max_frames]
    for done, (item, i) in enumerate(jobs, start=1):
        frame: Frame = item.log[i]
        if progress is not None:
            progress(label, done, len(jobs))
        if frame.ground_truth is None or frame.prior is None:
            continue
        p = frame.prior
        grid = TileGrid((p.x_m, p.y_m), (g.satellite_px, g.satellite_px), g.satellite_mpp)
        if not item.covers(grid):
            continue
        yield item, frame, item.tile((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp)


def evaluate(
    data: list[Path],
    checkpoint: Path,
    max_frames: int | None = None,
    every: int = 1,
    prior: str = "uniform",
    prior_seed: int = 0,
    progress: Progress | None = None,
    heading: str | None = None,
) -> dict[str, dict[str, float]]:
    """The paper's table over :func:`frames_with_tiles` of ``data``; ``heading`` overrides the checkpoint's
    ``LocalizerConfig.heading`` (the ``method`` row's heading)."""
    localizer = Localizer.from_checkpoint(checkpoint, heading=heading)
    g = localizer.config.geometry
    estimates: dict[str, list[np.ndarray]] = {name: [] for name in ROWS}
    truths: list[np.ndarray] = []
    for item, frame, tile in frames_with_tiles(data, g, every, prior, prior_seed, max_frames, progress):
        p = frame.prior
        reg = localizer.register(frame, tile, regressor=True, detail_tile=localizer.detail_tile(item.satellite, tile))
        baseline_yaw = reg.yaw_rad if localizer.config.heading in HEADINGS_FROM_TILE_PIXELS else p.yaw_rad
        de, dn = raw_pixel_ncc(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), baseline_yaw, tile, g)
        estimates["prior"].append(p.as_array())
        estimates["baseline_raw_ncc"].append(np.array([p.x_m + de, p.y_m + dn, baseline_yaw]))
        estimates["regressor"].append(reg.regressor_pose.as_array())
        estimates["method"].append(reg.pose.as_array())
        truths.append(frame.ground_truth.as_array())
    if not truths:
        raise ValueError(f"no frame of {[str(d) for d in data]} has ground truth and a tile inside its map")
    gt = np.stack(truths)
    return {name: paper_metrics(np.stack(est), gt) for name, est in estimates.items()}


def write_metrics(path: Path, rows: dict[str, dict[str, float]]) -> Path:
    return atomic_write_text(Path(path), json.dumps(rows, indent=2) + "\n")


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """The paper's table: recalls in percent within 1/3/5 m (lateral, longitudinal) and 1/3/5 deg, with medians."""
    lines = [f"{'row':18} {RECALL_HEADER} {'lat med':>8} {'lon med':>8} {'yaw med':>8}"]
    for name, m in rows.items():
        lines.append(
            f"{name:18} {recall_cells(m)} {m['lateral_median_m']:8.2f} {m['longitudinal_median_m']:8.2f} {m['yaw_median_deg']:8.2f}"
        )
    lines.append(f"({int(next(iter(rows.values()))['frames'])} frames; recalls in %, medians in m and deg)")
    return "\n".join(lines)
