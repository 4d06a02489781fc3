"""Ground-camera renderer: ray casts the town for a pinhole camera (OpenCV convention).

The pixel with index (row r, col c) sees the ray through ``K^-1 [c, r, 1]``;
camera axes x right, y down, z forward; ``T_world_cam`` maps camera coordinates
to town coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .ground_appearance import GroundAppearance, apply_ground_appearance
from .raycast import HIT_GROUND, Scene, build_scene, cast_rays, sky_colour
from .town import Town

_FOG_DISTANCE_M = 700.0


@dataclass(frozen=True)
class CameraRender:
    rgb: np.ndarray  # (H, W, 3) uint8
    labels: np.ndarray  # (H, W) uint8 Label values (SKY on miss)
    depth_m: np.ndarray  # (H, W) float32 z in the camera frame, inf for sky
    points_world: np.ndarray  # (H, W, 3) float32 hit points, nan for sky


def camera_rays(T_world_cam: np.ndarray, K: np.ndarray, width_px: int, height_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origin (3,), world directions (H*W, 3) and camera-frame directions with z = 1 (H*W, 3), row-major."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    cols, rows = np.meshgrid(np.arange(width_px, dtype=np.float64), np.arange(height_px, dtype=np.float64))
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(cols.size)], axis=1)
    d_cam = pix @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    d_cam = d_cam / d_cam[:, 2:3]
    return T[:3, 3].copy(), d_cam @ T[:3, :3].T, d_cam


def render_camera(
    town: Town,
    T_world_cam: np.ndarray,
    K: np.ndarray,
    width_px: int,
    height_px: int,
    time_s: float = 0.0,
    exposure_gain: float = 1.0,
    rng: np.random.Generator | None = None,
    scene: Scene | None = None,
    cull_radius_m: float = 160.0,
    noise_sigma: float = 0.012,
    vignetting: float = 0.25,
    ground_appearance: GroundAppearance | None = None,
) -> CameraRender:
    """Render the ground view of ``town`` at ``time_s`` (moving cars included).

    Simple shading (sun + ambient, ground shadows of the drives' sun), distance
    haze, exposure gain, mild vignetting and Gaussian sensor noise from ``rng``.
    ``scene`` overrides the scene built from the town (e.g. a custom test scene). ``ground_appearance``
    (the drive's, :mod:`.ground_appearance`) changes how the ground's classes look against the orthophoto.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    origin, d_world, d_cam = camera_rays(T_world_cam, K, width_px, height_px)
    if scene is None:
        scene = build_scene(town, time_s, centre_xy=origin[:2], radius_m=cull_radius_m, exclude_xy=origin[:2])
    fy = float(np.asarray(K)[1, 1])
    hits = cast_rays(scene, origin, d_world, pixel_angle_rad=1.0 / max(fy, 1e-9))
    n_cam = np.linalg.norm(d_cam, axis=1)
    depth = (hits.t / n_cam).astype(np.float32)  # unit-direction distance -> z in camera
    colour = hits.colour
    hit = np.isfinite(hits.t)
    d_unit = d_world / np.linalg.norm(d_world, axis=1, keepdims=True)
    if ground_appearance is not None:
        colour = apply_ground_appearance(colour, hits.label, hits.kind == HIT_GROUND, d_unit, scene.sun_dir, ground_appearance)
    haze = sky_colour(np.stack([d_unit[:, 0], d_unit[:, 1], np.zeros(d_unit.shape[0])], axis=1))
    f = np.where(hit, 1.0 - np.exp(-np.where(hit, hits.t, 0.0) / _FOG_DISTANCE_M), 0.0).astype(np.float32)[:, None]
    colour = colour * (1 - f) + haze * f
    # exposure, vignetting, noise
    cols, rows = np.meshgrid(np.arange(width_px, dtype=np.float32), np.arange(height_px, dtype=np.float32))
    cx, cy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
    r2 = (((cols - cx) / max(cx, 1.0)) ** 2 + ((rows - cy) / max(cy, 1.0)) ** 2).ravel() / 2.0
    img = colour * (exposure_gain * (1.0 - vignetting * r2))[:, None]
    img = img + rng.normal(0.0, 1.0, size=img.shape).astype(np.float32) * (noise_sigma * (0.5 + np.sqrt(np.clip(img, 0, 1))))
    rgb = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8).reshape(height_px, width_px, 3)
    return CameraRender(
        rgb=rgb,
        labels=hits.label.reshape(height_px, width_px),
        depth_m=depth.reshape(height_px, width_px),
        points_world=hits.point.astype(np.float32).reshape(height_px, width_px, 3),
    )
