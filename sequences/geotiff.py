"""GeoTIFF orthophotos through rasterio (GDAL): any CRS GDAL reads (EPSG codes, WKT, PROJ), Cloud-Optimized
GeoTIFFs and their overviews, windowed reads, so a map of any size is read a tile at a time.

Continuous raster coordinates put (0, 0) at the top-left *corner* of the top-left pixel; the centre of
pixel (row r, col c) is at (c + 0.5, r + 0.5). ``affine_crs_from_px`` maps [col, row, 1] to the CRS's
(x, y) whatever raster type (PixelIsArea or PixelIsPoint) the file declares: GDAL reads the declaration.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from pyproj import CRS
from pyproj.exceptions import CRSError
from rasterio.enums import Resampling
from rasterio.errors import NotGeoreferencedWarning, RasterioError
from rasterio.transform import Affine
from rasterio.windows import Window

from sequences.errors import DataError
from sequences.files import atomic_write

#: GDAL's block cache while g2s reads a map (its default, 5 % of RAM, would hold a city's map after one pass).
BLOCK_CACHE_MB = 64


@dataclass(frozen=True)
class Georeference:
    """Where a raster's pixels are: its CRS and the affine map from continuous pixel coordinates to it."""

    crs: CRS
    affine_crs_from_px: np.ndarray  # (2, 3): [x, y] = A @ [col, row, 1]

    def px_to_crs(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A = self.affine_crs_from_px
        col, row = np.asarray(col, np.float64), np.asarray(row, np.float64)
        return A[0, 0] * col + A[0, 1] * row + A[0, 2], A[1, 0] * col + A[1, 1] * row + A[1, 2]

    def crs_to_px(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A = np.vstack([self.affine_crs_from_px, [0.0, 0.0, 1.0]])
        Ai = np.linalg.inv(A)
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        return Ai[0, 0] * x + Ai[0, 1] * y + Ai[0, 2], Ai[1, 0] * x + Ai[1, 1] * y + Ai[1, 2]


def open_raster(path: Path) -> rasterio.DatasetReader:
    """Open a GeoTIFF for reading; a DataError naming the file where GDAL cannot."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "GeoTIFF not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NotGeoreferencedWarning)
            return rasterio.open(path)
    except RasterioError as e:
        raise DataError(path, f"not a readable GeoTIFF ({e})") from None


def georeference_of(dataset: rasterio.DatasetReader, path: Path) -> Georeference:
    """The CRS (as pyproj reads GDAL's WKT) and pixel -> CRS affine of an open raster."""
    if dataset.crs is None:
        raise DataError(path, "no georeference (the file states no CRS; expected a GeoTIFF with its CRS and geotransform)")
    if dataset.transform == Affine.identity() and not dataset.gcps[0]:
        raise DataError(path, "no georeference (the file states a CRS but no geotransform)")
    if dataset.gcps[0] and dataset.transform == Affine.identity():
        raise DataError(path, "georeferenced by ground control points only; warp it to a geotransform first (gdalwarp)")
    try:
        crs = CRS.from_wkt(dataset.crs.to_wkt())
    except (CRSError, RasterioError) as e:
        raise DataError(path, f"a CRS pyproj does not read ({e})") from None
    if not (crs.is_projected or crs.is_geographic):  # GDAL's LOCAL_CS: what an unknown EPSG code reads as
        raise DataError(path, f"its CRS ({crs.name}) is not tied to the Earth (an unknown or user-defined EPSG code?)")
    t = dataset.transform
    return Georeference(crs, np.array([[t.a, t.b, t.c], [t.d, t.e, t.f]], np.float64))


def read_georeference(path: Path) -> Georeference:
    """Read the CRS and pixel -> CRS affine of a GeoTIFF; errors name the file and what is missing."""
    with open_raster(path) as dataset:
        return georeference_of(dataset, Path(path))


def check_pixels(dataset: rasterio.DatasetReader, path: Path) -> tuple[int, ...]:
    """The band indexes that give RGB (grey: one band, used three times); 8-bit pixels required."""
    if any(dtype != "uint8" for dtype in dataset.dtypes):
        raise DataError(path, f"expected 8-bit pixels, found {', '.join(sorted(set(dataset.dtypes)))}")
    if dataset.count >= 3:
        return (1, 2, 3)
    if dataset.count in (1, 2):  # grey, or grey and alpha
        return (1, 1, 1)
    raise DataError(path, f"expected an RGB or grey raster, found {dataset.count} bands")


def check_readable(dataset: rasterio.DatasetReader, path: Path) -> None:
    """Read the first and the last block of every band: a truncated file (the usual damage) fails here, in
    milliseconds, before any work starts, and not at the first tile that reaches its end."""
    rows, cols = dataset.block_shapes[0]
    last_col, last_row = (dataset.width - 1) // cols, (dataset.height - 1) // rows
    for block_row, block_col in ((0, 0), (last_row, last_col)):
        window = dataset.block_window(1, block_row, block_col)
        try:
            dataset.read(window=window)
        except RasterioError as e:
            raise DataError(path, f"GeoTIFF pixels do not decode ({e}); the file may be truncated") from None


def read_window(
    dataset: rasterio.DatasetReader, path: Path, bands: tuple[int, ...], window_colrow: tuple[int, int, int, int], decimation: int = 1
) -> np.ndarray:
    """Pixels of the window (col0, row0, width, height), every ``decimation``-th pixel's area average (GDAL takes an
    overview where the file has one) -> (ceil(height / d), ceil(width / d), 3) uint8 RGB."""
    c0, r0, w, h = window_colrow
    out_hw = (-(-h // decimation), -(-w // decimation))
    try:
        with rasterio.Env(GDAL_CACHEMAX=BLOCK_CACHE_MB * 2**20):
            pixels = dataset.read(
                list(bands),
                window=Window(c0, r0, w, h),
                out_shape=(len(bands),) + out_hw,
                resampling=Resampling.average if decimation > 1 else Resampling.nearest,
            )
    except RasterioError as e:
        raise DataError(path, f"GeoTIFF pixels do not decode ({e}); the file may be truncated") from None
    return np.ascontiguousarray(np.moveaxis(pixels, 0, -1))


def read_geotiff_pixels(path: Path) -> np.ndarray:
    """The whole raster -> (H, W, 3) uint8 RGB (grey repeated, alpha dropped). For small maps: a city's does not fit."""
    path = Path(path)
    with open_raster(path) as dataset:
        bands = check_pixels(dataset, path)
        return read_window(dataset, path, bands, (0, 0, dataset.width, dataset.height))


def write_geotiff(
    path: Path, rgb: np.ndarray, crs: int | str, top_left_xy: tuple[float, float], metres_per_pixel: float, overviews: bool = False
) -> Path:
    """Write a north-up (H, W[, 3]) uint8 raster in a projected CRS (an EPSG code or any string pyproj reads),
    deflate-compressed, tiled 256 x 256, atomically; ``overviews`` adds 2x..32x averaged overviews."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3):
        raise ValueError(f"write_geotiff({path}): expected (H, W[, 3]) uint8, got {rgb.shape} {rgb.dtype}")
    bands = rgb[None] if rgb.ndim == 2 else np.moveaxis(rgb, -1, 0)
    x0, y0 = top_left_xy
    crs_text = CRS.from_user_input(f"EPSG:{crs}" if isinstance(crs, int) else crs).to_wkt()
    profile = dict(
        driver="GTiff",
        width=bands.shape[2],
        height=bands.shape[1],
        count=bands.shape[0],
        dtype="uint8",
        crs=rasterio.crs.CRS.from_wkt(crs_text),
        transform=Affine(metres_per_pixel, 0.0, float(x0), 0.0, -metres_per_pixel, float(y0)),
        compress="deflate",
        tiled=True,
        blockxsize=256,
        blockysize=256,
        photometric="RGB" if bands.shape[0] == 3 else "MINISBLACK",
    )

    def write(tmp: Path) -> None:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.write(bands)
            if overviews:
                factors = [f for f in (2, 4, 8, 16, 32) if min(bands.shape[1:]) // f >= 64]
                dst.build_overviews(factors, Resampling.average)

    return atomic_write(Path(path), write)
