"""The cross-view KITTI layout: split files and per-frame satellite tiles.

On disk (the papers' loaders read it so): ``ROOT/raw_data/<date>/<drive>/`` (KITTI raw; the calibration in
``raw_data/<date>/``) and ``ROOT/satmap/<date>/<drive>/<frame>.png``: one north-up tile per listed frame, centred
on that frame's OXTS position, Google zoom 18 at scale 2 (0.1958 m/px at 49.015 deg N), 1280 px a side.

Split lines are ``<date>/<drive>/<frame>.png`` (training) or ``<date>/<drive>/<frame>.png dx dy dtheta``
(test: fixed offsets in [-1, 1] of the prior, in units of 20 m along the heading, 20 m across it and 10 deg).
Their signs are the loaders': the truth lies ``20 dx`` m ahead of the prior and ``20 dy`` m to its left in the
true heading's frame, measured at the camera, and its heading ``10 dtheta`` deg counter-clockwise of the prior's
(:func:`protocol_prior`; ``tests/sequences/test_cross_view.py`` follows a point through the loaders' image
transforms to check it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_text
from sequences.kitti_raw import KittiRawLog
from sequences.satellite_map import TileFolderMap

#: Web Mercator ground resolution at the equator for 256-px tiles at zoom 0 (metres per pixel).
WEB_MERCATOR_EQUATOR_MPP = 156543.03392
KITTI_TILE_ZOOM = 18
KITTI_TILE_SCALE = 2
KITTI_TILE_SIZE_PX = 1280  # stored tiles: Google Static Maps' 640 px at scale 2
#: The test files' units: 20 m of shift along and across the heading, 10 deg of rotation (the loaders' defaults).
PROTOCOL_SHIFT_M = 20.0
PROTOCOL_YAW_DEG = 10.0
SPLIT_NAMES = ("train", "test1", "test2")


def web_mercator_metres_per_pixel(lat_deg: float, zoom: int = KITTI_TILE_ZOOM, scale: int = KITTI_TILE_SCALE) -> float:
    """Ground resolution of a Web Mercator tile pixel at a latitude (0.1958 m/px at 49.015 deg N, zoom 18, scale 2)."""
    return WEB_MERCATOR_EQUATOR_MPP * float(np.cos(np.deg2rad(lat_deg))) / 2**zoom / scale


@dataclass(frozen=True)
class SplitEntry:
    date: str  # e.g. 2011_09_26
    drive: str  # e.g. 2011_09_26_drive_0001_sync
    frame: str  # e.g. 0000000000 (the image's stem)
    offsets: tuple[float, float, float] | None = None  # test files: (longitudinal, lateral, rotation) in [-1, 1]

    @property
    def relative_path(self) -> str:
        return f"{self.date}/{self.drive}/{self.frame}.png"


def read_split_file(path: Path) -> list[SplitEntry]:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise DataError(path, f"cannot read split file ({e.strerror})") from None
    entries = []
    for number, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens:
            continue
        where = f"{path}, line {number}"
        parts = tokens[0].split("/")
        if len(parts) != 3 or not parts[2].endswith(".png"):
            raise DataError(where, f"expected '<date>/<drive>/<frame>.png', got {tokens[0]!r}")
        offsets = None
        if len(tokens) == 4:
            try:
                offsets = tuple(float(t) for t in tokens[1:])  # type: ignore[assignment]
            except ValueError:
                raise DataError(where, "offsets must be three numbers") from None
        elif len(tokens) != 1:
            raise DataError(where, f"expected a path and optionally three offsets, found {len(tokens)} fields")
        entries.append(SplitEntry(parts[0], parts[1], parts[2][:-4], offsets))
    return entries


def write_split_file(path: Path, entries: list[SplitEntry]) -> Path:
    lines = []
    for e in entries:
        line = e.relative_path
        if e.offsets is not None:
            line += " " + " ".join(f"{v:.6f}" for v in e.offsets)
        lines.append(line)
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def resolve_split(split: str | Path, root: Path, splits_dir: Path | None = None) -> Path:
    """A split file: a path, or ``train``, ``test1``, ``test2`` as ``<name>_files.txt`` in ``splits_dir``, else in
    ``root`` or ``root/splits``; a DataError naming every place looked in when there is none."""
    name = str(split)
    if name not in SPLIT_NAMES:
        path = Path(split)
        if not path.is_file():
            raise DataError(path, f"split file not found (give a file, or one of {', '.join(SPLIT_NAMES)})")
        return path
    folders = [Path(splits_dir)] if splits_dir is not None else [Path(root), Path(root) / "splits"]
    for folder in folders:
        if (folder / f"{name}_files.txt").is_file():
            return folder / f"{name}_files.txt"
    looked = ", ".join(str(f / f"{name}_files.txt") for f in folders)
    raise DataError(Path(root), f"no '{name}' split file: looked for {looked} (or give --splits-dir)")


def kitti_drive_dir(root: Path, date: str, drive: str) -> Path | None:
    """The KITTI raw drive folder a split line names: ``ROOT/raw_data/<date>/<drive>`` or ``ROOT/<date>/<drive>``."""
    for candidate in (Path(root) / "raw_data" / date / drive, Path(root) / date / drive):
        if candidate.is_dir():
            return candidate
    return None


def tile_path(satmap_root: Path, date: str, drive: str, frame: str) -> Path:
    return Path(satmap_root) / date / drive / f"{frame}.png"


def _stored_tiles(satmap_root: Path, log: KittiRawLog) -> dict[int, tuple[Path, tuple[float, float], float]]:
    """Frame index -> (path, centre east/north, m/px) of each frame's own tile, centred on its OXTS position at the
    Web Mercator resolution of its latitude; frames without a tile are absent."""
    date = log.drive_dir.parent.name
    tiles = {}
    for i in range(len(log)):
        path = tile_path(satmap_root, date, log.name, log.image_path(i).stem)
        if path.is_file():
            lat, lon = log.oxts_values[i, 0], log.oxts_values[i, 1]
            east, north = log.local_frame.to_local(lat, lon)
            tiles[i] = (path, (float(east), float(north)), web_mercator_metres_per_pixel(lat))
    return tiles


def tile_map_for_log(satmap_root: Path, log: KittiRawLog) -> TileFolderMap:
    """All the per-frame tiles of a KITTI raw log as one :class:`SatelliteMap` in the log's local frame (a request
    is served from the nearest stored tile that covers it): the map ``g2s refine`` reads."""
    tiles = list(_stored_tiles(satmap_root, log).values())
    if not tiles:
        raise DataError(Path(satmap_root) / log.drive_dir.parent.name / log.name, "no satellite tiles for this drive")
    return TileFolderMap(tiles, log.local_frame, name=str(Path(satmap_root) / log.drive_dir.parent.name / log.name))


def own_tile_maps(satmap_root: Path, log: KittiRawLog) -> dict[int, TileFolderMap]:
    """Frame index -> a map of that frame's own tile alone (the protocol's: never another frame's tile; beyond its
    edge a crop is black). Frames without a tile are absent; a drive without tiles gives an empty dict."""
    return {i: TileFolderMap([tile], log.local_frame, name=str(tile[0])) for i, tile in _stored_tiles(satmap_root, log).items()}


def camera_offset_body_m(T_cam_body: np.ndarray) -> np.ndarray:
    """(2,) the camera centre's ground position in the body frame (x forward, y left), metres."""
    return np.linalg.inv(np.asarray(T_cam_body, dtype=np.float64))[:2, 3]


