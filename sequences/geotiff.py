"""GeoTIFF orthophotos: pixels and their georeference (pixel-scale + tiepoint, or a transformation matrix).

Continuous raster coordinates put (0, 0) at the top-left *corner* of the top-left pixel; the centre of
pixel (row r, col c) is at (c + 0.5, r + 0.5). ``affine_crs_from_px`` maps [col, row, 1] to the CRS's
(x, y), whatever the raster type (PixelIsArea or PixelIsPoint) the file declares.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile
from pyproj import CRS
from pyproj.exceptions import CRSError

from sequences.errors import DataError
from sequences.files import atomic_write

_PIXEL_SCALE, _TIEPOINT, _TRANSFORMATION, _GEOKEYS = 33550, 33922, 34264, 34735
_PROJECTED_CRS_KEY, _GEOGRAPHIC_CRS_KEY, _RASTER_TYPE_KEY = 3072, 2048, 1025
_USER_DEFINED = 32767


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


def _geokeys(values: tuple[int, ...]) -> dict[int, int]:
    """GeoKeyDirectory (header + 4 shorts per key) -> {key id: value} for keys stored inline."""
    keys = {}
    count = values[3]
    for i in range(count):
        key, location, _, value = values[4 + 4 * i : 8 + 4 * i]
        if location == 0:
            keys[key] = value
    return keys


def read_georeference(path: Path) -> Georeference:
    """Read the CRS and pixel -> CRS affine of a GeoTIFF; errors name the file and what is missing."""
    path = Path(path)
    try:
        with tifffile.TiffFile(path) as tif:
            tags = {tag.code: tag.value for tag in tif.pages[0].tags.values()}
    except (OSError, tifffile.TiffFileError) as e:
        raise DataError(path, f"not a readable TIFF ({e})") from None
    if _GEOKEYS not in tags or (_TRANSFORMATION not in tags and not (_PIXEL_SCALE in tags and _TIEPOINT in tags)):
        raise DataError(path, "no georeference (expected GeoKeyDirectory and ModelPixelScale+ModelTiepoint or ModelTransformation)")
    keys = _geokeys(tuple(tags[_GEOKEYS]))
    code = keys.get(_PROJECTED_CRS_KEY, keys.get(_GEOGRAPHIC_CRS_KEY))
    if code is None or code == _USER_DEFINED:
        raise DataError(path, "the GeoTIFF's CRS is not an EPSG code (user-defined CRSs are not supported)")
    try:
        crs = CRS.from_epsg(code)
    except CRSError:
        raise DataError(path, f"unknown CRS EPSG:{code} (pyproj does not know it)") from None
    if not crs.is_projected:
        raise DataError(path, f"CRS EPSG:{code} is not a projected CRS in metres (reproject the orthophoto first)")
    if _TRANSFORMATION in tags:
        M = np.asarray(tags[_TRANSFORMATION], dtype=np.float64).reshape(4, 4)
        A = np.array([[M[0, 0], M[0, 1], M[0, 3]], [M[1, 0], M[1, 1], M[1, 3]]])
    else:
        sx, sy = tags[_PIXEL_SCALE][:2]
        i, j, _, x, y, _ = tags[_TIEPOINT][:6]
        A = np.array([[sx, 0.0, x - sx * i], [0.0, -sy, y + sy * j]])
    if keys.get(_RASTER_TYPE_KEY, 1) == 2:  # PixelIsPoint: the tiepoint names a pixel centre
        A[:, 2] -= 0.5 * (A[:, 0] + A[:, 1])
    return Georeference(crs, A)


def read_geotiff_pixels(path: Path) -> np.ndarray:
    """-> (H, W, 3) uint8 RGB (grey repeated, alpha dropped)."""
    path = Path(path)
    try:
        image = tifffile.imread(path)
    except (zlib.error, EOFError, IndexError, OSError) as e:  # a truncated or damaged file
        raise DataError(path, f"GeoTIFF pixels do not decode ({e}); the file may be truncated") from None
    except (ValueError, tifffile.TiffFileError):  # a codec tifffile lacks (JPEG): libtiff in OpenCV has it
        previous = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)  # libtiff warns about GeoTIFF tags
        try:
            bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        finally:
            cv2.utils.logging.setLogLevel(previous)
        if bgr is None:
            raise DataError(
                path, "GeoTIFF pixels do not decode; the file may be truncated or use a codec neither tifffile nor OpenCV reads"
            ) from None
        image = bgr if bgr.ndim == 2 else cv2.cvtColor(bgr[:, :, :3], cv2.COLOR_BGR2RGB)
    if image.dtype != np.uint8:
        raise DataError(path, f"expected 8-bit pixels, found {image.dtype}")
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] < 3:
        raise DataError(path, f"expected an RGB or grey raster, found shape {image.shape}")
    return np.ascontiguousarray(image[:, :, :3])


def write_geotiff(path: Path, rgb: np.ndarray, epsg: int, top_left_xy: tuple[float, float], metres_per_pixel: float) -> Path:
    """Write a north-up (H, W, 3) uint8 raster in a projected EPSG CRS, deflate-compressed, tiled, atomically."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3):
        raise ValueError(f"write_geotiff({path}): expected (H, W[, 3]) uint8, got {rgb.shape} {rgb.dtype}")
    x0, y0 = top_left_xy
    geokeys = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, int(epsg))
    extratags = [
        (_PIXEL_SCALE, "d", 3, (metres_per_pixel, metres_per_pixel, 0.0), False),
        (_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, float(x0), float(y0), 0.0), False),
        (_GEOKEYS, "H", len(geokeys), geokeys, False),
    ]

    def write(tmp: Path) -> None:
        tifffile.imwrite(
            tmp,
            rgb,
            photometric="rgb" if rgb.ndim == 3 else "minisblack",
            compression="zlib",
            tile=(256, 256),
            extratags=extratags,
        )

    return atomic_write(Path(path), write)
