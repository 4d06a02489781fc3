"""Ground that is not a plane: gentle hills and grades, crowned roads and kerbs with real height.

The height field is a raster over the town: a town-wide grade and three long undulations (each a sinusoid of
150-400 m wavelength whose steepest grade is 0.5-2 %), a crown on every carriageway (rising by ``camber`` from the
kerb towards the middle, up to ``crown_width_m`` in) and the kerb step up to everything off the carriageway. A
slight blur keeps the kerb a steep ramp rather than a cliff, so rays find it by Newton's method
(:meth:`Terrain.intersect`). Buildings, trees, cars and furniture stand on it, the car's body follows its grade and
cross-slope, and the flat-ground homography of the registration is as wrong in the far field as on real roads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .labels import DRIVABLE_LABELS
from .rasters import bilinear_sample, town_grid

#: The height raster's pixel (m): fine enough for a kerb, coarse enough to stay small (600 m: 2400^2 floats).
TERRAIN_MPP = 0.25


@dataclass(frozen=True)
class TerrainConfig:
    """Ranges a town's terrain is drawn from (grades as fractions, lengths in metres)."""

    town_grade_range: tuple[float, float] = (0.0, 0.02)
    undulation_grade_range: tuple[float, float] = (0.005, 0.02)
    undulation_wavelength_range_m: tuple[float, float] = (150.0, 400.0)
    camber: float = 0.02
    crown_width_m: float = 3.5
    kerb_height_range_m: tuple[float, float] = (0.10, 0.16)
    kerb_blur_m: float = 0.15


@dataclass(frozen=True, eq=False)
class Terrain:
    """Height above the datum z = 0 (m) and its gradient, on ``grid``; ``kerb_height_m`` as drawn."""

    grid: TileGrid
    height_and_gradient: np.ndarray  # (H, W, 3) float32: height m, d/d east, d/d north
    kerb_height_m: float

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, 3) height (m), east and north slope at town points ``x``, ``y`` (N,) (clamped at the border)."""
        return bilinear_sample(self.height_and_gradient, self.grid, np.asarray(x, np.float64), np.asarray(y, np.float64))

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.sample(x, y)[:, 0].astype(np.float64)

    def intersect(self, origins: np.ndarray, directions: np.ndarray, iterations: int = 6) -> np.ndarray:
        """(N,) distance along unit ``directions`` (N, 3) from ``origins`` (N, 3) to the terrain (inf: no hit).

        Newton's method on ``z(t) - h(x(t), y(t))`` from the hit with the level plane through the height below the
        origin; only rays heading down find the ground (the hills are gentle: nothing rises into the sky).
        """
        o, d = np.asarray(origins, np.float64), np.asarray(directions, np.float64)
        down = d[:, 2] < -1e-9
        t = np.full(len(d), np.inf)
        if not down.any():
            return t
        o_d, d_d = o[down], d[down]
        tt = np.maximum((o_d[:, 2] - self.height_at(o_d[:, 0], o_d[:, 1])) / -d_d[:, 2], 0.0)
        for _ in range(iterations):
            p = o_d + tt[:, None] * d_d
            s = self.sample(p[:, 0], p[:, 1]).astype(np.float64)
            g = p[:, 2] - s[:, 0]
            slope = d_d[:, 2] - (s[:, 1] * d_d[:, 0] + s[:, 2] * d_d[:, 1])
            slope = np.minimum(slope, 0.3 * d_d[:, 2])  # a ray grazing a rise: step as if the rise were gentler
            tt = np.maximum(tt - g / slope, 0.0)
        t[down] = tt
        return t

    def attitude(self, poses_xy_yaw: np.ndarray) -> np.ndarray:
        """(N, 2) pitch and roll (rad, OXTS signs: nose down, left side up positive) of a body resting on the terrain."""
        p = np.asarray(poses_xy_yaw, np.float64)
        s = self.sample(p[:, 0], p[:, 1]).astype(np.float64)
        fwd = np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], axis=1)
        left = np.stack([-fwd[:, 1], fwd[:, 0]], axis=1)
        rise_ahead = s[:, 1] * fwd[:, 0] + s[:, 2] * fwd[:, 1]
        rise_left = s[:, 1] * left[:, 0] + s[:, 2] * left[:, 1]
        return np.stack([-np.arctan(rise_ahead), np.arctan(rise_left)], axis=1)

    def summary(self) -> dict[str, float]:
        h = self.height_and_gradient
        return {
            "height_range_m": round(float(h[..., 0].max() - h[..., 0].min()), 3),
            "steepest_grade": round(float(np.hypot(h[..., 1], h[..., 2]).max()), 4),
            "kerb_height_m": round(self.kerb_height_m, 3),
        }


def make_terrain(
    rng: np.random.Generator, size_m: float, ground_labels: np.ndarray, ground_grid: TileGrid, config: TerrainConfig = TerrainConfig()
) -> Terrain:
    """A town's terrain from ``rng``; the carriageway is where ``ground_labels`` (on ``ground_grid``) is drivable."""
    grid = town_grid(size_m, TERRAIN_MPP)
    h_px, w_px = grid.size_hw
    cols, rows = np.meshgrid(np.arange(w_px, dtype=np.float64), np.arange(h_px, dtype=np.float64))
    x, y = grid.pixel_to_en(cols, rows)
    az = rng.uniform(0.0, 2.0 * math.pi)
    height = rng.uniform(*config.town_grade_range) * (x * math.cos(az) + y * math.sin(az))
    for _ in range(3):
        wavelength = rng.uniform(*config.undulation_wavelength_range_m)
        amplitude = rng.uniform(*config.undulation_grade_range) * wavelength / (2.0 * math.pi)
        a = rng.uniform(0.0, 2.0 * math.pi)
        height += amplitude * np.sin(2.0 * math.pi * (x * math.cos(a) + y * math.sin(a)) / wavelength + rng.uniform(0.0, 2.0 * math.pi))
    # the carriageway on the terrain's grid (nearest ground label)
    gc, gr = ground_grid.en_to_pixel(x, y)
    gh, gw = ground_labels.shape
    labels = ground_labels[np.clip(np.round(gr).astype(np.int64), 0, gh - 1), np.clip(np.round(gc).astype(np.int64), 0, gw - 1)]
    road = np.isin(labels, sorted(DRIVABLE_LABELS)).astype(np.uint8)
    to_kerb_m = cv2.distanceTransform(road, cv2.DIST_L2, 5) * TERRAIN_MPP
    kerb = float(rng.uniform(*config.kerb_height_range_m))
    height += np.where(road > 0, config.camber * np.minimum(to_kerb_m, config.crown_width_m), kerb)
    height = cv2.GaussianBlur(height.astype(np.float32), (0, 0), config.kerb_blur_m / TERRAIN_MPP)
    d_row, d_col = np.gradient(height, TERRAIN_MPP)
    raster = np.stack([height, d_col, -d_row], axis=2).astype(np.float32)  # rows run south: the north slope is -d/drow
    return Terrain(grid, raster, kerb)
