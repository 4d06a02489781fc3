"""The cross-view KITTI layout: split files and per-frame satellite tiles.

Split lines are ``<date>/<drive>/<frame>.png`` (training) or ``<date>/<drive>/<frame>.png dx dy dtheta``
(test: fixed offsets in [-1, 1]: longitudinal and lateral shift in units of 20 m, rotation in units of
10 deg). Tiles are ``satmap/<date>/<drive>/<frame>.png``: 512 px, Google zoom 18 at scale 2, centred on
the frame's OXTS position, north up.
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
KITTI_TILE_SIZE_PX = 512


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


def tile_path(satmap_root: Path, date: str, drive: str, frame: str) -> Path:
    return Path(satmap_root) / date / drive / f"{frame}.png"


def tile_map_for_log(satmap_root: Path, log: KittiRawLog) -> TileFolderMap:
    """The per-frame tiles of a KITTI raw log as a :class:`SatelliteMap` in the log's local frame.

    Each tile is centred on its frame's OXTS position, at the Web Mercator resolution of its latitude.
    """
    date = log.drive_dir.parent.name
    tiles = []
    for i in range(len(log)):
        stem = log.image_path(i).stem
        path = tile_path(satmap_root, date, log.name, stem)
        if not path.is_file():
            continue
        lat, lon = log.oxts_values[i, 0], log.oxts_values[i, 1]
        east, north = log.local_frame.to_local(lat, lon)
        tiles.append((path, (float(east), float(north)), web_mercator_metres_per_pixel(lat)))
    if not tiles:
        raise DataError(Path(satmap_root) / date / log.name, "no satellite tiles for this drive")
    return TileFolderMap(tiles, log.local_frame, name=str(Path(satmap_root) / date / log.name))
