"""From drive logs and satellite maps to training and evaluation samples.

A sample is one frame: its ground image (resized, intrinsics following), its camera geometry, its
*prior* pose, and the north-up satellite tile centred on that prior. The ground truth is attached only
when asked for (evaluation); the training code never asks (see ``tests/localizer/test_training.py``).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from localizer.config import GeometryConfig
from sequences.cross_view import kitti_drive_dir, own_tile_maps, read_split_file
from sequences.drive_log import Frame
from sequences.errors import DataError
from sequences.geometry import wrap_angle_rad
from sequences.images import resize_rgb
from sequences.kitti_calib import scale_intrinsics
from sequences.kitti_raw import NOISY_OXTS, KittiRawLog, KittiRawOptions, find_drives
from sequences.satellite_map import GeoTiffMap, SatelliteMap, SatelliteTile, TileGrid

_log = logging.getLogger(__name__)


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
    tile = item.tile((prior[0], prior[1]), tile_px or geometry.satellite_px, geometry.satellite_mpp, frame.index)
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
    """A drive log and its satellite imagery: one map for every frame (a GeoTIFF), or each frame's own stored tile
    (the cross-view layout: a crop is cut from that tile alone, black beyond its edge, never from another frame's)."""

    log: KittiRawLog
    satellite: SatelliteMap | None  # the map of every frame; None with per-frame tiles
    area: int  # logs of one area (town) share a local frame; positions compare only within an area
    frame_tiles: dict[int, SatelliteMap] | None = None  # frame index -> its own tile (frames without one are absent)

    @property
    def tiles_may_reach_outside(self) -> bool:
        return self.frame_tiles is not None

    def map_for(self, index: int) -> SatelliteMap | None:
        """The imagery frame ``index`` is registered against, or None if it has none."""
        return self.satellite if self.frame_tiles is None else self.frame_tiles.get(index)

    def covers(self, grid: TileGrid, index: int) -> bool:
        """Whether frame ``index`` can be given ``grid``'s tile: inside the map, or (per-frame tiles) it has its own."""
        if self.frame_tiles is not None:
            return index in self.frame_tiles
        return self.satellite.covers(grid)

    def tile(self, centre_en: tuple[float, float], size_px: int, metres_per_pixel: float, index: int) -> SatelliteTile:
        satellite = self.map_for(index)
        if satellite is None:
            raise DataError(self.log.drive_dir, f"frame {index} ({self.log.image_path(index).stem}) has no satellite tile")
        return satellite.cut_tile(centre_en, size_px, metres_per_pixel, allow_outside=self.tiles_may_reach_outside)


def _area_kind(folder: Path) -> str:
    if (folder / "map" / "orthophoto.tif").is_file():
        return "town"
    if (folder / "satmap").is_dir():
        return "cross-view"
    raise FileNotFoundError(f"{folder}: expected a g2s synth town (map/orthophoto.tif) or KITTI raw with satmap/")


def _drive_options(geometry: GeometryConfig, source: str, prior_seed: int, area: int, k: int) -> KittiRawOptions:
    """How the k-th drive of an area is read: at the model's ground size, with a prior stream of its own."""
    seed = prior_seed * 1_000_000 + area * 1000 + k
    return KittiRawOptions(image_size_wh=tuple(geometry.ground_size_wh), prior=source, prior_seed=seed)


def _prior_source(prior: str, drive: Path) -> str:
    return ("file" if (drive / NOISY_OXTS).is_dir() else "uniform") if prior == "auto" else prior


def open_datasets(folders: list[Path], geometry: GeometryConfig, prior: str = "auto", prior_seed: int = 0) -> list[LogWithMap]:
    """Every drive of every folder, each with its satellite map; one folder is one area.

    A folder is either what ``g2s synth`` writes (``map/orthophoto.tif`` and ``raw/``) or a KITTI raw root
    with cross-view tiles (``[raw_data/]<date>/<drive>/`` and ``satmap/``; a frame is served by its own tile only,
    a drive without tiles is skipped). ``prior``: ``auto`` reads ``oxts_noisy/`` where it exists and otherwise draws
    the paper's uniform protocol; ``uniform`` (+-20 m, +-10 deg, from ``prior_seed``), ``gps`` (the GPS model) and
    ``file`` force one.
    """
    out: list[LogWithMap] = []
    for area, folder in enumerate(Path(f) for f in folders):
        kind = _area_kind(folder)
        if kind == "town":
            drives = find_drives(folder / "raw" if (folder / "raw").is_dir() else folder)
        else:
            drives = [d for d in find_drives(folder) if "satmap" not in d.parts]
        if not drives:
            raise FileNotFoundError(f"{folder}: no drives found")
        source = _prior_source(prior, drives[0])
        first = KittiRawLog(drives[0], _drive_options(geometry, source, prior_seed, area, 0))
        logs = [first] + [
            KittiRawLog(d, _drive_options(geometry, source, prior_seed, area, k), first.local_frame)
            for k, d in enumerate(drives[1:], start=1)
        ]
        if kind == "town":
            satellite = GeoTiffMap(folder / "map" / "orthophoto.tif", first.local_frame)
            out += [LogWithMap(log, satellite, area) for log in logs]
            continue
        for log in logs:
            tiles = own_tile_maps(folder / "satmap", log)
            if tiles:
                out.append(LogWithMap(log, None, area, tiles))
            else:
                _log.warning("%s: no satellite tiles under %s; drive skipped", log.name, folder / "satmap")
        if not any(item.area == area for item in out):
            raise DataError(folder / "satmap", "no drive of this root has satellite tiles")
    return out


@dataclass
class SplitFrames:
    """The frames a split file lists that are on disk with their own tiles, in the file's order, and what was skipped.

    ``entries`` holds (index into ``items``, frame index, the line's offsets or None) per usable line."""

    path: Path
    lines: int
    items: list[LogWithMap]
    entries: list[tuple[int, int, tuple[float, float, float] | None]]
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> number of lines
    drives_skipped: dict[str, str] = field(default_factory=dict)  # drive -> reason

    def as_dict(self) -> dict:
        return {
            "file": str(self.path),
            "lines": self.lines,
            "frames": len(self.entries),
            "skipped": dict(self.skipped),
            "drives": len({(item.log.name) for item in self.items}),
            "drives_skipped": dict(self.drives_skipped),
        }

    def describe(self) -> str:
        return (
            f"{self.path.name}: {self.lines} lines, {len(self.entries)} frames with their tiles; skipped {describe_skipped(self.skipped)}"
        )


SKIP_NO_DRIVE = "drive_not_on_disk"
SKIP_NO_TILES = "drive_without_tiles"
SKIP_NO_FRAME = "frame_not_in_drive"
SKIP_NO_TILE = "frame_without_tile"
SKIP_WORDS = {
    SKIP_NO_DRIVE: "whose drive is not on disk",
    SKIP_NO_TILES: "whose drive has no tiles",
    SKIP_NO_FRAME: "whose frame is missing from its drive",
    SKIP_NO_TILE: "whose frame has no tile",
}


def describe_skipped(skipped: dict[str, int]) -> str:
    """``{"frame_without_tile": 2, ...}`` -> "2 lines whose frame has no tile, ..." ("nothing" when none was)."""
    return ", ".join(f"{n} {'line' if n == 1 else 'lines'} {SKIP_WORDS[k]}" for k, n in skipped.items() if n) or "nothing"


def open_split(root: Path, split_file: Path, geometry: GeometryConfig, prior: str = "auto", prior_seed: int = 0) -> SplitFrames:
    """The frames of a cross-view split file under a KITTI root (``[raw_data/]<date>/<drive>/``, ``satmap/``).

    Exactly the listed frames, in order; a line whose drive, frame or tile is missing is skipped and counted, never
    an error and never served by another frame's tile. All drives share the first one's local frame (one area).
    ``prior`` as :func:`open_datasets` (the priors of lines without offsets)."""
    root = Path(root)
    if not (root / "satmap").is_dir():
        raise DataError(root, "no satmap/ folder: expected a KITTI root with cross-view tiles (raw_data/, satmap/)")
    lines = read_split_file(split_file)
    if not lines:
        raise DataError(split_file, "the split file lists no frames")
    skipped = {SKIP_NO_DRIVE: 0, SKIP_NO_TILES: 0, SKIP_NO_FRAME: 0, SKIP_NO_TILE: 0}
    drives_skipped: dict[str, str] = {}
    items: list[LogWithMap] = []
    item_of_drive: dict[tuple[str, str], int | None] = {}
    entries = []
    for line in lines:
        key = (line.date, line.drive)
        if key not in item_of_drive:
            item_of_drive[key] = None
            folder = kitti_drive_dir(root, line.date, line.drive)
            if folder is None:
                drives_skipped[line.drive] = "not on disk"
            else:
                local_frame = items[0].log.local_frame if items else None
                log = KittiRawLog(
                    folder, _drive_options(geometry, _prior_source(prior, folder), prior_seed, 0, len(item_of_drive) - 1), local_frame
                )
                tiles = own_tile_maps(root / "satmap", log)
                if tiles:
                    item_of_drive[key] = len(items)
                    items.append(LogWithMap(log, None, 0, tiles))
                else:
                    drives_skipped[line.drive] = "no tiles"
        k = item_of_drive[key]
        if k is None:
            skipped[SKIP_NO_DRIVE if drives_skipped[line.drive] == "not on disk" else SKIP_NO_TILES] += 1
            continue
        i = items[k].log.frame_index(line.frame)
        if i is None:
            skipped[SKIP_NO_FRAME] += 1
        elif items[k].map_for(i) is None:
            skipped[SKIP_NO_TILE] += 1
        else:
            entries.append((k, i, line.offsets))
    return SplitFrames(Path(split_file), len(lines), items, entries, skipped, drives_skipped)


class FrameIndex:
    """(log, frame) pairs over several logs, with each frame's prior position for batch drawing.

    Frames whose ``tile_px`` tile (at the configured m/px, around the prior) leaves the map, or that have no tile of
    their own, are left out. ``frames``: only these (log, frame) pairs, in this order (a split file's).
    """

    def __init__(self, logs: list[LogWithMap], geometry: GeometryConfig, tile_px: int, frames: list[tuple[int, int]] | None = None) -> None:
        self.logs = logs
        entries, positions, areas = [], [], []
        wanted = frames if frames is not None else [(k, i) for k, item in enumerate(logs) for i in range(len(item.log))]
        priors_of = {}
        for k, i in wanted:
            item = logs[k]
            if k not in priors_of:
                priors_of[k] = item.log.prior_poses()
                if priors_of[k] is None:
                    raise ValueError(f"{item.log.name}: no prior poses")
            p = priors_of[k][i]
            if not item.covers(TileGrid((p[0], p[1]), (tile_px, tile_px), geometry.satellite_mpp), i):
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
        protocol_offsets: tuple[float, float, float] | None = None,
        prior_range: tuple[float, float] = (20.0, 10.0),
    ) -> Sample:
        """Sample ``j``; ``protocol_offsets`` (in [-1, 1]) replace the frame's prior with one that far off its truth,
        in units of ``prior_range`` (metres, degrees), as the reader simulates a sensor (training per sample)."""
        k, i = self.entries[j]
        item = self.logs[k]
        frame = item.log[i]
        if protocol_offsets is not None:
            frame = dataclasses.replace(frame, prior=item.log.protocol_prior(i, protocol_offsets, *prior_range))
        return frame_to_sample(frame, item, geometry, tile_px, with_ground_truth, prior_offset)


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
