"""Relief displacement: the satellite looks down off nadir, so whatever stands above the ground leans in its image.

A point at height z above the ground appears at its ground position plus ``z * lean``, where ``lean`` (2,) is the
horizontal direction away from the satellite scaled by the tangent of the off-nadir angle. Roofs, canopies and cars
are painted shifted by their height; the walls that face the satellite show between the footprint and the roof; a
canopy hides the ground beyond its trunk. Real orthophotos that are not true orthos look like this (a few degrees
for aerial surveys, up to ~25 for satellites).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The off-nadir angles a town's satellite is drawn from (degrees).
OFF_NADIR_RANGE_DEG: tuple[float, float] = (3.0, 25.0)


@dataclass(frozen=True)
class SatelliteView:
    """Where the satellite looked from: off-nadir angle and the azimuth (counter-clockwise from east) of the lean."""

    off_nadir_deg: float
    lean_azimuth_rad: float

    @staticmethod
    def nadir() -> SatelliteView:
        return SatelliteView(0.0, 0.0)

    @property
    def lean_per_metre(self) -> np.ndarray:
        """(2,) image displacement (metres east, north) of a point per metre of its height."""
        t = math.tan(math.radians(self.off_nadir_deg))
        return np.array([t * math.cos(self.lean_azimuth_rad), t * math.sin(self.lean_azimuth_rad)])

    def shift(self, polygon_xy: np.ndarray, height_m: float) -> np.ndarray:
        """``polygon_xy`` (K, 2) at ground level, moved to where the satellite sees it at ``height_m``."""
        return np.asarray(polygon_xy, dtype=np.float64) + float(height_m) * self.lean_per_metre

    def as_dict(self) -> dict[str, float]:
        return {"off_nadir_deg": round(self.off_nadir_deg, 3), "lean_azimuth_deg": round(math.degrees(self.lean_azimuth_rad), 2)}


def draw_satellite_view(rng: np.random.Generator, off_nadir_range_deg: tuple[float, float] = OFF_NADIR_RANGE_DEG) -> SatelliteView:
    """A town's satellite view: off-nadir angle uniform in the range, lean azimuth uniform."""
    return SatelliteView(float(rng.uniform(*off_nadir_range_deg)), float(rng.uniform(0.0, 2.0 * math.pi)))


def visible_walls(footprint_ccw: np.ndarray, view: SatelliteView, z_min_m: float, z_max_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The walls of a counter-clockwise footprint (K, 2) that face the satellite, as the satellite sees them.

    Returns (quad (4, 2) in the image plane, outward unit normal (2,)) per visible wall: bottom edge shifted by
    ``z_min_m``, top edge by ``z_max_m``. A wall faces the satellite when its outward normal points against the lean.
    """
    lean = view.lean_per_metre
    if not np.any(lean):
        return []
    fp = np.asarray(footprint_ccw, dtype=np.float64)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for p0, p1 in zip(fp, np.roll(fp, -1, axis=0)):
        d = p1 - p0
        length = float(np.hypot(*d))
        if length < 1e-9:
            continue
        normal = np.array([d[1], -d[0]]) / length  # right of a counter-clockwise edge: outward
        if float(normal @ lean) >= 0.0:
            continue
        quad = np.array([p0 + z_min_m * lean, p1 + z_min_m * lean, p1 + z_max_m * lean, p0 + z_max_m * lean])
        out.append((quad, normal))
    return out