def protocol_prior(
    ground_truth: np.ndarray,
    offsets: tuple[float, float, float],
    camera_body_m: np.ndarray,
    shift_m: float = PROTOCOL_SHIFT_M,
    yaw_deg: float = PROTOCOL_YAW_DEG,
) -> np.ndarray:
    """(3,) the body prior [x_m, y_m, yaw_rad] a test line's offsets (dx, dy, dtheta) give a frame whose true body
    pose is ``ground_truth`` (3,).

    Applied about the camera, as the loaders apply them: the prior's camera lies ``shift_m * dx`` m behind and
    ``shift_m * dy`` m to the right of the true camera (in the true heading's frame) and the prior's heading is
    ``yaw_deg * dtheta`` deg clockwise of the truth; the body prior is that camera pose moved back by the camera's
    place on the body (``camera_body_m``, (2,) x forward, y left)."""
    x, y, yaw = (float(v) for v in ground_truth)
    dx, dy, dtheta = (float(v) for v in offsets)
    c, s = np.cos(yaw), np.sin(yaw)
    cam_x = x + c * camera_body_m[0] - s * camera_body_m[1]
    cam_y = y + s * camera_body_m[0] + c * camera_body_m[1]
    along, across = -shift_m * dx, -shift_m * dy
    prior_cam_x, prior_cam_y = cam_x + c * along - s * across, cam_y + s * along + c * across
    prior_yaw = yaw - np.deg2rad(yaw_deg * dtheta)
    cp, sp = np.cos(prior_yaw), np.sin(prior_yaw)
    body_x = prior_cam_x - (cp * camera_body_m[0] - sp * camera_body_m[1])
    body_y = prior_cam_y - (sp * camera_body_m[0] + cp * camera_body_m[1])
    return np.array([body_x, body_y, float(np.arctan2(np.sin(prior_yaw), np.cos(prior_yaw)))])
