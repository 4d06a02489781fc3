"""Open a satellite map by path: a GeoTIFF orthophoto, or a cross-view tile folder (``satmap/``) for one log."""

from __future__ import annotations

from pathlib import Path

from sequences.cross_view import tile_map_for_log
from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.kitti_raw import KittiRawLog
from sequences.satellite_map import GeoTiffMap, SatelliteMap


def open_map(path: Path, log: DriveLog) -> SatelliteMap:
    """A GeoTIFF orthophoto file, or a cross-view ``satmap/`` root holding this (KITTI raw) log's tiles."""
    path = Path(path)
    if path.is_file():
        return GeoTiffMap(path, log.local_frame)
    if path.is_dir() and not isinstance(log, KittiRawLog):
        raise DataError(path, f"a cross-view tile folder holds tiles per KITTI drive; {log.name} is not one (give a GeoTIFF map)")
    if path.is_dir():
        return tile_map_for_log(path, log)
    raise DataError(path, "map not found: expected a GeoTIFF file or a cross-view satmap/ folder")
