"""Sun directions and the shadows that buildings, canopies and cars cast on the ground plane z = 0."""

from __future__ import annotations

import math

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .objects import Building, Car, Tree
from .rasters import fill_polygons
from .shapes import rot90, unit


def sun_direction(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """(3,) unit vector towards the sun (azimuth counter-clockwise from east)."""
    ce = math.cos(elevation_rad)
    return np.array([ce * math.cos(azimuth_rad), ce * math.sin(azimuth_rad), math.sin(elevation_rad)])


def ground_shadow_polygons(
    buildings: tuple[Building, ...] | list[Building], trees: tuple[Tree, ...] | list[Tree], cars: list[Car], sun_dir: np.ndarray
) -> list[np.ndarray]:
    """Shadow polygons (K, 2) on z = 0 cast by buildings, canopies and cars for a sun direction (3,)."""
    sun = np.asarray(sun_dir, dtype=np.float64)
    k = -sun[:2] / max(sun[2], 0.05)  # ground displacement per metre of height
    polys: list[np.ndarray] = []

    def hull(fp: np.ndarray, h: float) -> np.ndarray:
        pts = np.concatenate([fp, fp + h * k], axis=0).astype(np.float32)
        return cv2.convexHull(pts)[:, 0, :].astype(np.float64)

    for b in buildings:
        for part in b.parts:
            polys.append(hull(part.corners_xy(), part.z_max_m))
    for c in cars:
        polys.append(hull(c.body.corners_xy(), c.cabin.z_max_m * 0.8))
    elev = math.asin(float(np.clip(sun[2], 0.05, 1.0)))
    along_dir = unit(k) if np.hypot(*k) > 1e-9 else np.array([1.0, 0.0])
    across_dir = rot90(along_dir)
    ang = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    for t in trees:
        for cp in t.canopies:
            cx, cy, cz = cp.centre_xyz
            centre = np.array([cx, cy]) + cz * k
            along = math.sqrt((cp.radius_xy_m * math.sin(elev)) ** 2 + (cp.radius_z_m * math.cos(elev)) ** 2) / math.sin(elev)
            polys.append(centre + np.cos(ang)[:, None] * along * along_dir + np.sin(ang)[:, None] * cp.radius_xy_m * across_dir)
    return polys


def rasterize_shadows(polys: list[np.ndarray], grid: TileGrid, blur_m: float = 0.3) -> np.ndarray:
    """(H, W) float32 shadow fraction in [0, 1] of the given polygons on ``grid``."""
    mask = np.zeros(grid.size_hw, dtype=np.uint8)
    fill_polygons(mask, grid, polys, 255)
    out = mask.astype(np.float32) / 255.0
    sigma = blur_m / grid.metres_per_pixel
    if sigma > 0.3:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    return out


def shade_grid(ground: TileGrid, target_mpp: float = 0.2) -> TileGrid:
    """The ground grid coarsened by the largest power of two that keeps pixels at most ``target_mpp``."""
    factor = 1
    while factor * 2 * ground.metres_per_pixel <= target_mpp + 1e-9 and ground.size_hw[0] % (factor * 2) == 0:
        factor *= 2
    return ground.coarser(factor)


def ground_shade(
    ground: TileGrid, buildings: list[Building], trees: list[Tree], cars: list[Car], sun_dir: np.ndarray
) -> tuple[TileGrid, np.ndarray]:
    """The shade grid and the (h, w) uint8 sun-lit fraction (255 = lit) of the ground on it."""
    grid = shade_grid(ground)
    shadow = rasterize_shadows(ground_shadow_polygons(buildings, trees, cars, sun_dir), grid)
    return grid, np.round((1.0 - shadow) * 255.0).astype(np.uint8)
