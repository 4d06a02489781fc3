"""``g2s evaluate``: the paper's table on held-out frames, for the prior, a no-learning baseline, the
rotation stage's regressor and the full method.

Rows (names as in ``metrics.json``): ``prior`` (the coarse pose itself); two hand-made correlators that learn
nothing, each given the true heading, so that they say how much of the world plain matching already solves:
``baseline_raw_ncc`` (grey levels) and ``baseline_edges_ncc`` (the grey image's gradient magnitude), projected by
the same homography and correlated the same way as the features; ``regressor`` (the rotation stage's own
translation and heading); ``method`` (the estimated heading -- the rotation stage's, or the edge-orientation
estimate with ``heading="structure"``, or that aligned in place with ``heading="edges"`` -- and the similarity
map's peak).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from localizer.config import GeometryConfig
from localizer.correlation import subpixel_peak, weighted_ncc
from localizer.data import LogWithMap, SplitFrames, body_height_m, describe_skipped, open_datasets, open_split
from localizer.metrics import RECALL_HEADER, paper_metrics, recall_cells
from localizer.model import central_crop, correlation_grid, project_ground
from localizer.registration import Localizer
from sequences.cross_view import PROTOCOL_SHIFT_M, PROTOCOL_YAW_DEG, camera_offset_body_m
from sequences.drive_log import Frame
from sequences.errors import DataError
from sequences.files import atomic_write_text
from sequences.satellite_map import SatelliteTile, TileGrid

ROWS = ("prior", "baseline_raw_ncc", "baseline_edges_ncc", "regressor", "method")
Progress = Callable[[str, int, int], None]


class PooledPixels(torch.nn.Module):
    """The grey-level baseline's "features": pixels average-pooled to the feature resolution (1/4), centred on their mean colour."""

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, None]:
        pooled = F.avg_pool2d(image, 4)
        return pooled - pooled.mean(dim=(2, 3), keepdim=True), None


class PooledEdges(torch.nn.Module):
    """The edges baseline's "features": the gradient magnitude of the grey image (the channels' mean; Sobel, in grey
    levels per pixel), average-pooled to the feature resolution (1/4), centred on its mean."""

    def __init__(self) -> None:
        super().__init__()
        sobel = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
        self.register_buffer("kernels", torch.stack([sobel, sobel.T])[:, None])  # (2, 1, 3, 3): d/dcol, d/drow

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, None]:
        grey = image.mean(dim=1, keepdim=True)
        gradient = F.conv2d(F.pad(grey, (1, 1, 1, 1), mode="replicate"), self.kernels)
        pooled = F.avg_pool2d(gradient.norm(dim=1, keepdim=True), 4)
        return pooled - pooled.mean(dim=(2, 3), keepdim=True), None


BASELINES = {"baseline_raw_ncc": PooledPixels(), "baseline_edges_ncc": PooledEdges()}  # row -> its "features"


def baseline_ncc(
    frame_image: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height: float,
    yaw_rad: float,
    tile: SatelliteTile,
    geometry: GeometryConfig,
    pixels: torch.nn.Module | None = None,
) -> tuple[float, float]:
    """A no-learning baseline: (east, north) offset of the best NCC of hand-made "features" (``pixels``, default
    :class:`PooledPixels`, the grey levels) from the tile centre.

    The same homography projection, kernel crop, weighted NCC and peak as the method, on pooled pixels.
    """
    pixels = pixels or PooledPixels()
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


Job = tuple[LogWithMap, int, "tuple[float, float, float] | None"]  # a frame of a log, and a split line's offsets


def _frames_and_tiles(
    jobs: list[Job], geometry: GeometryConfig, progress: Progress | None, label: str
) -> Iterator[tuple[LogWithMap, Frame, SatelliteTile]]:
    """Each job's frame (with ground truth and a prior; a split line's offsets make its prior, about the camera) and
    the tile cut around that prior; frames without ground truth, a prior or a tile inside their map are passed over."""
    g = geometry
    for done, (item, i, offsets) in enumerate(jobs, start=1):
        frame: Frame = item.log[i]
        if progress is not None:
            progress(label, done, len(jobs))
        if offsets is not None:
            frame = dataclasses.replace(frame, prior=item.log.protocol_prior(i, offsets, PROTOCOL_SHIFT_M, PROTOCOL_YAW_DEG))
        if frame.ground_truth is None or frame.prior is None:
            continue
        p = frame.prior
        if not item.covers(TileGrid((p.x_m, p.y_m), (g.satellite_px, g.satellite_px), g.satellite_mpp), i):
            continue
        yield item, frame, item.tile((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp, i)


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
    items = open_datasets([Path(d) for d in data], geometry, prior=prior, prior_seed=prior_seed)
    jobs: list[Job] = [(item, i, None) for item in items for i in range(0, len(item.log), every)]
    yield from _frames_and_tiles(jobs[:max_frames], geometry, progress, label)


def split_frames_with_tiles(
    selection: SplitFrames,
    geometry: GeometryConfig,
    every: int = 1,
    max_frames: int | None = None,
    progress: Progress | None = None,
    label: str = "evaluate",
) -> Iterator[tuple[LogWithMap, Frame, SatelliteTile]]:
    """Every ``every``-th usable line of a split file, in its order, with the prior its offsets give."""
    jobs: list[Job] = [(selection.items[k], i, offsets) for k, i, offsets in selection.entries[::every]]
    yield from _frames_and_tiles(jobs[:max_frames], geometry, progress, label)


def _table(localizer: Localizer, frames: Iterator[tuple[LogWithMap, Frame, SatelliteTile]], at_camera: bool) -> dict[str, dict[str, float]]:
    """The paper's rows over registered frames; position errors at the body origin, or ``at_camera`` at the camera."""
    g = localizer.config.geometry
    estimates: dict[str, list[np.ndarray]] = {name: [] for name in ROWS}
    truths: list[np.ndarray] = []
    cameras: list[np.ndarray] = []
    for item, frame, tile in frames:
        p = frame.prior
        reg = localizer.register(frame, tile, regressor=True, detail_tile=localizer.detail_tile(item.map_for(frame.index), tile))
        truth_yaw = frame.ground_truth.yaw_rad  # the baselines are given the true heading: only the translation is theirs
        estimates["prior"].append(p.as_array())
        for row, pixels in BASELINES.items():
            de, dn = baseline_ncc(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), truth_yaw, tile, g, pixels)
            estimates[row].append(np.array([p.x_m + de, p.y_m + dn, truth_yaw]))
        estimates["regressor"].append(reg.regressor_pose.as_array())
        estimates["method"].append(reg.pose.as_array())
        truths.append(frame.ground_truth.as_array())
        cameras.append(camera_offset_body_m(frame.T_cam_body))
    if not truths:
        return {}
    gt = np.stack(truths)
    point = np.stack(cameras) if at_camera else None
    return {name: paper_metrics(np.stack(est), gt, point_body_m=point) for name, est in estimates.items()}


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
    rows = _table(localizer, frames_with_tiles(data, localizer.config.geometry, every, prior, prior_seed, max_frames, progress), False)
    if not rows:
        raise ValueError(f"no frame of {[str(d) for d in data]} has ground truth and a tile inside its map")
    return rows


