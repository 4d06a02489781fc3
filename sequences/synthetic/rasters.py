"""North-up rasters over the town plane and cv2 polygon filling on them.

Town rasters are :class:`~sequences.satellite_map.TileGrid` s in the town frame
(east = x, north = y, metres): the centre of pixel (row r, col c) of an H x W
grid is at ``x = cx + (c - W/2 + 0.5) * mpp``, ``y = cy - (r - H/2 + 0.5) * mpp``.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

SHIFT_BITS = 4  # fixed-point fractional bits of the cv2 drawing calls
SHIFT_SCALE = float(1 << SHIFT_BITS)


def town_grid(size_m: float, metres_per_pixel: float, multiple_of: int = 1) -> TileGrid:
    """Grid whose north-west corner is (-size/2, +size/2), covering at least the town square.

    The pixel count is rounded up to a multiple of ``multiple_of`` (the extra
    pixels extend the raster east and south).
    """
    n = int(math.ceil(size_m / metres_per_pixel - 1e-6))
    n = int(math.ceil(n / multiple_of) * multiple_of)
    return TileGrid.from_north_west((-size_m / 2.0, size_m / 2.0), (n, n), metres_per_pixel)


def cv_points(grid: TileGrid, xy: np.ndarray) -> np.ndarray:
    """(K, 2) town points -> (K, 2) int32 fixed-point (col, row) for cv2 drawing with ``shift=SHIFT_BITS``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    cols, rows = grid.en_to_pixel(xy[:, 0], xy[:, 1])
    return np.round(np.stack([cols, rows], axis=1) * SHIFT_SCALE).astype(np.int32)


def fill_polygons(img: np.ndarray, grid: TileGrid, polys: list[np.ndarray], value: int | tuple[int, ...] | tuple[float, ...]) -> None:
    """Fill town-coordinate polygons (each (K, 2)) into a raster on ``grid``, one by one (union, not XOR)."""
    for p in polys:
        cv2.fillPoly(img, [cv_points(grid, p)], value, cv2.LINE_8, SHIFT_BITS)


def bilinear_sample(img: np.ndarray, grid: TileGrid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample of (H, W[, C]) ``img`` on ``grid`` at town points; clamps at the border."""
    cols, rows = grid.en_to_pixel(x, y)
    h, w = img.shape[:2]
    rows = np.clip(rows, 0.0, h - 1.0)
    cols = np.clip(cols, 0.0, w - 1.0)
    r0 = np.minimum(rows.astype(np.int64), h - 2) if h > 1 else np.zeros(rows.shape, np.int64)
    c0 = np.minimum(cols.astype(np.int64), w - 2) if w > 1 else np.zeros(cols.shape, np.int64)
    fr = (rows - r0).astype(np.float32)
    fc = (cols - c0).astype(np.float32)
    r1 = np.minimum(r0 + 1, h - 1)
    c1 = np.minimum(c0 + 1, w - 1)
    if img.ndim == 3:
        fr, fc = fr[:, None], fc[:, None]
    a = img[r0, c0].astype(np.float32)
    b = img[r0, c1].astype(np.float32)
    c = img[r1, c0].astype(np.float32)
    e = img[r1, c1].astype(np.float32)
    return (a * (1 - fc) + b * fc) * (1 - fr) + (c * (1 - fc) + e * fc) * fr
