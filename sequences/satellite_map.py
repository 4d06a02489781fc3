"""Satellite maps: anything that cuts a north-up tile around an east/north centre and says where its pixels are.

:class:`TileGrid` is the one place where tile pixels and local metres convert. A tile of H x W pixels at
``metres_per_pixel`` centred on (east, north) puts the centre of pixel (row r, col c) at

    east  = centre_east  + (c - W / 2 + 0.5) * metres_per_pixel
    north = centre_north - (r - H / 2 + 0.5) * metres_per_pixel      (rows grow southwards)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sequences.errors import DataError
from sequences.geotiff import Georeference, check_pixels, check_readable, georeference_of, open_raster, read_window
from sequences.images import read_rgb
from sequences.local_frame import LocalFrame


@dataclass(frozen=True)
class TileGrid:
    """The metric grid of a north-up tile in the local frame."""

    centre_en: tuple[float, float]  # (east_m, north_m) of the tile centre
    size_hw: tuple[int, int]  # (height, width) in pixels
    metres_per_pixel: float

    def pixel_to_en(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (centres at integers) -> (east_m, north_m)."""
        h, w = self.size_hw
        east = self.centre_en[0] + (np.asarray(col, np.float64) - w / 2 + 0.5) * self.metres_per_pixel
        north = self.centre_en[1] - (np.asarray(row, np.float64) - h / 2 + 0.5) * self.metres_per_pixel
        return east, north

    def en_to_pixel(self, east_m: np.ndarray, north_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(east_m, north_m) -> pixel coordinates (col, row), centres at integers."""
        h, w = self.size_hw
        col = (np.asarray(east_m, np.float64) - self.centre_en[0]) / self.metres_per_pixel + w / 2 - 0.5
        row = -(np.asarray(north_m, np.float64) - self.centre_en[1]) / self.metres_per_pixel + h / 2 - 0.5
        return col, row

    def affine_en_from_pixel(self) -> np.ndarray:
        """(2, 3) A with [east, north] = A @ [col, row, 1]."""
        h, w = self.size_hw
        m = self.metres_per_pixel
        return np.array([[m, 0.0, self.centre_en[0] + (0.5 - w / 2) * m], [0.0, -m, self.centre_en[1] - (0.5 - h / 2) * m]])

    def corners_en(self) -> np.ndarray:
        """(4, 2) east/north of the tile's outer corners."""
        h, w = self.size_hw
        col = np.array([-0.5, w - 0.5, w - 0.5, -0.5])
        row = np.array([-0.5, -0.5, h - 0.5, h - 0.5])
        return np.stack(self.pixel_to_en(col, row), axis=1)

    @classmethod
    def from_north_west(cls, corner_en: tuple[float, float], size_hw: tuple[int, int], metres_per_pixel: float) -> TileGrid:
        """The grid whose outer north-west corner (west edge, north edge) is ``corner_en`` (east_m, north_m)."""
        h, w = int(size_hw[0]), int(size_hw[1])
        mpp = float(metres_per_pixel)
        centre = (corner_en[0] + w * mpp / 2, corner_en[1] - h * mpp / 2)
        return cls((float(centre[0]), float(centre[1])), (h, w), mpp)

    def coarser(self, factor: int) -> TileGrid:
        """The same extent and centre with ``factor`` times larger pixels; ``factor`` must divide both sizes."""
        h, w = self.size_hw
        if factor < 1 or h % factor or w % factor:
            raise ValueError(f"factor {factor} does not divide the grid size {self.size_hw}")
        return TileGrid(self.centre_en, (h // factor, w // factor), self.metres_per_pixel * factor)

    def en_to_index(self, east_m: np.ndarray, north_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(east_m, north_m) -> int64 (col, row) of the pixel containing each point, clipped into the grid.

        A point on the edge between two pixels belongs to the one east / south of it.
        """
        col, row = self.en_to_pixel(east_m, north_m)
        h, w = self.size_hw
        c = np.clip(np.floor(col + 0.5), 0, w - 1).astype(np.int64)
        r = np.clip(np.floor(row + 0.5), 0, h - 1).astype(np.int64)
        return c, r

    def resample_affine_from(self, src: TileGrid, row_offset_px: int = 0) -> np.ndarray:
        """(2, 3) M with [src col, src row] = M @ [col, row - row_offset_px, 1] for this grid's pixels.

        Both grids are north-up in the same metric frame. Pass M to ``cv2.warpAffine`` with
        ``cv2.WARP_INVERSE_MAP`` to resample an image on ``src`` onto this grid (or, with
        ``row_offset_px``, onto the strip of this grid starting at that row).
        """
        k = self.metres_per_pixel / src.metres_per_pixel
        h, w = self.size_hw
        src_h, src_w = src.size_hw
        bx = (self.centre_en[0] - src.centre_en[0]) / src.metres_per_pixel + (0.5 - w / 2) * k + src_w / 2 - 0.5
        by = (src.centre_en[1] - self.centre_en[1]) / src.metres_per_pixel + (0.5 - h / 2) * k + src_h / 2 - 0.5 + k * row_offset_px
        return np.array([[k, 0.0, bx], [0.0, k, by]], dtype=np.float64)


@dataclass(frozen=True)
class SatelliteTile:
    image: np.ndarray  # (H, W, 3) uint8 RGB, north up
    grid: TileGrid


def warp_to_tile(source: np.ndarray, src_px_from_en: np.ndarray, grid: TileGrid) -> np.ndarray:
    """Resample ``source`` onto ``grid``.

    ``src_px_from_en`` (2, 3) maps local (east, north) to continuous source raster coordinates (corner
    convention: pixel (r, c) covers [c, c + 1) x [r, r + 1)). Bilinear, with area pre-smoothing when the
    tile is much coarser than the source.
    """
    A = np.vstack([src_px_from_en, [0, 0, 1]]) @ np.vstack([grid.affine_en_from_pixel(), [0, 0, 1]])
    A[:2, 2] -= 0.5  # continuous corner coordinates -> OpenCV's pixel-centre coordinates
    scale = float(np.sqrt(abs(np.linalg.det(A[:2, :2]))))  # source pixels per tile pixel
    if scale > 1.5:
        sigma = 0.5 * np.sqrt(scale * scale - 1.0)
        k = int(2 * np.ceil(3 * sigma) + 1)
        # Blur only the source window the tile reads from.
        h, w = grid.size_hw
        corners = A[:2] @ np.array([[0, w, w, 0], [0, 0, h, h], [1, 1, 1, 1]], dtype=np.float64)
        pad = k + 2
        c0, r0 = (int(max(np.floor(corners[i].min()) - pad, 0)) for i in (0, 1))
        c1 = int(min(np.ceil(corners[0].max()) + pad, source.shape[1]))
        r1 = int(min(np.ceil(corners[1].max()) + pad, source.shape[0]))
        source = cv2.GaussianBlur(source[r0:r1, c0:c1], (k, k), sigma)
        A[0, 2] -= c0
        A[1, 2] -= r0
    h, w = grid.size_hw
    return cv2.warpAffine(source, A[:2], (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT)


class SatelliteMap(ABC):
    """A north-up satellite image source in a log's local frame."""

    local_frame: LocalFrame
    name: str

    @abstractmethod
    def cut_tile(
        self,
        centre_en: tuple[float, float],
        size_px: int | tuple[int, int],
        metres_per_pixel: float,
        allow_outside: bool = False,
    ) -> SatelliteTile:
        """A north-up tile centred on ``centre_en`` (local east/north metres); ``size_px`` is S or (H, W).

        A tile reaching outside the map is an error, unless ``allow_outside``: then the pixels the map does
        not cover are black (the cross-view KITTI protocol crops shifted tiles this way).
        """

    @abstractmethod
    def covers(self, grid: TileGrid) -> bool:
        """Whether the whole tile lies inside the map."""


def _size_hw(size_px: int | tuple[int, int]) -> tuple[int, int]:
    return (int(size_px), int(size_px)) if np.isscalar(size_px) else (int(size_px[0]), int(size_px[1]))


class GeoTiffMap(SatelliteMap):
    """A georeferenced orthophoto in any CRS GDAL reads, cut into local-frame tiles through pyproj.

    Pixels are read per tile (a window of the file, from an overview where the tile is coarser than the map
    and the file has one), so memory does not grow with the map. The local -> raster mapping is fitted as an
    affine on a grid of exactly transformed control points over each tile (the residual over a 100 m tile is
    far below a millimetre); tiles whose fit is worse than ``max_affine_error_px`` are refused rather than
    silently misplaced.
    """

    def __init__(self, path: Path, local_frame: LocalFrame, max_affine_error_px: float = 0.05) -> None:
        self.path = Path(path)
        self.name = self.path.name
        self.local_frame = local_frame
        with open_raster(self.path) as dataset:
            self.georeference: Georeference = georeference_of(dataset, self.path)
            self._bands = check_pixels(dataset, self.path)
            check_readable(dataset, self.path)
            self._size_hw = (int(dataset.height), int(dataset.width))
            self.overview_factors: list[int] = list(dataset.overviews(1))
        self._dataset = None
        self._to_crs = local_frame.transformer_to(self.georeference.crs)
        self.max_affine_error_px = max_affine_error_px

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_dataset"] = None  # an open GDAL dataset does not pickle: a worker opens its own
        return state

    def _open(self):
        if self._dataset is None:
            self._dataset = open_raster(self.path)
        return self._dataset

    @property
    def size_hw(self) -> tuple[int, int]:
        return self._size_hw

    def read_pixels(self) -> np.ndarray:
        """The whole raster, (H, W, 3) uint8 RGB: for a small map only."""
        h, w = self._size_hw
        return read_window(self._open(), self.path, self._bands, (0, 0, w, h))

    def en_to_raster_px(self, east_m: np.ndarray, north_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Local (east, north) -> continuous raster coordinates (col, row), exactly through pyproj."""
        x, y = self._to_crs.transform(np.asarray(east_m, np.float64), np.asarray(north_m, np.float64))
        return self.georeference.crs_to_px(x, y)

    def raster_px_to_en(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous raster coordinates -> local (east, north)."""
        x, y = self.georeference.px_to_crs(col, row)
        east, north = self._to_crs.transform(x, y, direction="INVERSE")
        return np.asarray(east), np.asarray(north)

    def extent_m(self) -> tuple[float, float]:
        """(width, height) of the raster in local metres, along its top and left edges."""
        corners = self.bounds_en()
        return float(np.hypot(*(corners[1] - corners[0]))), float(np.hypot(*(corners[3] - corners[0])))

    def bounds_en(self) -> np.ndarray:
        """(4, 2) local east/north of the raster's outer corners (top-left, top-right, bottom-right, bottom-left)."""
        h, w = self.size_hw
        return np.stack(self.raster_px_to_en(np.array([0.0, w, w, 0.0]), np.array([0.0, 0.0, h, h])), axis=1)

    def _fit_affine(self, grid: TileGrid) -> np.ndarray:
        h, w = grid.size_hw
        cols, rows = np.meshgrid(np.linspace(-0.5, w - 0.5, 5), np.linspace(-0.5, h - 0.5, 5))
        east, north = grid.pixel_to_en(cols.ravel(), rows.ravel())
        src_col, src_row = self.en_to_raster_px(east, north)
        design = np.stack([east, north, np.ones_like(east)], axis=1)
        coef, *_ = np.linalg.lstsq(design, np.stack([src_col, src_row], axis=1), rcond=None)
        residual = np.abs(design @ coef - np.stack([src_col, src_row], axis=1)).max()
        if residual > self.max_affine_error_px:
            raise DataError(self.path, f"tile of {h}x{w} px too large for an affine fit ({residual:.3f} px error)")
        return coef.T

    def covers(self, grid: TileGrid) -> bool:
        corners = grid.corners_en()
        col, row = self.en_to_raster_px(corners[:, 0], corners[:, 1])
        h, w = self.size_hw
        tol = 1e-6
        return bool(np.all((col >= -tol) & (col <= w + tol) & (row >= -tol) & (row <= h + tol)))

    def cut_tile(self, centre_en, size_px, metres_per_pixel, allow_outside: bool = False) -> SatelliteTile:
        grid = TileGrid((float(centre_en[0]), float(centre_en[1])), _size_hw(size_px), float(metres_per_pixel))
        if not allow_outside and not self.covers(grid):
            raise DataError(
                self.path,
                f"a {grid.size_hw[1]}x{grid.size_hw[0]} px tile at {metres_per_pixel} m/px centred on "
                f"east {centre_en[0]:.1f} m, north {centre_en[1]:.1f} m extends outside the map",
            )
        A = self._fit_affine(grid)  # raster corner coordinates from local (east, north)
        window, decimation = self._window_for(A, grid)
        if window is None:  # wholly outside the map
            return SatelliteTile(np.zeros(grid.size_hw + (3,), np.uint8), grid)
        c0, r0, w, h = window
        pixels = read_window(self._open(), self.path, self._bands, window, decimation)
        A_window = A.copy()
        A_window[:, 2] -= (c0, r0)
        A_window[0] *= pixels.shape[1] / w  # window corner coordinates -> read-pixel corner coordinates
        A_window[1] *= pixels.shape[0] / h
        return SatelliteTile(warp_to_tile(pixels, A_window, grid), grid)

    def _window_for(self, A_px_from_en: np.ndarray, grid: TileGrid) -> tuple[tuple[int, int, int, int] | None, int]:
        """The raster window (col0, row0, width, height) a tile reads, clipped to the raster, and the decimation
        that brings the raster to at most twice the tile's resolution."""
        corners = grid.corners_en()
        cols, rows = A_px_from_en @ np.vstack([corners.T, np.ones(4)])
        scale = float(np.sqrt(abs(np.linalg.det(A_px_from_en[:, :2])))) * grid.metres_per_pixel  # raster px per tile px
        decimation = max(1, int(scale // 2))
        pad = 4 + 4 * int(np.ceil(scale))  # the bilinear taps and the anti-aliasing blur reach this far
        h, w = self.size_hw
        c0, r0 = max(int(np.floor(cols.min())) - pad, 0), max(int(np.floor(rows.min())) - pad, 0)
        c1, r1 = min(int(np.ceil(cols.max())) + pad, w), min(int(np.ceil(rows.max())) + pad, h)
        if c1 <= c0 or r1 <= r0:
            return None, decimation
        return (c0, r0, c1 - c0, r1 - r0), decimation


class TileFolderMap(SatelliteMap):
    """Per-frame tiles (the cross-view KITTI layout): each a north-up square centred on a known position.

    A request is served from the stored tile whose centre is nearest, if it covers the request.
    ``tiles`` holds (path, centre_en, metres_per_pixel) per stored tile; the images are read on demand.
    """

    def __init__(self, tiles: list[tuple[Path, tuple[float, float], float]], local_frame: LocalFrame, name: str) -> None:
        if not tiles:
            raise DataError(name, "no satellite tiles")
        self.tiles = tiles
        self.local_frame = local_frame
        self.name = name
        self._centres = np.array([c for _, c, _ in tiles], dtype=np.float64)
        self._sizes: dict[int, tuple[int, int]] = {}

    def _stored_grid(self, k: int) -> TileGrid:
        path, centre, mpp = self.tiles[k]
        if k not in self._sizes:
            self._sizes[k] = read_rgb(path).shape[:2]
        return TileGrid(centre, self._sizes[k], mpp)

    def _nearest_covering(self, grid: TileGrid) -> int | None:
        order = np.argsort(np.hypot(*(self._centres - np.asarray(grid.centre_en)).T))
        for k in order[:8]:
            stored = self._stored_grid(int(k))
            lo, hi = stored.corners_en().min(0), stored.corners_en().max(0)
            corners = grid.corners_en()
            if np.all(corners >= lo - 1e-6) and np.all(corners <= hi + 1e-6):
                return int(k)
        return None

    def covers(self, grid: TileGrid) -> bool:
        return self._nearest_covering(grid) is not None

    def cut_tile(self, centre_en, size_px, metres_per_pixel, allow_outside: bool = False) -> SatelliteTile:
        grid = TileGrid((float(centre_en[0]), float(centre_en[1])), _size_hw(size_px), float(metres_per_pixel))
        k = self._nearest_covering(grid)
        if k is None and allow_outside:
            k = int(np.argmin(np.hypot(*(self._centres - np.asarray(grid.centre_en)).T)))
        if k is None:
            raise DataError(
                self.name,
                f"no stored tile covers a {grid.size_hw[1]}x{grid.size_hw[0]} px tile at {metres_per_pixel} m/px "
                f"centred on east {centre_en[0]:.1f} m, north {centre_en[1]:.1f} m",
            )
        stored = self._stored_grid(k)
        image = read_rgb(self.tiles[k][0])
        # Source pixel corner coordinates from (east, north): invert the stored tile's pixel -> en affine.
        A = np.vstack([stored.affine_en_from_pixel(), [0, 0, 1]])
        A_px_from_en = np.linalg.inv(A)[:2]
        A_px_from_en[:, 2] += 0.5  # pixel-centre coordinates -> corner convention expected by warp_to_tile
        return SatelliteTile(warp_to_tile(image, A_px_from_en, grid), grid)