def evaluate_splits(
    root: Path,
    splits: dict[str, Path],
    checkpoint: Path,
    max_frames: int | None = None,
    every: int = 1,
    prior: str = "uniform",
    prior_seed: int = 0,
    progress: Progress | None = None,
    heading: str | None = None,
) -> dict[str, dict]:
    """The paper's KITTI protocol: per split (name -> split file), exactly its listed frames that have their tiles, in
    order, with its lines' fixed offsets as the prior (lines without offsets take ``prior``), position errors at the
    camera. Returns ``{"splits": {name: {file, lines, frames, skipped, drives, drives_skipped, rows}}}``.

    Every split is opened (and its skipped lines counted) before the first registration."""
    localizer = Localizer.from_checkpoint(checkpoint, heading=heading)
    g = localizer.config.geometry
    selections = {name: open_split(root, path, g, prior=prior, prior_seed=prior_seed) for name, path in splits.items()}
    for selection in selections.values():
        if not selection.entries:
            raise DataError(selection.path, f"none of its {selection.lines} lines has its drive and tile under {root}")
    out: dict[str, dict] = {}
    for name, selection in selections.items():
        frames = split_frames_with_tiles(selection, g, every, max_frames, progress, label=f"evaluate {name}")
        rows = _table(localizer, frames, at_camera=True)
        if not rows:
            raise DataError(selection.path, "no listed frame has ground truth (oxts/) and a tile")
        out[name] = {**selection.as_dict(), "rows": rows}
    return {"splits": out}


def write_metrics(path: Path, rows: dict) -> Path:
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


def _split_title(name: str) -> str:
    return {"test1": "Test1 (same-area)", "test2": "Test2 (cross-area)"}.get(name, name)


def format_split_table(result: dict[str, dict]) -> str:
    """The paper's KITTI table in its own layout: one column group per split (recalls in % within 1/3/5 m and deg),
    then the mean and median errors, then what each split skipped."""
    splits = result["splits"]
    width = len(RECALL_HEADER)
    names = list(splits)
    rows = list(next(iter(splits.values()))["rows"])
    lines = [f"{'':18} " + " | ".join(f"{_split_title(n):{width}}" for n in names)]
    lines.append(f"{'row':18} " + " | ".join(RECALL_HEADER for _ in names))
    for row in rows:
        lines.append(f"{row:18} " + " | ".join(recall_cells(splits[n]["rows"][row]) for n in names))
    means = f"{'lat mean':>8} {'med':>6} {'lon mean':>8} {'med':>6} {'yaw mean':>8} {'med':>6}"
    lines += [
        "",
        f"{'':18} " + " | ".join(f"{_split_title(n):{len(means)}}" for n in names),
        f"{'row':18} " + " | ".join(means for _ in names),
    ]
    for row in rows:
        cells = []
        for n in names:
            m = splits[n]["rows"][row]
            cells.append(
                f"{m['lateral_mean_m']:8.2f} {m['lateral_median_m']:6.2f} {m['longitudinal_mean_m']:8.2f} "
                f"{m['longitudinal_median_m']:6.2f} {m['yaw_mean_deg']:8.2f} {m['yaw_median_deg']:6.2f}"
            )
        lines.append(f"{row:18} " + " | ".join(cells))
    lines.append("(recalls in %; errors in m and deg, at the camera)")
    for n in names:
        s = splits[n]
        lines.append(
            f"{n}: {s['frames']} of {s['lines']} lines evaluated ({Path(s['file']).name}); skipped {describe_skipped(s['skipped'])}"
        )
    return "\n".join(lines)
