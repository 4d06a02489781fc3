"""Velodyne scans in KITTI's ``.bin`` format: float32 x, y, z, reflectance per point, in the lidar frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_bytes

#: More points than any one sweep of a spinning lidar holds (an HDL-64E gives about 120,000, a 128-beam sensor
#: some 260,000): a larger file is a concatenation or a corrupt write, refused before it is read into memory.
MAX_SCAN_POINTS = 4_000_000


def read_velodyne_bin(path: Path) -> np.ndarray:
    """-> (N, 4) float32 [x, y, z, reflectance] (metres, lidar frame)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_SCAN_POINTS * 16:
            raise DataError(
                path,
                f"velodyne scan of {size // 16:,} points; one sweep holds at most {MAX_SCAN_POINTS:,} "
                "(a concatenation of scans, or a corrupt file?)",
            )
        raw = np.fromfile(path, dtype=np.float32)
    except OSError as e:
        raise DataError(path, f"cannot read velodyne scan ({e.strerror})") from None
    if raw.size % 4:
        raise DataError(path, f"velodyne scan size {raw.size * 4} bytes is not a multiple of 16 (x, y, z, r float32)")
    points = raw.reshape(-1, 4)
    if not np.all(np.isfinite(points)):
        raise DataError(path, "velodyne scan holds NaN or infinite values")
    return points


def write_velodyne_bin(path: Path, points: np.ndarray) -> None:
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"write_velodyne_bin({path}): expected (N, 4) points, got {points.shape}")
    atomic_write_bytes(Path(path), points.tobytes())
