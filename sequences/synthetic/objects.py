"""The objects of a town: buildings, trees, parked and moving cars (town frame, metres, yaw from east)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .shapes import OrientedBox
from .town_config import RGB


@dataclass(frozen=True, eq=False)
class Building:
    """Extruded footprint made of one (rectangle) or two (L-shape) boxes."""

    building_id: int
    footprint_xy: np.ndarray  # (K, 2) counter-clockwise outline of the union of parts
    height_m: float
    parts: tuple[OrientedBox, ...]
    roof_type: str  # "flat" | "gable" | "hip"
    roof_rgb: RGB
    facade_rgb: RGB
    window_rgb: RGB
    floor_height_m: float
    window_spacing_m: float
    window_width_frac: float
    window_height_frac: float
    has_shopfront: bool
    roof_structures: tuple[OrientedBox, ...]


@dataclass(frozen=True, eq=False)
class Canopy:
    centre_xyz: tuple[float, float, float]
    radius_xy_m: float
    radius_z_m: float


@dataclass(frozen=True, eq=False)
class Tree:
    tree_id: int
    trunk_xy: tuple[float, float]
    trunk_radius_m: float
    trunk_height_m: float
    canopies: tuple[Canopy, ...]
    canopy_rgb: RGB
    trunk_rgb: RGB


class CarVisibility(enum.IntEnum):
    """Which views show a parked car (the satellite and the ground images differ in time)."""

    BOTH = 0
    GROUND_ONLY = 1
    SATELLITE_ONLY = 2


@dataclass(frozen=True, eq=False)
class Car:
    car_id: int
    body: OrientedBox
    cabin: OrientedBox
    rgb: RGB
    visibility: CarVisibility

    @property
    def yaw_rad(self) -> float:
        return self.body.yaw_rad


def make_car(
    car_id: int,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    rgb: RGB,
    visibility: CarVisibility,
    length_m: float = 4.4,
    width_m: float = 1.8,
    height_m: float = 1.5,
) -> Car:
    """A car as a body box (0.2 m .. 0.55 h) and a shorter, narrower cabin box on top."""
    body = OrientedBox((x_m, y_m), yaw_rad, length_m, width_m, 0.2, 0.6 * height_m)
    back = -0.08 * length_m
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    cabin = OrientedBox((x_m + back * c, y_m + back * s), yaw_rad, 0.55 * length_m, 0.9 * width_m, 0.6 * height_m, height_m)
    return Car(car_id, body, cabin, rgb, visibility)


@dataclass(frozen=True, eq=False)
class MovingCar:
    """A car driving along a lane path at constant speed; it exists only in the ground view."""

    car_id: int
    path_xy: np.ndarray  # (K, 2)
    path_s_m: np.ndarray  # (K,) cumulative arc length
    path_yaw_rad: np.ndarray  # (K,) unwrapped tangent yaw
    speed_mps: float
    start_s_m: float
    rgb: RGB
    length_m: float = 4.4
    width_m: float = 1.8
    height_m: float = 1.5

    def pose_at(self, time_s: float) -> tuple[float, float, float]:
        """(x_m, y_m, yaw_rad) at ``time_s``; the path wraps around at its end."""
        total = float(self.path_s_m[-1])
        s = (self.start_s_m + self.speed_mps * time_s) % total
        x = float(np.interp(s, self.path_s_m, self.path_xy[:, 0]))
        y = float(np.interp(s, self.path_s_m, self.path_xy[:, 1]))
        yaw = float(np.interp(s, self.path_s_m, self.path_yaw_rad))
        return x, y, yaw

    def car_at(self, time_s: float) -> Car:
        x, y, yaw = self.pose_at(time_s)
        return make_car(self.car_id, x, y, yaw, self.rgb, CarVisibility.GROUND_ONLY, self.length_m, self.width_m, self.height_m)
