"""Reading and writing camera images (PNG), with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_bytes


def read_rgb(path: Path, grey: bool = False) -> np.ndarray:
    """Decode an image file -> (H, W, 3) uint8 RGB; a grey image is repeated into the three channels."""
    path = Path(path)
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise DataError(path, "image file not found")
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(path, "image does not decode (expected a PNG or JPEG; the file may be truncated or corrupt)")
    if grey:
        return np.repeat(image[:, :, None], 3, axis=2)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def resize_rgb(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Resize (area averaging when shrinking, bilinear when growing); pixel centres stay aligned."""
    h, w = image.shape[:2]
    if (w, h) == tuple(size_wh):
        return image
    shrink = size_wh[0] < w and size_wh[1] < h
    return cv2.resize(image, tuple(size_wh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def write_png(path: Path, image: np.ndarray, compression: int = 3) -> None:
    """Write (H, W, 3) uint8 RGB or (H, W) uint8 grey as PNG, atomically."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"write_png({path}): expected uint8 pixels, got {image.dtype}")
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, encoded = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise DataError(path, "PNG encoding failed")
    atomic_write_bytes(Path(path), encoded.tobytes())
