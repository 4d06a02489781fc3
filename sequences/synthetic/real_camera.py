"""The camera of a real car, after the renderer: white balance that drifts, clipped highlights, motion blur at speed,
more sensor noise and JPEG compression.

The renderer (:mod:`.camera_view`) already applies the auto-exposure's gain, vignetting and mild noise; this step
works on its 8-bit output as a car's image pipeline would. A drive draws its camera (:func:`draw_drive_camera`):
a white balance that wanders frame to frame, an exposure time, a JPEG quality range; a frame's motion blur grows
with the car's speed (a zoom blur about the principal point, as forward motion smears the image outwards).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Distance (m) at which the blur's zoom is the exposure's travel: the near road at the image bottom.
BLUR_REFERENCE_DEPTH_M = 4.0


@dataclass(frozen=True)
class DriveCamera:
    """One drive's camera: per-frame white-balance gains, exposure time, JPEG quality, extra noise."""

    white_balance: np.ndarray  # (N, 3) float32 RGB gains, mean 1 per frame
    headroom: float  # extra exposure before clipping (> 1 saturates highlights)
    exposure_time_s: float
    jpeg_quality: np.ndarray  # (N,) int
    noise_dn: float  # sd of the added noise, 8-bit digital numbers

    def as_dict(self) -> dict:
        wb = self.white_balance
        return {
            "white_balance_range": [round(float(wb.min()), 3), round(float(wb.max()), 3)],
            "headroom": round(self.headroom, 3),
            "exposure_time_ms": round(1000.0 * self.exposure_time_s, 2),
            "jpeg_quality_range": [int(self.jpeg_quality.min()), int(self.jpeg_quality.max())] if self.jpeg_quality.size else [],
            "noise_dn": round(self.noise_dn, 2),
        }


def draw_drive_camera(rng: np.random.Generator, frames: int) -> DriveCamera:
    """A drive's camera from ``rng``: white balance an AR(1) walk in log gain (sd ~0.06), 2-12 ms exposure."""
    log_wb = np.empty((frames, 3))
    x = rng.normal(0.0, 0.05, 3)
    for i in range(frames):
        x = 0.97 * x + rng.normal(0.0, 0.012, 3)
        log_wb[i] = x - x.mean()
    return DriveCamera(
        white_balance=np.exp(log_wb).astype(np.float32),
        headroom=float(rng.uniform(1.0, 1.35)),
        exposure_time_s=float(rng.uniform(0.002, 0.012)),
        jpeg_quality=rng.integers(55, 91, frames),
        noise_dn=float(rng.uniform(1.5, 4.0)),
    )


def zoom_blur(rgb: np.ndarray, zoom: float, centre_xy: tuple[float, float], taps: int = 5) -> np.ndarray:
    """The mean of ``taps`` copies of ``rgb`` (H, W, C) scaled about ``centre_xy`` by 1 .. 1 + ``zoom`` (float32)."""
    img = rgb.astype(np.float32)
    if zoom <= 1e-4:
        return img
    h, w = img.shape[:2]
    acc = np.zeros_like(img)
    cx, cy = centre_xy
    for k in range(taps):
        s = 1.0 + zoom * k / max(taps - 1, 1)
        M = np.array([[s, 0.0, (1.0 - s) * cx], [0.0, s, (1.0 - s) * cy]], dtype=np.float64)
        acc += cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return acc / taps


def apply_real_camera(
    rgb: np.ndarray, camera: DriveCamera, frame: int, speed_mps: float, principal_point_xy: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """Frame ``frame`` of the drive as its camera delivers it: (H, W, 3) uint8 in, (H, W, 3) uint8 out."""
    zoom = max(float(speed_mps), 0.0) * camera.exposure_time_s / BLUR_REFERENCE_DEPTH_M
    img = zoom_blur(rgb, zoom, principal_point_xy)
    img = img * (camera.white_balance[frame] * np.float32(camera.headroom))
    img = img + rng.normal(0.0, camera.noise_dn, img.shape).astype(np.float32)
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    ok, enc = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(camera.jpeg_quality[frame])])
    return cv2.cvtColor(cv2.imdecode(enc, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else out
