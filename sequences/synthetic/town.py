"""Procedural town: a rotated, perturbed street grid with buildings, trees and cars.

Conventions
-----------
* Town frame: x east, y north, z up, metres; origin at the town centre; ground
  plane z = 0; the town spans ``[-size_m/2, size_m/2]^2``.
* Yaw: radians, counter-clockwise from east (+x).
* North-up rasters (:class:`RasterGrid`): row 0 at the north edge, column 0 at
  the west edge, the centre of pixel (row, col) at
  ``x = x_min + (col + 0.5) * mpp``, ``y = y_max - (row + 0.5) * mpp``.
* Colours are RGB tuples of ints in 0..255; rasters are RGB-ordered.

:func:`generate_town` builds a :class:`Town` from a seed: the layout
(intersections, road segments, buildings, trees, parked and moving cars), a
right-hand-traffic lane graph (:class:`RoadGraph`) and a high-resolution ground
albedo + label raster drawn with OpenCV.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

_LOG = logging.getLogger(__name__)

_SHIFT_BITS = 4  # fixed-point bits for cv2 drawing
_SHIFT_SCALE = float(1 << _SHIFT_BITS)

RGB = tuple[int, int, int]


# --------------------------------------------------------------------------- labels


class Label(enum.IntEnum):
    """Semantic class of a pixel, a ray hit or a lidar point."""

    SKY = 0
    ROAD = 1
    LANE_MARKING = 2
    CROSSWALK = 3
    CURB = 4
    SIDEWALK = 5
    GRASS = 6
    FACADE = 7
    ROOF = 8
    TREE = 9
    CAR = 10
    TRUNK = 11
    DRIVEWAY = 12
    LOT = 13


DRIVABLE_LABELS: frozenset[int] = frozenset({int(Label.ROAD), int(Label.LANE_MARKING), int(Label.CROSSWALK)})


# --------------------------------------------------------------------------- raster grid


@dataclass(frozen=True)
class RasterGrid:
    """A north-up raster over the town plane (see module docstring for the convention)."""

    x_min_m: float
    y_max_m: float
    metres_per_pixel: float
    height_px: int
    width_px: int

    @classmethod
    def covering_square(cls, size_m: float, metres_per_pixel: float, multiple_of: int = 1) -> RasterGrid:
        """Grid whose north-west corner is (-size/2, +size/2), covering at least the square.

        The pixel count is rounded up to a multiple of ``multiple_of`` (the extra
        pixels extend the raster east and south).
        """
        n = int(math.ceil(size_m / metres_per_pixel - 1e-6))
        n = int(math.ceil(n / multiple_of) * multiple_of)
        return cls(-size_m / 2.0, size_m / 2.0, float(metres_per_pixel), n, n)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height_px, self.width_px)

    @property
    def x_max_m(self) -> float:
        return self.x_min_m + self.width_px * self.metres_per_pixel

    @property
    def y_min_m(self) -> float:
        return self.y_max_m - self.height_px * self.metres_per_pixel

    def pixel_to_xy(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous pixel coordinates (integer = pixel centre) -> town (x_m, y_m)."""
        x = self.x_min_m + (np.asarray(cols, dtype=np.float64) + 0.5) * self.metres_per_pixel
        y = self.y_max_m - (np.asarray(rows, dtype=np.float64) + 0.5) * self.metres_per_pixel
        return x, y

    def xy_to_pixel(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Town (x_m, y_m) -> continuous (rows, cols); integer values are pixel centres."""
        cols = (np.asarray(x, dtype=np.float64) - self.x_min_m) / self.metres_per_pixel - 0.5
        rows = (self.y_max_m - np.asarray(y, dtype=np.float64)) / self.metres_per_pixel - 0.5
        return rows, cols

    def xy_to_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Town (x_m, y_m) -> the (row, col) int index of the containing pixel, clipped to the grid."""
        rows, cols = self.xy_to_pixel(x, y)
        r = np.clip(np.floor(rows + 0.5), 0, self.height_px - 1).astype(np.int64)
        c = np.clip(np.floor(cols + 0.5), 0, self.width_px - 1).astype(np.int64)
        return r, c

    def xy_to_cv(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) town points -> (K, 2) int32 fixed-point (col, row) for cv2 drawing with shift."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        rows, cols = self.xy_to_pixel(xy[:, 0], xy[:, 1])
        return np.round(np.stack([cols, rows], axis=1) * _SHIFT_SCALE).astype(np.int32)

    def coarser(self, factor: int) -> RasterGrid:
        """The same extent with ``factor`` times larger pixels (factor must divide the size)."""
        if self.height_px % factor or self.width_px % factor:
            raise ValueError(f"factor {factor} does not divide grid {self.shape}")
        return RasterGrid(self.x_min_m, self.y_max_m, self.metres_per_pixel * factor,
                          self.height_px // factor, self.width_px // factor)

    def affine_from(self, src: RasterGrid, row_offset_px: int = 0) -> np.ndarray:
        """(2, 3) matrix mapping this grid's (col, row - row_offset) to ``src`` (col, row).

        Use with ``cv2.warpAffine(..., flags=... | cv2.WARP_INVERSE_MAP)`` to resample
        ``src`` onto (a strip of) this grid.
        """
        k = self.metres_per_pixel / src.metres_per_pixel
        bx = 0.5 * k - 0.5 + (self.x_min_m - src.x_min_m) / src.metres_per_pixel
        by = (row_offset_px + 0.5) * k - 0.5 + (src.y_max_m - self.y_max_m) / src.metres_per_pixel
        return np.array([[k, 0.0, bx], [0.0, k, by]], dtype=np.float64)


# --------------------------------------------------------------------------- config & palette


@dataclass(frozen=True)
class TownConfig:
    """Parameters of the procedural town (all lengths in metres)."""

    size_m: float = 600.0
    ground_metres_per_pixel: float = 0.05
    block_length_range_m: tuple[float, float] = (75.0, 140.0)
    block_width_range_m: tuple[float, float] = (55.0, 100.0)
    missing_segment_fraction: float = 0.12
    curved_avenue_probability: float = 0.5
    lane_width_m: float = 3.3
    two_lane_probability: float = 0.35
    parking_probability: float = 0.55
    parking_width_m: float = 2.3
    sidewalk_width_range_m: tuple[float, float] = (2.0, 4.0)
    curb_width_m: float = 0.25
    corner_radius_m: float = 6.0
    crosswalk_probability: float = 0.6
    stop_line_probability: float = 0.75
    building_height_range_m: tuple[float, float] = (5.0, 25.0)
    building_setback_range_m: tuple[float, float] = (1.0, 10.0)
    building_frontage_range_m: tuple[float, float] = (8.0, 30.0)
    building_depth_range_m: tuple[float, float] = (10.0, 25.0)
    l_shape_probability: float = 0.25
    street_tree_probability: float = 0.65
    tree_spacing_range_m: tuple[float, float] = (8.0, 15.0)
    yard_trees_per_hectare: float = 4.0
    parked_car_density: float = 0.5
    ground_only_car_fraction: float = 0.15
    satellite_only_car_fraction: float = 0.15
    moving_car_count: int = 30
    moving_car_speed_range_mps: tuple[float, float] = (5.0, 12.0)
    drive_margin_m: float = 25.0
    object_margin_m: float = 20.0


@dataclass(frozen=True)
class Palette:
    """Per-town colours (RGB 0..255) and appearance factors."""

    asphalt: RGB
    asphalt_patch: RGB
    parking: RGB
    marking_white: RGB
    marking_yellow: RGB
    yellow_centre_lines: bool
    marking_wear: float
    curb: RGB
    sidewalk: RGB
    paver_size_m: float
    grass: RGB
    grass_dry: RGB
    lot: RGB
    paved_lot: RGB
    driveway: RGB
    roofs: tuple[RGB, ...]
    flat_roofs: tuple[RGB, ...]
    facades: tuple[RGB, ...]
    windows: tuple[RGB, ...]
    canopies: tuple[RGB, ...]
    trunk: RGB
    cars: tuple[RGB, ...]


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float) -> RGB:
    v = np.asarray(rgb, dtype=np.float64) * (1.0 + rng.uniform(-amount, amount, 3))
    return tuple(int(c) for c in np.clip(np.round(v), 0, 255))  # type: ignore[return-value]


def make_palette(rng: np.random.Generator) -> Palette:
    """Draw a town palette: asphalt tone, marking wear, roof/facade colours, vegetation."""
    grey = rng.uniform(62.0, 112.0)
    tint = rng.uniform(-6.0, 6.0)
    asphalt = _jitter(rng, (grey + tint, grey, grey - tint), 0.02)
    patch_k = rng.choice([0.78, 0.85, 1.15, 1.22])
    veg_hue = rng.uniform(0.0, 1.0)
    grass = _jitter(rng, (70 + 50 * veg_hue, 110 + 25 * veg_hue, 45 + 10 * veg_hue), 0.08)
    roof_bases = [(150, 70, 50), (120, 60, 45), (90, 90, 95), (60, 60, 66), (130, 110, 90),
                  (100, 50, 40), (75, 95, 80), (165, 150, 130)]
    idx = rng.permutation(len(roof_bases))[: int(rng.integers(3, 6))]
    facade_bases = [(215, 205, 185), (190, 180, 165), (170, 120, 95), (200, 190, 170), (160, 160, 158),
                    (225, 220, 210), (185, 150, 110), (140, 110, 90), (205, 185, 150)]
    fidx = rng.permutation(len(facade_bases))[: int(rng.integers(4, 7))]
    car_bases = [(230, 230, 232), (20, 20, 24), (150, 152, 158), (95, 98, 104), (160, 25, 25),
                 (25, 55, 130), (35, 75, 45), (200, 190, 170), (120, 20, 30), (60, 110, 170)]
    canopy_bases = [(55, 85, 35), (70, 100, 40), (45, 75, 40), (85, 110, 50), (60, 80, 30)]
    cidx = rng.permutation(len(canopy_bases))[:3]
    return Palette(
        asphalt=asphalt,
        asphalt_patch=_jitter(rng, tuple(np.asarray(asphalt) * patch_k), 0.02),
        parking=_jitter(rng, asphalt, 0.05),
        marking_white=_jitter(rng, (225, 225, 218), 0.04),
        marking_yellow=_jitter(rng, (220, 175, 45), 0.05),
        yellow_centre_lines=bool(rng.random() < 0.4),
        marking_wear=float(rng.uniform(0.05, 0.6)),
        curb=_jitter(rng, (165, 163, 158), 0.06),
        sidewalk=_jitter(rng, (rng.uniform(140, 190),) * 3, 0.06),
        paver_size_m=float(rng.choice([0.3, 0.4, 0.5, 0.6])),
        grass=grass,
        grass_dry=_jitter(rng, (150, 140, 85), 0.08),
        lot=_jitter(rng, (135, 125, 110), 0.08),
        paved_lot=_jitter(rng, (150, 148, 142), 0.08),
        driveway=_jitter(rng, (170, 162, 150), 0.08),
        roofs=tuple(_jitter(rng, roof_bases[i], 0.08) for i in idx),
        flat_roofs=tuple(_jitter(rng, c, 0.06) for c in [(170, 170, 168), (120, 120, 122), (200, 198, 190),
                                                          (80, 80, 84)]),
        facades=tuple(_jitter(rng, facade_bases[i], 0.06) for i in fidx),
        windows=tuple(_jitter(rng, c, 0.08) for c in [(55, 70, 85), (40, 50, 60), (80, 95, 110)]),
        canopies=tuple(_jitter(rng, canopy_bases[i], 0.1) for i in cidx),
        trunk=_jitter(rng, (85, 65, 45), 0.1),
        cars=tuple(car_bases),
    )


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True, eq=False)
class OrientedBox:
    """A box with vertical sides: centre (x, y), yaw of its length axis, z range."""

    centre_xy: tuple[float, float]
    yaw_rad: float
    length_m: float
    width_m: float
    z_min_m: float
    z_max_m: float

    def corners_xy(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hl, hw = self.length_m / 2.0, self.width_m / 2.0
        local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.asarray(self.centre_xy)


@dataclass(frozen=True, eq=False)
class RoadSegment:
    """A road between two intersections; lanes for both directions (right-hand traffic)."""

    segment_id: int
    node_a: int
    node_b: int
    centreline_xy: np.ndarray  # (K, 2) from node_a to node_b
    lanes_per_direction: int
    lane_width_m: float
    parking_width_m: float  # 0 when the road has no parking strips
    sidewalk_width_m: float
    drivable: bool

    @property
    def half_width_m(self) -> float:
        """Centre line to road edge (curb face): lanes plus parking strip."""
        return self.lanes_per_direction * self.lane_width_m + self.parking_width_m

    @property
    def length_m(self) -> float:
        return float(polyline_cumlength(self.centreline_xy)[-1])

    def right_lane_offset_m(self) -> float:
        """Lateral offset (positive = right of travel) of the rightmost travel lane's centre."""
        return self.half_width_m - self.parking_width_m - self.lane_width_m / 2.0


@dataclass(frozen=True, eq=False)
class Intersection:
    node_id: int
    xy: np.ndarray  # (2,)
    segment_ids: tuple[int, ...]
    has_crosswalks: bool
    has_stop_lines: bool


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


def make_car(car_id: int, x_m: float, y_m: float, yaw_rad: float, rgb: RGB, visibility: CarVisibility,
             length_m: float = 4.4, width_m: float = 1.8, height_m: float = 1.5) -> Car:
    """A car as a body box (0.2 m .. 0.55 h) and a shorter, narrower cabin box on top."""
    body = OrientedBox((x_m, y_m), yaw_rad, length_m, width_m, 0.2, 0.6 * height_m)
    back = -0.08 * length_m
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    cabin = OrientedBox((x_m + back * c, y_m + back * s), yaw_rad, 0.55 * length_m, 0.9 * width_m,
                        0.6 * height_m, height_m)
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
        return make_car(self.car_id, x, y, yaw, self.rgb, CarVisibility.GROUND_ONLY,
                        self.length_m, self.width_m, self.height_m)


# --------------------------------------------------------------------------- polylines


def polyline_cumlength(p: np.ndarray) -> np.ndarray:
    """(K, 2) polyline -> (K,) cumulative arc length in metres."""
    seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_sample(p: np.ndarray, s_cum: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) and unit tangents (n, 2) at arc lengths ``s`` (n,)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, s_cum[-1])
    i = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, len(p) - 2)
    d = p[i + 1] - p[i]
    ln = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    f = (s - s_cum[i]) / ln
    return p[i] + d * f[:, None], d / ln[:, None]


