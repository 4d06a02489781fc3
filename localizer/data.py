"""From drive logs and satellite maps to training and evaluation samples.

A sample is one frame: its ground image (resized, intrinsics following), its camera geometry, its
*prior* pose, and the north-up satellite tile centred on that prior. The ground truth is attached only
when asked for (evaluation); the training code never asks (see ``tests/localizer/test_training.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from localizer.config import GeometryConfig
from sequences.cross_view import tile_map_for_log
from sequences.drive_log import Frame
from sequences.geometry import wrap_angle_rad
from sequences.images import resize_rgb
from sequences.kitti_calib import scale_intrinsics
from sequences.kitti_raw import NOISY_OXTS, KittiRawLog, KittiRawOptions, find_drives
from sequences.satellite_map import GeoTiffMap, SatelliteMap, SatelliteTile, TileGrid


@dataclass
class Sample:
    """One frame, as tensors. Shapes for one sample; a batch adds a leading B."""

    ground: torch.Tensor  # (3, H, W) float in [0, 1]
    K: torch.Tensor  # (3, 3) intrinsics of ``ground``
    T_cam_body: torch.Tensor  # (4, 4)
    body_height_m: torch.Tensor  # () body origin above the road
    prior: torch.Tensor  # (3,) x, y, yaw of the prior in the local frame (the tile's centre and the query heading)
    satellite: torch.Tensor  # (3, S, S) float in [0, 1], north up, centred on the prior
    ground_truth: torch.Tensor | None = None  # (3,) only for evaluation


def body_height_m(frame: Frame) -> float:
    """Height of the body origin above the road, from the camera's height and its place on the body."""
    return float(frame.camera_height_m - np.linalg.inv(frame.T_cam_body)[2, 3])


def ground_at_model_size(frame: Frame, geometry: GeometryConfig) -> tuple[np.ndarray, np.ndarray]:
    """The frame's image resized to the model's ground size, (H, W, 3) uint8, and its (3, 3) intrinsics."""
    if frame.image_size_wh == tuple(geometry.ground_size_wh):
        return frame.image, frame.K
    size = tuple(geometry.ground_size_wh)
    return resize_rgb(frame.image, size), scale_intrinsics(frame.K, frame.image_size_wh, size)


def frame_to_sample(
    frame: Frame,
    item: LogWithMap,
    geometry: GeometryConfig,
    tile_px: int | None = None,
    with_ground_truth: bool = False,
    prior_offset: np.ndarray | None = None,
) -> Sample:
    """Tensors for one frame; ``tile_px`` cuts a larger tile (the rotation stage's pseudo pairs need margin).

    ``prior_offset`` (3,) (east m, north m, yaw rad) moves the sample's prior, its tile's centre and query
    heading, off the frame's own prior (training on tiles as far off as a deployment prior)."""
    if frame.prior is None:
        raise ValueError(f"frame {frame.index}: no prior pose; the localizer refines a prior")
    image, K = ground_at_model_size(frame, geometry)
    prior = frame.prior.as_array()
    if prior_offset is not None:
        prior = prior + np.asarray(prior_offset, dtype=prior.dtype)
        prior[2] = wrap_angle_rad(prior[2])
    tile = item.tile((prior[0], prior[1]), tile_px or geometry.satellite_px, geometry.satellite_mpp)
    gt = None
    if with_ground_truth:
        if frame.ground_truth is None:
            raise ValueError(f"frame {frame.index}: evaluation needs a ground-truth pose")
        gt = torch.from_numpy(frame.ground_truth.as_array()).float()
    return Sample(
        ground=torch.from_numpy(image).permute(2, 0, 1).float() / 255.0,
        K=torch.from_numpy(K).float(),
        T_cam_body=torch.from_numpy(frame.T_cam_body).float(),
        body_height_m=torch.tensor(body_height_m(frame)),
        prior=torch.from_numpy(prior).float(),
        satellite=torch.from_numpy(tile.image).permute(2, 0, 1).float() / 255.0,
        ground_truth=gt,
    )


def collate(samples: list[Sample]) -> Sample:
    """Stack samples into a batch."""
    gts = [s.ground_truth for s in samples]
    return Sample(
        ground=torch.stack([s.ground for s in samples]),
        K=torch.stack([s.K for s in samples]),
        T_cam_body=torch.stack([s.T_cam_body for s in samples]),
        body_height_m=torch.stack([s.body_height_m for s in samples]),
        prior=torch.stack([s.prior for s in samples]),
        satellite=torch.stack([s.satellite for s in samples]),
        ground_truth=torch.stack(gts) if all(g is not None for g in gts) else None,
    )


@dataclass(frozen=True)
class LogWithMap:
    log: KittiRawLog
    satellite: SatelliteMap
    area: int  # logs of one area (town) share a local frame; positions compare only within an area
    tiles_may_reach_outside: bool = False  # per-frame tiles: a tile around the prior is partly black

    def covers(self, grid: TileGrid) -> bool:
        return self.tiles_may_reach_outside or self.satellite.covers(grid)

    def tile(self, centre_en: tuple[float, float], size_px: int, metres_per_pixel: float) -> SatelliteTile:
        return self.satellite.cut_tile(centre_en, size_px, metres_per_pixel, allow_outside=self.tiles_may_reach_outside)


def open_datasets(folders: list[Path], geometry: GeometryConfig, prior: str = "auto", prior_seed: int = 0) -> list[LogWithMap]:
    """Every drive of every folder, each with its satellite map; one folder is one area.

    A folder is either what ``g2s synth`` writes (``map/orthophoto.tif`` and ``raw/``) or a KITTI raw root
    with cross-view tiles (``<date>/<drive>/`` and ``satmap/``; tiles around a prior are black where the
    stored tile ends). ``prior``: ``auto`` reads ``oxts_noisy/`` where it exists and otherwise draws the
    paper's uniform protocol; ``uniform`` (+-20 m, +-10 deg, from ``prior_seed``) and ``file`` force one.
    """
    out: list[LogWithMap] = []
    for area, folder in enumerate(Path(f) for f in folders):
        ortho = folder / "map" / "orthophoto.tif"
        if ortho.is_file():
            drives = find_drives(folder / "raw" if (folder / "raw").is_dir() else folder)
        elif (folder / "satmap").is_dir():
            drives = [d for d in find_drives(folder) if "satmap" not in d.parts]
        else:
            raise FileNotFoundError(f"{folder}: expected a g2s synth town (map/orthophoto.tif) or KITTI raw with satmap/")
        if not drives:
            raise FileNotFoundError(f"{folder}: no drives found")
        source = prior
        if source == "auto":
            source = "file" if (drives[0] / NOISY_OXTS).is_dir() else "uniform"

        def options(k: int, area: int = area, source: str = source) -> KittiRawOptions:  # a prior stream per drive
            seed = prior_seed * 1_000_000 + area * 1000 + k
            return KittiRawOptions(image_size_wh=tuple(geometry.ground_size_wh), prior=source, prior_seed=seed)

        first = KittiRawLog(drives[0], options(0))
        logs = [first] + [KittiRawLog(d, options(k), first.local_frame) for k, d in enumerate(drives[1:], start=1)]
        if ortho.is_file():
            satellite = GeoTiffMap(ortho, first.local_frame)
            out += [LogWithMap(log, satellite, area) for log in logs]
        else:
            out += [LogWithMap(log, tile_map_for_log(folder / "satmap", log), area, True) for log in logs]
    return out


class FrameIndex:
    """(log, frame) pairs over several logs, with each frame's prior position for batch drawing.

    Frames whose ``tile_px`` tile (at the configured m/px, around the prior) leaves the map are left out.
    """

    def __init__(self, logs: list[LogWithMap], geometry: GeometryConfig, tile_px: int) -> None:
        self.logs = logs
        entries, positions, areas = [], [], []
        for k, item in enumerate(logs):
            priors = item.log.prior_poses()
            if priors is None:
                raise ValueError(f"{item.log.name}: no prior poses")
            for i, p in enumerate(priors):
                if not item.covers(TileGrid((p[0], p[1]), (tile_px, tile_px), geometry.satellite_mpp)):
                    continue
                entries.append((k, i))
                positions.append(p[:2])
                areas.append(item.area)
        self.entries = entries
        self.positions = np.asarray(positions).reshape(-1, 2)
        self.areas = np.asarray(areas)

    def __len__(self) -> int:
        return len(self.entries)

    def sample(
        self,
        j: int,
        geometry: GeometryConfig,
        tile_px: int | None = None,
        with_ground_truth: bool = False,
        prior_offset: np.ndarray | None = None,
    ) -> Sample:
        k, i = self.entries[j]
        item = self.logs[k]
        return frame_to_sample(item.log[i], item, geometry, tile_px, with_ground_truth, prior_offset)


def draw_separated_batches(
    positions: np.ndarray, batch_size: int, min_distance_m: float, rng: np.random.Generator, groups: np.ndarray | None = None
) -> list[list[int]]:
    """An epoch of batches whose members lie at least ``min_distance_m`` apart (by their prior positions).

    A batch holds frames of one group (area) only: negatives from another town would differ by its palette
    and architecture, a shortcut that teaches the network nothing about where the camera is. Frames are
    visited in a random order; each joins the first open batch of its group it is far enough from.
    Batches that cannot be filled are dropped.
    """
    order = rng.permutation(len(positions))
    groups = np.zeros(len(positions), dtype=int) if groups is None else np.asarray(groups)
    open_batches: dict[int, list[list[int]]] = {}
    full: list[list[int]] = []
    for j in order:
        candidates = open_batches.setdefault(int(groups[j]), [])
        for batch in candidates:
            if np.all(np.hypot(*(positions[batch] - positions[j]).T) >= min_distance_m):
                batch.append(int(j))
                if len(batch) == batch_size:
                    full.append(batch)
                    candidates.remove(batch)
                break
        else:
            if len(candidates) < 4 * batch_size:
                candidates.append([int(j)])
    return full