def polyline_slice(p: np.ndarray, s_cum: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of the polyline between arc lengths s0 < s1, (M, 2)."""
    a, _ = polyline_sample(p, s_cum, np.array([s0]))
    b, _ = polyline_sample(p, s_cum, np.array([s1]))
    inner = p[(s_cum > s0) & (s_cum < s1)]
    return np.concatenate([a, inner, b], axis=0)


def polyline_offset(p: np.ndarray, offset_left_m: float) -> np.ndarray:
    """Offset a polyline to its left by ``offset_left_m`` (negative = right), (K, 2)."""
    d = np.diff(p, axis=0)
    d = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    vn = np.empty_like(p)
    vn[0], vn[-1] = n[0], n[-1]
    if len(p) > 2:
        m = n[:-1] + n[1:]
        m /= np.maximum(np.hypot(m[:, 0], m[:, 1]), 1e-12)[:, None]
        cosh = np.maximum(np.sum(m * n[1:], axis=1), 0.5)
        vn[1:-1] = m / cosh[:, None]
    return p + offset_left_m * vn


def band_polygon(p: np.ndarray, s_cum: np.ndarray, s0: float, s1: float, left_m: float, right_m: float) -> np.ndarray:
    """Polygon (M, 2) of the band between lateral offsets right_m < left_m and arc lengths s0..s1."""
    part = polyline_slice(p, s_cum, s0, s1)
    return np.concatenate([polyline_offset(part, left_m), polyline_offset(part, right_m)[::-1]], axis=0)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.hypot(v[0], v[1])), 1e-12)


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def _wrap(a: np.ndarray | float) -> np.ndarray | float:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _bezier(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, step_m: float = 0.5) -> np.ndarray:
    approx = float(np.hypot(*(b - a)) + np.hypot(*(c - b)) + np.hypot(*(d - c)))
    u = np.linspace(0.0, 1.0, max(3, int(math.ceil(approx / step_m)) + 1))[:, None]
    return ((1 - u) ** 3) * a + 3 * ((1 - u) ** 2) * u * b + 3 * (1 - u) * u * u * c + (u ** 3) * d


# --------------------------------------------------------------------------- lane graph


@dataclass(frozen=True, eq=False)
class DirectedLane:
    """The rightmost travel lane of a segment in one direction, trimmed before the intersections."""

    lane_id: int
    segment_id: int
    from_node: int
    to_node: int
    centreline_xy: np.ndarray  # (K, 2) in travel direction


@dataclass(frozen=True, eq=False)
class LaneConnector:
    """A smooth path through an intersection from the end of one lane to the start of another."""

    from_lane: int
    to_lane: int
    turn: str  # "straight" | "left" | "right"
    turn_angle_rad: float  # counter-clockwise positive
    path_xy: np.ndarray  # (K, 2)


@dataclass(frozen=True, eq=False)
class RoadGraph:
    """Drivable right-hand lanes and the connectors between them (no U-turns, no dead ends)."""

    lanes: tuple[DirectedLane, ...]
    connectors: tuple[LaneConnector, ...]
    successors: dict[int, tuple[int, ...]]  # lane_id -> connector indices

    def random_route(self, rng: np.random.Generator, min_length_m: float, start_lane: int | None = None,
                     turn_weights: dict[str, float] | None = None) -> list[int]:
        """A random lane sequence of at least ``min_length_m`` lane length (lane ids)."""
        if not self.lanes:
            raise ValueError("the town has no drivable lanes")
        weights = turn_weights or {"straight": 0.6, "left": 0.2, "right": 0.2}
        lane = int(rng.integers(len(self.lanes))) if start_lane is None else start_lane
        route = [lane]
        total = float(polyline_cumlength(self.lanes[lane].centreline_xy)[-1])
        while total < min_length_m:
            options = self.successors[lane]
            w = np.array([weights.get(self.connectors[c].turn, 0.1) for c in options], dtype=np.float64)
            conn = self.connectors[options[int(rng.choice(len(options), p=w / w.sum()))]]
            lane = conn.to_lane
            route.append(lane)
            total += float(polyline_cumlength(self.lanes[lane].centreline_xy)[-1])
        return route

    def connector_between(self, from_lane: int, to_lane: int) -> LaneConnector:
        for c in self.successors[from_lane]:
            if self.connectors[c].to_lane == to_lane:
                return self.connectors[c]
        raise KeyError((from_lane, to_lane))

    def route_path(self, route: list[int], step_m: float = 0.5) -> np.ndarray:
        """Concatenate lanes and connectors of a route into a (K, 2) polyline resampled every step_m."""
        pieces: list[np.ndarray] = []
        for k, lane in enumerate(route):
            pieces.append(self.lanes[lane].centreline_xy)
            if k + 1 < len(route):
                pieces.append(self.connector_between(lane, route[k + 1]).path_xy)
        pts = np.concatenate(pieces, axis=0)
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
        pts = pts[keep]
        s = polyline_cumlength(pts)
        n = max(2, int(math.ceil(s[-1] / step_m)) + 1)
        out, _ = polyline_sample(pts, s, np.linspace(0.0, s[-1], n))
        return out


def path_yaw(path_xy: np.ndarray) -> np.ndarray:
    """(K,) unwrapped tangent yaw (rad) of a polyline (central differences)."""
    d = np.gradient(path_xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


# --------------------------------------------------------------------------- town


@dataclass(frozen=True, eq=False)
class Town:
    """A generated town: layout, lane graph and the ground rasters.

    ``ground_albedo`` (H, W, 3) uint8 RGB and ``ground_labels`` (H, W) uint8 are on
    ``ground_grid``; ``ground_albedo_pyramid[k]`` is the albedo box-filtered by 2^k
    (level 0 is ``ground_albedo``). ``ground_shade`` (h, w) uint8 on ``shade_grid``
    is the sun-lit fraction (255 = lit) of the ground for ``camera_sun_dir``, the
    sun of the ground-level drives (the orthophoto uses its own sun).
    """

    seed: int
    config: TownConfig
    palette: Palette
    grid_rotation_rad: float
    intersections: tuple[Intersection, ...]
    segments: tuple[RoadSegment, ...]
    road_graph: RoadGraph
    buildings: tuple[Building, ...]
    trees: tuple[Tree, ...]
    parked_cars: tuple[Car, ...]
    moving_cars: tuple[MovingCar, ...]
    ground_grid: RasterGrid
    ground_albedo: np.ndarray
    ground_labels: np.ndarray
    ground_albedo_pyramid: tuple[np.ndarray, ...]
    camera_sun_dir: np.ndarray  # (3,) unit vector towards the sun
    shade_grid: RasterGrid
    ground_shade: np.ndarray

    def ground_view_cars(self, time_s: float) -> list[Car]:
        """Cars the ground camera sees at ``time_s``: parked (both + ground-only) and moving."""
        cars = [c for c in self.parked_cars if c.visibility != CarVisibility.SATELLITE_ONLY]
        return cars + [m.car_at(time_s) for m in self.moving_cars]

    def satellite_cars(self) -> list[Car]:
        """Cars in the satellite image: parked (both + satellite-only)."""
        return [c for c in self.parked_cars if c.visibility != CarVisibility.GROUND_ONLY]


# --------------------------------------------------------------------------- street grid


@dataclass
class _Line:
    pos_m: float
    lanes: int
    parking_m: float
    sidewalk_m: float
    amp_m: float = 0.0
    wavelength_m: float = 1.0
    phase_rad: float = 0.0

    def offset(self, t: np.ndarray) -> np.ndarray:
        return self.amp_m * np.sin(2 * np.pi * t / self.wavelength_m + self.phase_rad)


def _draw_lines(rng: np.random.Generator, cfg: TownConfig, extent_m: float, spacing: tuple[float, float]) -> list[_Line]:
    lines: list[_Line] = []
    pos = -extent_m + rng.uniform(0.0, spacing[1])
    while pos < extent_m:
        lanes = 2 if rng.random() < cfg.two_lane_probability else 1
        parking = cfg.parking_width_m if rng.random() < cfg.parking_probability else 0.0
        lines.append(_Line(pos, lanes, parking, float(rng.uniform(*cfg.sidewalk_width_range_m))))
        pos += rng.uniform(*spacing)
    return lines


def _build_street_grid(rng: np.random.Generator, cfg: TownConfig) -> tuple[float, list[np.ndarray], list[dict]]:
    """Nodes (xy) and segment dicts of the rotated, perturbed grid."""
    theta = float(rng.uniform(np.deg2rad(10.0), np.deg2rad(80.0)))
    eu = np.array([math.cos(theta), math.sin(theta)])
    ev = np.array([-math.sin(theta), math.cos(theta)])
    half = cfg.size_m / 2.0
    # small towns get proportionally smaller blocks so that they still hold loops to drive
    k = float(np.clip(cfg.size_m / 450.0, 0.6, 1.0))
    length_range = (cfg.block_length_range_m[0] * k, cfg.block_length_range_m[1] * k)
    width_range = (cfg.block_width_range_m[0] * k, cfg.block_width_range_m[1] * k)
    extent = half * math.sqrt(2.0) + length_range[1]
    ulines = _draw_lines(rng, cfg, extent, length_range)  # roads running along ev
    vlines = _draw_lines(rng, cfg, extent, width_range)  # roads running along eu
    if rng.random() < cfg.curved_avenue_probability:
        central = [i for i, ln in enumerate(ulines) if abs(ln.pos_m) < cfg.size_m / 4.0]
        if central:
            ln = ulines[int(rng.choice(central))]
            ln.amp_m = float(rng.uniform(6.0, 14.0))
            ln.wavelength_m = float(rng.uniform(320.0, 520.0))
            ln.phase_rad = float(rng.uniform(0.0, 2 * np.pi))
            ln.lanes = 2
    keep_r = half + cfg.block_length_range_m[1] * 1.1
    node_index: dict[tuple[int, int], int] = {}
    nodes: list[np.ndarray] = []
    for i, ul in enumerate(ulines):
        for j, vl in enumerate(vlines):
            u = ul.pos_m + float(ul.offset(np.array(vl.pos_m)))
            xy = u * eu + vl.pos_m * ev
            if abs(xy[0]) <= keep_r and abs(xy[1]) <= keep_r:
                node_index[(i, j)] = len(nodes)
                nodes.append(xy)
    segs: list[dict] = []
    for i, ul in enumerate(ulines):
        for j in range(len(vlines) - 1):
            a, b = node_index.get((i, j)), node_index.get((i, j + 1))
            if a is None or b is None:
                continue
            v0, v1 = vlines[j].pos_m, vlines[j + 1].pos_m
            n = 2 if ul.amp_m == 0.0 else max(2, int(math.ceil((v1 - v0) / 5.0)) + 1)
            v = np.linspace(v0, v1, n)
            pts = (ul.pos_m + ul.offset(v))[:, None] * eu + v[:, None] * ev
            segs.append(dict(a=a, b=b, pts=pts, lanes=ul.lanes, parking=ul.parking_m, sidewalk=ul.sidewalk_m))
    for j, vl in enumerate(vlines):
        for i in range(len(ulines) - 1):
            a, b = node_index.get((i, j)), node_index.get((i + 1, j))
            if a is None or b is None:
                continue
            segs.append(dict(a=a, b=b, pts=np.stack([nodes[a], nodes[b]]), lanes=vl.lanes,
                             parking=vl.parking_m, sidewalk=vl.sidewalk_m))
    # remove some interior segments (creates T-junctions and merged blocks)
    deg = np.zeros(len(nodes), dtype=np.int64)
    for s in segs:
        deg[s["a"]] += 1
        deg[s["b"]] += 1
    interior = [k for k, s in enumerate(segs)
                if max(np.abs(nodes[s["a"]]).max(), np.abs(nodes[s["b"]]).max()) < half]
    n_remove = int(round(cfg.missing_segment_fraction * len(interior)))
    removed: set[int] = set()
    for k in rng.permutation(interior):
        if len(removed) >= n_remove:
            break
        s = segs[int(k)]
        if deg[s["a"]] >= 3 and deg[s["b"]] >= 3:
            removed.add(int(k))
            deg[s["a"]] -= 1
            deg[s["b"]] -= 1
    segs = [s for k, s in enumerate(segs) if k not in removed]
    return theta, nodes, segs


def _largest_component(n_nodes: int, edges: list[tuple[int, int]]) -> set[int]:
    parent = list(range(n_nodes))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    counts: dict[int, int] = {}
    for a, b in edges:
        counts[find(a)] = counts.get(find(a), 0) + 1
    if not counts:
        return set()
    best = max(sorted(counts), key=lambda r: counts[r])
    return {k for k, (a, _) in enumerate(edges) if find(a) == best}


class _Topology:
    """Helper with per-node incident segments and clearances."""

    def __init__(self, nodes: list[np.ndarray], segments: list[RoadSegment]):
        self.nodes = nodes
        self.segments = segments
        self.incident: list[list[int]] = [[] for _ in nodes]
        for s in segments:
            self.incident[s.node_a].append(s.segment_id)
            self.incident[s.node_b].append(s.segment_id)

    def cross_half_width(self, node: int, seg_id: int) -> float:
        others = [self.segments[k].half_width_m for k in self.incident[node] if k != seg_id]
        return max(others) if others else 0.0

    def cross_outer_width(self, node: int, seg_id: int, curb_m: float) -> float:
        others = [self.segments[k].half_width_m + curb_m + self.segments[k].sidewalk_width_m
                  for k in self.incident[node] if k != seg_id]
        return max(others) if others else 0.0

    def direction_from(self, node: int, seg: RoadSegment) -> np.ndarray:
        p = seg.centreline_xy
        return _unit(p[1] - p[0]) if seg.node_a == node else _unit(p[-2] - p[-1])


def _lane_clearance(topo: _Topology, node: int, seg: RoadSegment, cfg: TownConfig) -> float:
    return topo.cross_half_width(node, seg.segment_id) + max(cfg.corner_radius_m, 5.5)


def _build_road_graph(topo: _Topology, cfg: TownConfig) -> RoadGraph:
    lanes: list[DirectedLane] = []
    for seg in topo.segments:
        if not seg.drivable:
            continue
        p = seg.centreline_xy
        for direction in (1, -1):
            q = p if direction == 1 else p[::-1]
            frm, to = (seg.node_a, seg.node_b) if direction == 1 else (seg.node_b, seg.node_a)
            s_cum = polyline_cumlength(q)
            s0 = _lane_clearance(topo, frm, seg, cfg)
            s1 = s_cum[-1] - _lane_clearance(topo, to, seg, cfg)
            part = polyline_slice(q, s_cum, s0, s1)
            ln = polyline_offset(part, -seg.right_lane_offset_m())
            lanes.append(DirectedLane(len(lanes), seg.segment_id, frm, to, ln))
    by_from: dict[int, list[DirectedLane]] = {}
    for ln in lanes:
        by_from.setdefault(ln.from_node, []).append(ln)
    connectors: list[LaneConnector] = []
    successors: dict[int, list[int]] = {ln.lane_id: [] for ln in lanes}
    for lin in lanes:
        A = lin.centreline_xy[-1]
        a = _unit(lin.centreline_xy[-1] - lin.centreline_xy[-2])
        for lout in by_from.get(lin.to_node, []):
            if lout.segment_id == lin.segment_id:
                continue  # no U-turns
            B = lout.centreline_xy[0]
            b = _unit(lout.centreline_xy[1] - lout.centreline_xy[0])
            phi = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
            dist = float(np.hypot(*(B - A)))
            la = lb = dist / 3.0
            if abs(phi) > np.deg2rad(20.0):
                m = np.array([[a[0], -b[0]], [a[1], -b[1]]])
                ta, tb = np.linalg.solve(m, B - A)
                if ta > 0 and tb > 0:
                    k = (4.0 / 3.0) * math.tan(abs(phi) / 4.0) / math.tan(abs(phi) / 2.0)
                    la, lb = k * ta, k * tb
            path = _bezier(A, A + la * a, B - lb * b, B)
            turn = "straight" if abs(phi) < np.deg2rad(30.0) else ("left" if phi > 0 else "right")
            successors[lin.lane_id].append(len(connectors))
            connectors.append(LaneConnector(lin.lane_id, lout.lane_id, turn, phi, path))
    return RoadGraph(tuple(lanes), tuple(connectors), {k: tuple(v) for k, v in successors.items()})


def _select_drivable(nodes: list[np.ndarray], segs: list[dict], cfg: TownConfig) -> list[bool]:
    """Segments of the drivable network: inside the drive margin, no dead ends, largest component.

    If the margin leaves no loop (small towns), it is relaxed step by step.
    """
    for margin in (cfg.drive_margin_m, cfg.drive_margin_m / 2.0, 5.0):
        ok = _select_drivable_with_margin(nodes, segs, cfg, margin)
        if sum(ok) >= 3:
            return ok
    return ok


def _select_drivable_with_margin(nodes: list[np.ndarray], segs: list[dict], cfg: TownConfig,
                                 margin_m: float) -> list[bool]:
    inner = cfg.size_m / 2.0 - margin_m
    ok = [bool(np.abs(nodes[s["a"]]).max() <= inner and np.abs(nodes[s["b"]]).max() <= inner) for s in segs]
    while True:
        # a segment must be long enough for both clearances and a straight stretch
        hw = [s["lanes"] * cfg.lane_width_m + s["parking"] for s in segs]
        incident: dict[int, list[int]] = {}
        for k, s in enumerate(segs):
            incident.setdefault(s["a"], []).append(k)
            incident.setdefault(s["b"], []).append(k)
        for k, s in enumerate(segs):
            if not ok[k]:
                continue
            length = float(polyline_cumlength(s["pts"])[-1])
            clear = 0.0
            for n in (s["a"], s["b"]):
                others = [hw[j] for j in incident[n] if j != k]
                clear += (max(others) if others else 0.0) + max(cfg.corner_radius_m, 5.5)
            if length < clear + 10.0:
                ok[k] = False
        deg: dict[int, int] = {}
        for k, s in enumerate(segs):
            if ok[k]:
                deg[s["a"]] = deg.get(s["a"], 0) + 1
                deg[s["b"]] = deg.get(s["b"], 0) + 1
        changed = False
        for k, s in enumerate(segs):
            if ok[k] and (deg[s["a"]] < 2 or deg[s["b"]] < 2):
                ok[k] = False
                changed = True
        if not changed:
            break
    idx = [k for k in range(len(segs)) if ok[k]]
    comp = _largest_component(len(nodes), [(segs[k]["a"], segs[k]["b"]) for k in idx])
    keep = {idx[j] for j in comp}
    return [k in keep for k in range(len(segs))]


# --------------------------------------------------------------------------- ground drawing

# material codes of the working raster (mapped to labels and colours at the end)
_M_GRASS, _M_LOT, _M_PAVED, _M_SIDEWALK, _M_CURB, _M_ROAD, _M_PATCH, _M_PARKING = 1, 2, 3, 4, 5, 6, 7, 8
_M_WHITE, _M_YELLOW, _M_CROSSWALK, _M_DRIVEWAY, _M_GRASS2 = 9, 10, 11, 12, 13
_N_MATERIALS = 14
_MATERIAL_LABEL = np.zeros(256, dtype=np.uint8)
for _m, _l in [(_M_GRASS, Label.GRASS), (_M_LOT, Label.LOT), (_M_PAVED, Label.LOT), (_M_SIDEWALK, Label.SIDEWALK),
               (_M_CURB, Label.CURB), (_M_ROAD, Label.ROAD), (_M_PATCH, Label.ROAD), (_M_PARKING, Label.ROAD),
               (_M_WHITE, Label.LANE_MARKING), (_M_YELLOW, Label.LANE_MARKING), (_M_CROSSWALK, Label.CROSSWALK),
               (_M_DRIVEWAY, Label.DRIVEWAY), (_M_GRASS2, Label.GRASS)]:
    _MATERIAL_LABEL[_m] = int(_l)
_MATERIAL_LABEL[0] = int(Label.GRASS)


def fill_polygons(img: np.ndarray, grid: RasterGrid, polys: list[np.ndarray],
                  value: int | tuple[int, ...]) -> None:
    """Fill town-coordinate polygons (each (K, 2)) into a raster on ``grid``, one by one (union, not XOR)."""
    for p in polys:
        cv2.fillPoly(img, [grid.xy_to_cv(p)], value, cv2.LINE_8, _SHIFT_BITS)


class _Canvas:
    """A uint8 material raster with polygon helpers in town coordinates."""

    def __init__(self, grid: RasterGrid, fill: int):
        self.grid = grid
        self.img = np.full(grid.shape, fill, dtype=np.uint8)

    def polys(self, polys: list[np.ndarray], value: int) -> None:
        fill_polygons(self.img, self.grid, polys, int(value))


def _fillet_polygons(topo: _Topology, node: int, extra_m: float, radius_m: float) -> list[np.ndarray]:
    """Rounded road corners at an intersection (road edge offset by ``extra_m``)."""
    inc = [topo.segments[k] for k in topo.incident[node]]
    if len(inc) < 2:
        return []
    c = topo.nodes[node]
    dirs = [topo.direction_from(node, s) for s in inc]
    ang = np.array([math.atan2(d[1], d[0]) for d in dirs])
    order = np.argsort(ang)
    out: list[np.ndarray] = []
    for k in range(len(order)):
        i, j = int(order[k]), int(order[(k + 1) % len(order)])
        gap = float((ang[j] - ang[i]) % (2 * np.pi))
        if gap > np.deg2rad(150.0) or gap < np.deg2rad(20.0):
            continue
        n1, n2 = _rot90(dirs[i]), _rot90(dirs[j])
        h1, h2 = inc[i].half_width_m + extra_m, inc[j].half_width_m + extra_m
        r = radius_m - extra_m
        m = np.stack([n1, -n2])
        F = np.linalg.solve(m, np.array([h1 + r, h2 + r]))
        Q = np.linalg.solve(m, np.array([h1, h2]))
        t1, t2 = F - r * n1, F + r * n2
        a1 = math.atan2(*(t1 - F)[::-1])
        da = float(_wrap(math.atan2(*(t2 - F)[::-1]) - a1))
        arc_a = a1 + np.linspace(0.0, da, 12)
        arc = F + r * np.stack([np.cos(arc_a), np.sin(arc_a)], axis=1)
        out.append(np.concatenate([Q[None], arc], axis=0) + c)
    return out


@dataclass
class _Plot:
    polygon: np.ndarray
    material: int


def _draw_markings(canvas: _Canvas, topo: _Topology, inters: list[Intersection], cfg: TownConfig,
                   palette: Palette, rng: np.random.Generator) -> None:
    white: list[np.ndarray] = []
    yellow: list[np.ndarray] = []
    zebra: list[np.ndarray] = []
    patches: list[np.ndarray] = []
    parking: list[np.ndarray] = []
    centre_list = yellow if palette.yellow_centre_lines else white
    for seg in topo.segments:
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = float(s_cum[-1])
        hw = seg.half_width_m
        ends = []
        for node, at_start in ((seg.node_a, True), (seg.node_b, False)):
            ch = topo.cross_half_width(node, seg.segment_id)
            x = inters[node]
            zebra_s0 = ch + 1.0
            stop_s = ch + (5.0 if x.has_crosswalks else 1.5)
            mark_s = stop_s + (0.6 if x.has_stop_lines else 0.0)
            ends.append((zebra_s0, stop_s, mark_s, x, at_start))
        s_start, s_end = ends[0][2], L - ends[1][2]
        if s_end - s_start < 2.0:
            continue
        # crosswalks and stop lines
        for zebra_s0, stop_s, _, x, at_start in ends:
            if x.has_crosswalks:
                for lat in np.arange(-hw + 0.3, hw - 0.3, 1.0):
                    a0, a1 = (zebra_s0, zebra_s0 + 3.0) if at_start else (L - zebra_s0 - 3.0, L - zebra_s0)
                    zebra.append(band_polygon(p, s_cum, a0, a1, lat + 0.5, lat))
            if x.has_stop_lines:
                # incoming traffic: at the start node it travels b->a, on the left side of p
                lanes_m = hw - seg.parking_width_m
                if at_start:
                    white.append(band_polygon(p, s_cum, stop_s, stop_s + 0.4, lanes_m, 0.1))
                else:
                    white.append(band_polygon(p, s_cum, L - stop_s - 0.4, L - stop_s, -0.1, -lanes_m))
        # centre line: double solid on 2-lane roads, dashed otherwise
        if seg.lanes_per_direction >= 2:
            for off in (0.12, -0.12):
                centre_list.append(band_polygon(p, s_cum, s_start, s_end, off + 0.06, off - 0.06))
        else:
            for s in np.arange(s_start, s_end - 3.0, 9.0):
                centre_list.append(band_polygon(p, s_cum, s, s + 3.0, 0.07, -0.07))
        # dashed lane dividers
        for k in range(1, seg.lanes_per_direction):
            for sign in (1.0, -1.0):
                off = sign * k * seg.lane_width_m
                for s in np.arange(s_start + 1.0, s_end - 3.0, 9.0):
                    white.append(band_polygon(p, s_cum, s, s + 3.0, off + 0.07, off - 0.07))
        # solid edge lines (roads without parking) or parking strips
        for sign in (1.0, -1.0):
            if seg.parking_width_m > 0:
                off0 = sign * (hw - seg.parking_width_m)
                parking.append(band_polygon(p, s_cum, s_start, s_end, max(off0, sign * hw), min(off0, sign * hw)))
                white.append(band_polygon(p, s_cum, s_start, s_end, off0 + 0.06, off0 - 0.06))
            elif seg.lanes_per_direction >= 2 or rng.random() < 0.5:
                off = sign * (hw - 0.35)
                white.append(band_polygon(p, s_cum, s_start, s_end, off + 0.07, off - 0.07))
        # asphalt repair patches
        for _ in range(int(rng.poisson(L / 60.0))):
            s = float(rng.uniform(0.0, L))
            ln = float(rng.uniform(1.5, 8.0))
            lat = float(rng.uniform(-hw + 0.5, hw - 0.5))
            wd = float(rng.uniform(0.8, 3.0))
            patches.append(band_polygon(p, s_cum, s, min(L, s + ln), min(hw, lat + wd / 2), max(-hw, lat - wd / 2)))
    canvas.polys(parking, _M_PARKING)
    canvas.polys(patches, _M_PATCH)
    canvas.polys(white, _M_WHITE)
    canvas.polys(yellow, _M_YELLOW)
    canvas.polys(zebra, _M_CROSSWALK)


def _smooth_noise(rng: np.random.Generator, grid: RasterGrid, sigma_px: float) -> np.ndarray:
    n = rng.standard_normal(grid.shape).astype(np.float32)
    if sigma_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return (n / max(float(n.std()), 1e-6)).astype(np.float32)


def _noise_grid(grid: RasterGrid, mpp: float) -> RasterGrid:
    n_r = int(math.ceil(grid.height_px * grid.metres_per_pixel / mpp)) + 2
    n_c = int(math.ceil(grid.width_px * grid.metres_per_pixel / mpp)) + 2
    return RasterGrid(grid.x_min_m - mpp, grid.y_max_m + mpp, mpp, n_r, n_c)


def _colourise(materials: np.ndarray, grid: RasterGrid, palette: Palette, theta: float,
               rng: np.random.Generator, strip_rows: int = 256) -> np.ndarray:
    """Material raster -> (H, W, 3) uint8 albedo; converts ``materials`` to labels in place."""
    lut = np.zeros((256, 3), dtype=np.float32)
    amp = np.zeros((256, 4), dtype=np.float32)  # noise amplitudes: 0.5 m, 4 m, 0.25 m, per-pixel
    spec = {
        _M_GRASS: (palette.grass, (0.10, 0.10, 0.10, 0.16)),
        _M_GRASS2: (palette.grass, (0.10, 0.10, 0.10, 0.16)),
        _M_LOT: (palette.lot, (0.08, 0.06, 0.08, 0.14)),
        _M_PAVED: (palette.paved_lot, (0.05, 0.05, 0.04, 0.06)),
        _M_SIDEWALK: (palette.sidewalk, (0.04, 0.04, 0.04, 0.05)),
        _M_CURB: (palette.curb, (0.03, 0.03, 0.03, 0.05)),
        _M_ROAD: (palette.asphalt, (0.04, 0.07, 0.04, 0.07)),
        _M_PATCH: (palette.asphalt_patch, (0.03, 0.03, 0.03, 0.06)),
        _M_PARKING: (palette.parking, (0.04, 0.07, 0.04, 0.07)),
        _M_WHITE: (palette.marking_white, (0.02, 0.02, 0.03, 0.04)),
        _M_YELLOW: (palette.marking_yellow, (0.02, 0.02, 0.03, 0.04)),
        _M_CROSSWALK: (palette.marking_white, (0.02, 0.02, 0.03, 0.04)),
        _M_DRIVEWAY: (palette.driveway, (0.04, 0.04, 0.04, 0.06)),
    }
    for m, (rgb, a) in spec.items():
        lut[m] = np.asarray(rgb, dtype=np.float32)
        amp[m] = a
    lut[0], amp[0] = lut[_M_GRASS], amp[_M_GRASS]
    g_a, g_b, g_c = _noise_grid(grid, 0.5), _noise_grid(grid, 4.0), _noise_grid(grid, 0.25)
    n_a = _smooth_noise(rng, g_a, 1.5)
    n_b = _smooth_noise(rng, g_b, 1.5)
    n_c = _smooth_noise(rng, g_c, 1.0)
    asphalt = np.asarray(palette.asphalt, dtype=np.float32)
    dry = np.asarray(palette.grass_dry, dtype=np.float32)
    # per-material mixing target: dry grass for grass, asphalt for (worn) markings
    is_grass = np.zeros(256, dtype=np.float32)
    is_grass[[0, _M_GRASS, _M_GRASS2]] = 1.0
    is_mark = np.zeros(256, dtype=np.float32)
    is_mark[[_M_WHITE, _M_YELLOW, _M_CROSSWALK]] = 1.0
    mix_lut = lut.copy()
    mix_lut[is_grass > 0] = dry
    mix_lut[is_mark > 0] = asphalt
    lut_c = [np.ascontiguousarray(lut[:, c]) for c in range(3)]
    mix_c = [np.ascontiguousarray(mix_lut[:, c] - lut[:, c]) for c in range(3)]
    amp_c = [np.ascontiguousarray(amp[:, k]) for k in range(4)]
    joint = palette.paver_size_m
    ct, st = math.cos(theta), math.sin(theta)
    albedo = np.empty(grid.shape + (3,), dtype=np.uint8)
    H, W = grid.shape
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    wear = np.float32(palette.marking_wear)
    for r0 in range(0, H, strip_rows):
        h = min(strip_rows, H - r0)
        mat = materials[r0:r0 + h]
        fa = cv2.warpAffine(n_a, grid.affine_from(g_a, r0), (W, h), flags=flags)
        fb = cv2.warpAffine(n_b, grid.affine_from(g_b, r0), (W, h), flags=flags)
        fc = cv2.warpAffine(n_c, grid.affine_from(g_c, r0), (W, h), flags=flags)
        hf = rng.integers(0, 256, size=(h, W), dtype=np.uint8).astype(np.float32)
        hf -= 127.5
        hf *= 1.0 / 73.9
        factor = 1.0 + amp_c[0][mat] * fa
        factor += amp_c[1][mat] * fb
        factor += amp_c[2][mat] * fc
        factor += amp_c[3][mat] * hf
        # mixing weight: dry grass patches, worn markings
        wmix = np.clip(0.5 * fb + 0.25 * fa - 0.2, 0.0, 1.0)
        wmix *= is_grass[mat]
        wm = np.clip(wear * (0.6 + 0.8 * fc + 0.3 * hf), 0.0, 0.95)
        wm *= is_mark[mat]
        wmix += wm
        # paver joints on sidewalks
        sm = np.nonzero(mat == _M_SIDEWALK)
        if sm[0].size:
            x, y = grid.pixel_to_xy(sm[0] + r0, sm[1])
            u = (x * ct + y * st) / joint
            v = (-x * st + y * ct) / joint
            jn = ((u - np.floor(u)) < 0.08) | ((v - np.floor(v)) < 0.08)
            factor[sm] *= np.where(jn, 0.78, 1.0).astype(np.float32)
        for c in range(3):
            col = mix_c[c][mat]
            col *= wmix
            col += lut_c[c][mat]
            col *= factor
            np.clip(col, 0.0, 255.0, out=col)
            albedo[r0:r0 + h, :, c] = col
        materials[r0:r0 + h] = _MATERIAL_LABEL[mat]
    return albedo


# --------------------------------------------------------------------------- placement


class _Occupancy:
    """A coarse (0.5 m) occupancy mask used to place objects without overlaps."""

    def __init__(self, size_m: float, margin_m: float, mpp: float = 0.5):
        n = int(math.ceil((size_m + 2 * margin_m) / mpp))
        self.grid = RasterGrid(-size_m / 2 - margin_m, size_m / 2 + margin_m, mpp, n, n)
        self.mask = np.zeros(self.grid.shape, dtype=np.uint8)

    def _crop(self, poly: np.ndarray) -> tuple[int, int, int, int]:
        rows, cols = self.grid.xy_to_pixel(poly[:, 0], poly[:, 1])
        r0, r1 = int(np.floor(rows.min())) - 1, int(np.ceil(rows.max())) + 2
        c0, c1 = int(np.floor(cols.min())) - 1, int(np.ceil(cols.max())) + 2
        return max(r0, 0), min(r1, self.grid.height_px), max(c0, 0), min(c1, self.grid.width_px)

    def is_free(self, poly: np.ndarray) -> bool:
        r0, r1, c0, c1 = self._crop(poly)
        if r1 <= r0 or c1 <= c0:
            return False  # outside the placement area
        cand = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
        pts = self.grid.xy_to_cv(poly) - np.array([c0, r0], dtype=np.int32) * int(_SHIFT_SCALE)
        cv2.fillPoly(cand, [pts], 1, cv2.LINE_8, _SHIFT_BITS)
        return not bool(np.any(cand & self.mask[r0:r1, c0:c1]))

    def add(self, polys: list[np.ndarray]) -> None:
        fill_polygons(self.mask, self.grid, polys, 1)


def _rect(centre: np.ndarray, t: np.ndarray, along0: float, along1: float, lat0: float, lat1: float) -> np.ndarray:
    n = _rot90(t)
    return np.array([centre + a * t + b * n for a, b in ((along0, lat0), (along1, lat0), (along1, lat1), (along0, lat1))])


def _box_from_local(centre: np.ndarray, t: np.ndarray, along0: float, along1: float, lat0: float, lat1: float,
                    z1: float) -> OrientedBox:
    n = _rot90(t)
    c = centre + 0.5 * (along0 + along1) * t + 0.5 * (lat0 + lat1) * n
    return OrientedBox((float(c[0]), float(c[1])), math.atan2(t[1], t[0]), abs(along1 - along0), abs(lat1 - lat0),
                       0.0, z1)


def _ccw(poly: np.ndarray) -> np.ndarray:
    area = 0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    return poly if area > 0 else poly[::-1].copy()


def _place_buildings(rng: np.random.Generator, cfg: TownConfig, palette: Palette, topo: _Topology,
                     occ: _Occupancy) -> tuple[list[Building], list[_Plot], list[np.ndarray], list[tuple[int, int, float, float]]]:
    """Buildings along both sides of every segment; also yard plots, driveways and driveway intervals."""
    buildings: list[Building] = []
    plots: list[_Plot] = []
    driveways: list[np.ndarray] = []
    driveway_spans: list[tuple[int, int, float, float]] = []  # (segment, side, s0, s1)
    half = cfg.size_m / 2 + cfg.object_margin_m
    gap_scale = float(rng.uniform(0.3, 1.5))
    lo, hi = cfg.building_height_range_m
    centre_boost = float(rng.uniform(0.2, 0.8))
    for seg in topo.segments:
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = float(s_cum[-1])
        edge = seg.half_width_m + cfg.curb_width_m + seg.sidewalk_width_m
        for side in (1.0, -1.0):
            s = topo.cross_outer_width(seg.node_a, seg.segment_id, cfg.curb_width_m) + rng.uniform(0.5, 4.0)
            s_stop = L - topo.cross_outer_width(seg.node_b, seg.segment_id, cfg.curb_width_m) - 0.5
            while s < s_stop - 6.0:
                w = float(rng.uniform(*cfg.building_frontage_range_m))
                w = min(w, s_stop - s)
                gap = float(rng.exponential(3.0 * gap_scale))
                (mid,), (t,) = polyline_sample(p, s_cum, np.array([s + w / 2]))
                if side < 0:
                    t = -t  # local frame: t along the frontage, rot90(t) pointing away from the road
                if np.abs(mid).max() > half:
                    s += w + gap
                    continue
                setback = float(rng.uniform(*cfg.building_setback_range_m))
                depth = float(rng.uniform(*cfg.building_depth_range_m))
                lat0 = edge + setback
                r_c = float(np.hypot(*mid)) / (cfg.size_m / 2)
                height = lo + (hi - lo) * float(rng.beta(1.6, 3.0)) * (1.0 + centre_boost * math.exp(-2.0 * r_c * r_c))
                height = float(np.clip(height, lo, hi))
                placed = False
                for d in (depth, 0.6 * depth):
                    if d < 6.0:
                        continue
                    l_shape = rng.random() < cfg.l_shape_probability and w > 12.0 and d > 12.0
                    if l_shape:
                        d1 = float(rng.uniform(0.45, 0.65)) * d
                        w2 = float(rng.uniform(0.35, 0.6)) * w
                        right = rng.random() < 0.5
                        a0, a1 = (-w / 2, -w / 2 + w2) if not right else (w / 2 - w2, w / 2)
                        h2 = height * float(rng.uniform(0.6, 1.0))
                        parts = (_box_from_local(mid, t, -w / 2, w / 2, lat0, lat0 + d1, height),
                                 _box_from_local(mid, t, a0, a1, lat0 + d1 - 0.01, lat0 + d, h2))
                        n = _rot90(t)
                        loc = [(-w / 2, lat0), (w / 2, lat0), (w / 2, lat0 + d1), (a1, lat0 + d1), (a1, lat0 + d),
                               (a0, lat0 + d), (a0, lat0 + d1), (-w / 2, lat0 + d1)]
                        fp = np.array([mid + a * t + b * n for a, b in loc])
                        fp = np.array([q for k, q in enumerate(fp) if k == 0 or np.hypot(*(q - fp[k - 1])) > 1e-3])
                    else:
                        parts = (_box_from_local(mid, t, -w / 2, w / 2, lat0, lat0 + d, height),)
                        fp = _rect(mid, t, -w / 2, w / 2, lat0, lat0 + d)
                    fp = _ccw(fp)
                    if not occ.is_free(fp):
                        continue
                    grown = _rect(mid, t, -w / 2 - 0.6, w / 2 + 0.6, lat0 - 0.6, lat0 + d + 0.6)
                    occ.add([grown])
                    buildings.append(_make_building(rng, len(buildings), fp, parts, height, palette))
                    plot_mat = int(rng.choice([_M_GRASS2, _M_PAVED, _M_LOT, _M_GRASS2]))
                    plots.append(_Plot(_rect(mid, t, -w / 2 - gap / 2, w / 2 + gap / 2, edge, lat0 + d + 2.0), plot_mat))
                    if setback >= 3.0 and rng.random() < 0.35:
                        along = float(rng.uniform(-w / 2 + 1.5, w / 2 - 1.5))
                        driveways.append(_rect(mid, t, along - 1.5, along + 1.5,
                                               seg.half_width_m + cfg.curb_width_m, lat0))
                        s_dw = s + w / 2 + (along if side > 0 else -along)
                        driveway_spans.append((seg.segment_id, int(side), s_dw - 2.5, s_dw + 2.5))
                    placed = True
                    break
                s += (w if placed else 3.0) + gap
    return buildings, plots, driveways, driveway_spans


def _make_building(rng: np.random.Generator, bid: int, fp: np.ndarray, parts: tuple[OrientedBox, ...],
                   height: float, palette: Palette) -> Building:
    if height > 12.0:
        roof_type = "flat" if rng.random() < 0.85 else "hip"
    else:
        roof_type = str(rng.choice(["flat", "gable", "gable", "hip"]))
    roof_rgb = palette.flat_roofs[int(rng.integers(len(palette.flat_roofs)))] if roof_type == "flat" else \
        palette.roofs[int(rng.integers(len(palette.roofs)))]
    structures: list[OrientedBox] = []
    if roof_type == "flat":
        main = parts[0]
        for _ in range(int(rng.integers(0, 4))):
            ln, wd = float(rng.uniform(1.0, 3.5)), float(rng.uniform(1.0, 2.5))
            if ln > main.length_m - 2 or wd > main.width_m - 2:
                continue
            u = float(rng.uniform(-(main.length_m - ln) / 2 + 0.5, (main.length_m - ln) / 2 - 0.5))
            v = float(rng.uniform(-(main.width_m - wd) / 2 + 0.5, (main.width_m - wd) / 2 - 0.5))
            c, s = math.cos(main.yaw_rad), math.sin(main.yaw_rad)
            cx = main.centre_xy[0] + u * c - v * s
            cy = main.centre_xy[1] + u * s + v * c
            structures.append(OrientedBox((cx, cy), main.yaw_rad, ln, wd, main.z_max_m,
                                          main.z_max_m + float(rng.uniform(0.8, 2.0))))
    return Building(
        building_id=bid, footprint_xy=fp, height_m=height, parts=parts, roof_type=roof_type, roof_rgb=roof_rgb,
        facade_rgb=_jitter(rng, palette.facades[int(rng.integers(len(palette.facades)))], 0.05),
        window_rgb=palette.windows[int(rng.integers(len(palette.windows)))],
        floor_height_m=float(rng.uniform(2.8, 3.6)), window_spacing_m=float(rng.uniform(2.2, 4.0)),
        window_width_frac=float(rng.uniform(0.35, 0.6)), window_height_frac=float(rng.uniform(0.35, 0.55)),
        has_shopfront=bool(height > 8.0 and rng.random() < 0.3), roof_structures=tuple(structures))


def _make_tree(rng: np.random.Generator, tid: int, xy: np.ndarray, palette: Palette, scale: float = 1.0) -> Tree:
    r = float(rng.uniform(2.0, 4.2)) * scale
    trunk_h = float(rng.uniform(1.8, 3.5))
    rz = r * float(rng.uniform(0.8, 1.25))
    cz = trunk_h + 0.8 * rz
    canopies = [Canopy((float(xy[0]), float(xy[1]), cz), r, rz)]
    for _ in range(int(rng.integers(0, 3))):
        ang = rng.uniform(0, 2 * np.pi)
        off = r * float(rng.uniform(0.3, 0.55))
        rr = r * float(rng.uniform(0.5, 0.75))
        canopies.append(Canopy((float(xy[0] + off * math.cos(ang)), float(xy[1] + off * math.sin(ang)),
                                cz + float(rng.uniform(-0.3, 0.6)) * rz), rr, rr * float(rng.uniform(0.8, 1.2))))
    rgb = _jitter(rng, palette.canopies[int(rng.integers(len(palette.canopies)))], 0.1)
    return Tree(tid, (float(xy[0]), float(xy[1])), float(rng.uniform(0.12, 0.25)), trunk_h, tuple(canopies), rgb,
                palette.trunk)


def _place_trees_and_cars(rng: np.random.Generator, cfg: TownConfig, palette: Palette, topo: _Topology,
                          occ: _Occupancy, driveway_spans: list[tuple[int, int, float, float]],
                          driveways: list[np.ndarray]) -> tuple[list[Tree], list[Car]]:
    trees: list[Tree] = []
    cars: list[Car] = []
    half = cfg.size_m / 2 + cfg.object_margin_m
    spans: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for sid, side, a, b in driveway_spans:
        spans.setdefault((sid, side), []).append((a, b))

    def blocked(sid: int, side: int, s: float) -> bool:
        return any(a <= s <= b for a, b in spans.get((sid, side), []))

    def visibility() -> CarVisibility:
        u = rng.random()
        if u < cfg.ground_only_car_fraction:
            return CarVisibility.GROUND_ONLY
        if u < cfg.ground_only_car_fraction + cfg.satellite_only_car_fraction:
            return CarVisibility.SATELLITE_ONLY
        return CarVisibility.BOTH

    def car_colour() -> RGB:
        return _jitter(rng, palette.cars[int(rng.integers(len(palette.cars)))], 0.05)

    tree_scale = float(rng.uniform(0.8, 1.2))
    for seg in topo.segments:
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = float(s_cum[-1])
        hw = seg.half_width_m
        for side in (1, -1):
            clear_a = topo.cross_outer_width(seg.node_a, seg.segment_id, cfg.curb_width_m) + 3.0
            clear_b = L - topo.cross_outer_width(seg.node_b, seg.segment_id, cfg.curb_width_m) - 3.0
            # street trees near the curb
            if seg.sidewalk_width_m >= 2.0 and rng.random() < cfg.street_tree_probability:
                s = clear_a + float(rng.uniform(0.0, 5.0))
                while s < clear_b:
                    (xy,), (t,) = polyline_sample(p, s_cum, np.array([s]))
                    pos = xy + side * (hw + cfg.curb_width_m + 0.8) * _rot90(t)
                    if np.abs(pos).max() < half and not blocked(seg.segment_id, side, s):
                        trees.append(_make_tree(rng, len(trees), pos, palette, tree_scale))
                    s += float(rng.uniform(*cfg.tree_spacing_range_m))
            # parked cars in the parking strips
            if seg.parking_width_m > 0:
                s0 = topo.cross_half_width(seg.node_a, seg.segment_id) + 10.0
                s1 = L - topo.cross_half_width(seg.node_b, seg.segment_id) - 10.0
                for s in np.arange(s0, s1, 6.0):
                    if rng.random() >= cfg.parked_car_density or blocked(seg.segment_id, side, s):
                        continue
                    sj = float(s + rng.uniform(-0.6, 0.6))
                    (xy,), (t,) = polyline_sample(p, s_cum, np.array([sj]))
                    n = _rot90(t)
                    pos = xy + side * (hw - seg.parking_width_m / 2 + float(rng.uniform(-0.1, 0.1))) * n
                    if np.abs(pos).max() > half:
                        continue
                    yaw = math.atan2(t[1], t[0]) if side < 0 else math.atan2(-t[1], -t[0])
                    yaw += float(rng.normal(0.0, 0.02))
                    cars.append(make_car(len(cars), float(pos[0]), float(pos[1]), yaw, car_colour(), visibility(),
                                         float(rng.uniform(4.0, 4.9)), float(rng.uniform(1.7, 1.9)),
                                         float(rng.uniform(1.4, 1.7))))
    # cars on driveways
    for dw in driveways:
        if rng.random() > 0.5:
            continue
        a, b = 0.5 * (dw[0] + dw[1]), 0.5 * (dw[2] + dw[3])  # road end, building end
        ln = float(np.hypot(*(b - a)))
        if ln < 6.5:
            continue
        t = _unit(b - a)
        pos = a + t * (ln - 3.2)
        yaw = math.atan2(t[1], t[0]) + (np.pi if rng.random() < 0.5 else 0.0)
        cars.append(make_car(len(cars), float(pos[0]), float(pos[1]), float(yaw), car_colour(), visibility()))
    # yard trees
    area_ha = (cfg.size_m + 2 * cfg.object_margin_m) ** 2 / 1e4
    n_yard = int(rng.poisson(cfg.yard_trees_per_hectare * area_ha))
    for _ in range(n_yard):
        xy = rng.uniform(-half, half, 2)
        r = 3.0 * tree_scale
        circle = xy + r * np.stack([np.cos(np.linspace(0, 2 * np.pi, 9)[:-1]), np.sin(np.linspace(0, 2 * np.pi, 9)[:-1])], 1)
        if occ.is_free(circle):
            trees.append(_make_tree(rng, len(trees), xy, palette, tree_scale))
            occ.add([circle])
    return trees, cars


def _make_moving_cars(rng: np.random.Generator, cfg: TownConfig, palette: Palette, graph: RoadGraph) -> list[MovingCar]:
    out: list[MovingCar] = []
    if not graph.lanes:
        return out
    for k in range(cfg.moving_car_count):
        route = graph.random_route(rng, 2500.0)
        path = graph.route_path(route, step_m=1.0)
        s = polyline_cumlength(path)
        out.append(MovingCar(k, path, s, path_yaw(path), float(rng.uniform(*cfg.moving_car_speed_range_mps)),
                             float(rng.uniform(0.0, s[-1])),
                             _jitter(rng, palette.cars[int(rng.integers(len(palette.cars)))], 0.05)))
    return out


# --------------------------------------------------------------------------- shadows


def ground_shadow_polygons(buildings: tuple[Building, ...] | list[Building], trees: tuple[Tree, ...] | list[Tree],
                           cars: list[Car], sun_dir: np.ndarray) -> list[np.ndarray]:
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
    along_dir = _unit(k) if np.hypot(*k) > 1e-9 else np.array([1.0, 0.0])
    across_dir = _rot90(along_dir)
    ang = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    for t in trees:
        for cp in t.canopies:
            cx, cy, cz = cp.centre_xyz
            centre = np.array([cx, cy]) + cz * k
            along = math.sqrt((cp.radius_xy_m * math.sin(elev)) ** 2 + (cp.radius_z_m * math.cos(elev)) ** 2) / math.sin(elev)
            polys.append(centre + np.cos(ang)[:, None] * along * along_dir + np.sin(ang)[:, None] * cp.radius_xy_m * across_dir)
    return polys


def rasterize_shadows(polys: list[np.ndarray], grid: RasterGrid, blur_m: float = 0.3) -> np.ndarray:
    """(H, W) float32 shadow fraction in [0, 1] of the given polygons on ``grid``."""
    mask = np.zeros(grid.shape, dtype=np.uint8)
    fill_polygons(mask, grid, polys, 255)
    out = mask.astype(np.float32) / 255.0
    sigma = blur_m / grid.metres_per_pixel
    if sigma > 0.3:
        out = cv2.GaussianBlur(out, (0, 0), sigma)
    return out


def sun_direction(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    """(3,) unit vector towards the sun (azimuth counter-clockwise from east)."""
    ce = math.cos(elevation_rad)
    return np.array([ce * math.cos(azimuth_rad), ce * math.sin(azimuth_rad), math.sin(elevation_rad)])


# --------------------------------------------------------------------------- main entry


def _build_pyramid(albedo: np.ndarray, levels: int) -> tuple[np.ndarray, ...]:
    out = [albedo]
    for _ in range(levels):
        prev = out[-1]
        h, w = prev.shape[:2]
        if h % 2 or w % 2 or h < 8:
            break
        out.append(cv2.resize(prev, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return tuple(out)


def _shade_grid(ground: RasterGrid, target_mpp: float = 0.2) -> RasterGrid:
    factor = 1
    while factor * 2 * ground.metres_per_pixel <= target_mpp + 1e-9 and ground.height_px % (factor * 2) == 0:
        factor *= 2
    return ground.coarser(factor)


def generate_town(seed: int, config: TownConfig | None = None) -> Town:
    """Generate a town deterministically from ``seed`` (same seed -> identical town)."""
    cfg = config or TownConfig()
    root = np.random.SeedSequence([int(seed), 0x70E1])
    rng_layout, rng_objects, rng_texture, rng_cars, rng_sun = (np.random.default_rng(s) for s in root.spawn(5))
    palette = make_palette(rng_layout)
    for _attempt in range(8):  # redraw the grid in the rare case it holds no loop to drive
        theta, nodes, raw = _build_street_grid(rng_layout, cfg)
        drivable = _select_drivable(nodes, raw, cfg)
        if sum(drivable) >= 3:
            break
    segments = [RoadSegment(k, s["a"], s["b"], s["pts"], s["lanes"], cfg.lane_width_m, s["parking"], s["sidewalk"],
                            drivable[k]) for k, s in enumerate(raw)]
    topo = _Topology(nodes, segments)
    inters = [Intersection(k, nodes[k], tuple(topo.incident[k]),
                           bool(len(topo.incident[k]) >= 3 and rng_layout.random() < cfg.crosswalk_probability),
                           bool(len(topo.incident[k]) >= 3 and rng_layout.random() < cfg.stop_line_probability))
              for k in range(len(nodes))]
    graph = _build_road_graph(topo, cfg)

    # occupancy for object placement: roads + curbs + sidewalks (+0.5 m)
    occ = _Occupancy(cfg.size_m, cfg.object_margin_m + 30.0)
    road_bands = []
    for seg in segments:
        s_cum = polyline_cumlength(seg.centreline_xy)
        outer = seg.half_width_m + cfg.curb_width_m + seg.sidewalk_width_m + 0.5
        road_bands.append(band_polygon(seg.centreline_xy, s_cum, 0.0, s_cum[-1], outer, -outer))
    occ.add(road_bands)
    for k in range(len(nodes)):
        occ.add(_fillet_polygons(topo, k, cfg.curb_width_m + 0.5, cfg.corner_radius_m))
    buildings, plots, driveways, dw_spans = _place_buildings(rng_objects, cfg, palette, topo, occ)
    trees, parked = _place_trees_and_cars(rng_objects, cfg, palette, topo, occ, dw_spans, driveways)
    moving = _make_moving_cars(rng_cars, cfg, palette, graph)

    # ground raster
    grid = RasterGrid.covering_square(cfg.size_m, cfg.ground_metres_per_pixel, multiple_of=32)
    canvas = _Canvas(grid, _M_GRASS)
    lots = []
    for _ in range(int(rng_texture.poisson(cfg.size_m ** 2 / 2.5e4))):
        c = rng_texture.uniform(-cfg.size_m / 2, cfg.size_m / 2, 2)
        a = rng_texture.uniform(0, np.pi)
        t = np.array([math.cos(a), math.sin(a)])
        lots.append(_rect(c, t, -rng_texture.uniform(5, 25), rng_texture.uniform(5, 25), -rng_texture.uniform(4, 15),
                          rng_texture.uniform(4, 15)))
    canvas.polys(lots, _M_LOT)
    for mat in (_M_GRASS2, _M_PAVED, _M_LOT):
        canvas.polys([pl.polygon for pl in plots if pl.material == mat], mat)
    sidewalks, curbs, roads = [], [], []
    for seg in segments:
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = s_cum[-1]
        hw = seg.half_width_m
        sw = hw + cfg.curb_width_m + seg.sidewalk_width_m
        sidewalks.append(band_polygon(p, s_cum, 0.0, L, sw, -sw))
        curbs.append(band_polygon(p, s_cum, 0.0, L, hw + cfg.curb_width_m, -hw - cfg.curb_width_m))
        roads.append(band_polygon(p, s_cum, 0.0, L, hw, -hw))
    canvas.polys(sidewalks, _M_SIDEWALK)
    canvas.polys(driveways, _M_DRIVEWAY)
    canvas.polys(curbs, _M_CURB)
    for k in range(len(nodes)):
        canvas.polys(_fillet_polygons(topo, k, cfg.curb_width_m, cfg.corner_radius_m), _M_CURB)
    canvas.polys(roads, _M_ROAD)
    for k in range(len(nodes)):
        canvas.polys(_fillet_polygons(topo, k, 0.0, cfg.corner_radius_m), _M_ROAD)
    _draw_markings(canvas, topo, inters, cfg, palette, rng_texture)
    materials = canvas.img
    albedo = _colourise(materials, grid, palette, theta, rng_texture)
    labels = materials  # converted in place
    pyramid = _build_pyramid(albedo, 5)

    # the drives' sun and its ground shadows
    sun = sun_direction(float(rng_sun.uniform(0, 2 * np.pi)), float(np.deg2rad(rng_sun.uniform(30.0, 60.0))))
    sgrid = _shade_grid(grid)
    ground_cars = [c for c in parked if c.visibility != CarVisibility.SATELLITE_ONLY]
    shadow = rasterize_shadows(ground_shadow_polygons(buildings, trees, ground_cars, sun), sgrid)
    shade = np.round((1.0 - shadow) * 255.0).astype(np.uint8)
    _LOG.debug("town %d: %d segments, %d buildings, %d trees, %d parked cars", seed, len(segments), len(buildings),
               len(trees), len(parked))
    return Town(int(seed), cfg, palette, theta, tuple(inters), tuple(segments), graph, tuple(buildings), tuple(trees),
                tuple(parked), tuple(moving), grid, albedo, labels, pyramid, sun, sgrid, shade)


def flat_town(albedo: np.ndarray, labels: np.ndarray, metres_per_pixel: float, seed: int = 0) -> Town:
    """A town with only the given ground raster (square, centred at the origin); for tests and calibration."""
    h, w = labels.shape
    if h != w:
        raise ValueError("flat_town needs a square raster")
    size = h * metres_per_pixel
    cfg = TownConfig(size_m=size, ground_metres_per_pixel=metres_per_pixel, moving_car_count=0)
    grid = RasterGrid(-size / 2, size / 2, metres_per_pixel, h, w)
    palette = make_palette(np.random.default_rng(seed))
    sun = sun_direction(0.3, math.radians(45.0))
    levels = 0
    while (h >> (levels + 1)) << (levels + 1) == h and levels < 5 and (h >> (levels + 1)) >= 8:
        levels += 1
    sgrid = grid
    return Town(seed, cfg, palette, 0.0, (), (), RoadGraph((), (), {}), (), (), (), (), grid,
                np.ascontiguousarray(albedo, dtype=np.uint8), np.ascontiguousarray(labels, dtype=np.uint8),
                _build_pyramid(np.ascontiguousarray(albedo, dtype=np.uint8), levels), sun, sgrid,
                np.full(sgrid.shape, 255, dtype=np.uint8))
