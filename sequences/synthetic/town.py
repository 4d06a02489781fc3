"""Procedural town: a rotated, perturbed street grid with buildings, trees and cars.

Conventions
-----------
* Town frame: x east, y north, z up, metres; origin at the town centre; ground
  plane z = 0; the town spans ``[-size_m/2, size_m/2]^2``.
* Yaw: radians, counter-clockwise from east (+x).
* North-up rasters are :class:`~sequences.satellite_map.TileGrid` s in the town
  frame (east = x, north = y); see :mod:`.rasters`.
* Colours are RGB tuples of ints in 0..255; rasters are RGB-ordered.

:func:`generate_town` builds a :class:`Town` from a seed, one stage per module:
the street network (:mod:`.road_network`), its right-hand-traffic lane graph
(:mod:`.lanes`), the buildings, trees and cars placed along the roads
(:mod:`.placement`, :mod:`.objects`), the high-resolution ground albedo and
label raster (:mod:`.ground_texture`) and the drives' sun shade
(:mod:`.shadows`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from sequences.satellite_map import TileGrid

from .ground_texture import build_pyramid, paint_ground
from .labels import Label
from .lanes import RoadGraph, build_road_graph
from .objects import Building, Car, CarVisibility, MovingCar, Tree
from .placement import make_moving_cars, place_buildings, place_trees_and_cars, road_occupancy
from .road_network import Intersection, RoadSegment, build_road_network
from .shadows import ground_shade, sun_direction
from .street_furniture import FurnitureItem, place_street_furniture
from .terrain import Terrain, make_terrain
from .town_config import Palette, TownConfig, make_palette

# Label and the town's inputs are defined in their own modules (the stages import them); they are part of
# this module's interface too.
__all__ = ["Label", "Palette", "Town", "TownConfig", "flat_town", "generate_town", "make_palette"]

_LOG = logging.getLogger(__name__)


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
    ground_grid: TileGrid
    ground_albedo: np.ndarray
    ground_labels: np.ndarray
    ground_albedo_pyramid: tuple[np.ndarray, ...]
    camera_sun_dir: np.ndarray  # (3,) unit vector towards the sun
    shade_grid: TileGrid
    ground_shade: np.ndarray
    street_furniture: tuple[FurnitureItem, ...] = ()
    terrain: Terrain | None = None  # None: the ground is the plane z = 0
    resurfaced: tuple[np.ndarray, ...] = ()  # (K, 2) polygons of carriageway laid anew (road variety)

    def ground_view_cars(self, time_s: float) -> list[Car]:
        """Cars the ground camera sees at ``time_s``: parked (both + ground-only) and moving."""
        cars = [c for c in self.parked_cars if c.visibility != CarVisibility.SATELLITE_ONLY]
        return cars + [m.car_at(time_s) for m in self.moving_cars]

    def satellite_cars(self) -> list[Car]:
        """Cars in the satellite image: parked (both + satellite-only)."""
        return [c for c in self.parked_cars if c.visibility != CarVisibility.GROUND_ONLY]


def generate_town(seed: int, config: TownConfig | None = None) -> Town:
    """Generate a town deterministically from ``seed`` (same seed -> identical town).

    Each concern draws from its own random stream, so a stage's draws never shift another's.
    """
    cfg = config or TownConfig()
    root = np.random.SeedSequence([int(seed), 0x70E1])
    rng_layout, rng_objects, rng_texture, rng_cars, rng_sun, rng_furniture, rng_terrain, rng_variety = (
        np.random.default_rng(s) for s in root.spawn(8)
    )
    palette = make_palette(rng_layout)
    # street grid and its topology, then the lane graph on the drivable part
    theta, topo, inters = build_road_network(rng_layout, cfg)
    graph = build_road_graph(topo, cfg)
    # buildings (with their yards and driveways), then trees and cars off the occupied ground
    occ = road_occupancy(topo, cfg)
    buildings, plots, driveways, dw_spans = place_buildings(rng_objects, cfg, palette, topo, occ)
    trees, parked = place_trees_and_cars(rng_objects, cfg, palette, topo, occ, dw_spans, driveways)
    moving = make_moving_cars(rng_cars, cfg, palette, graph)
    # ground texture and its mip pyramid
    variety = rng_variety if cfg.road_variety else None
    grid, albedo, labels, resurfaced = paint_ground(rng_texture, cfg, palette, topo, inters, theta, plots, driveways, variety)
    pyramid = build_pyramid(albedo, 5)
    furniture = ()
    if cfg.street_furniture:  # by the kerbs, off the carriageway painted above
        furniture = place_street_furniture(rng_furniture, tuple(topo.segments), cfg.curb_width_m, cfg.size_m / 2, labels, grid)
    terrain = make_terrain(rng_terrain, cfg.size_m, labels, grid) if cfg.terrain else None
    # the drives' sun and the shadows of what the ground camera sees
    sun = sun_direction(float(rng_sun.uniform(0, 2 * np.pi)), float(np.deg2rad(rng_sun.uniform(30.0, 60.0))))
    ground_cars = [c for c in parked if c.visibility != CarVisibility.SATELLITE_ONLY]
    sgrid, shade = ground_shade(grid, buildings, trees, ground_cars, sun)
    _LOG.debug(
        "town %d: %d segments, %d buildings, %d trees, %d parked cars", seed, len(topo.segments), len(buildings), len(trees), len(parked)
    )
    return Town(
        int(seed),
        cfg,
        palette,
        theta,
        tuple(inters),
        tuple(topo.segments),
        graph,
        tuple(buildings),
        tuple(trees),
        tuple(parked),
        tuple(moving),
        grid,
        albedo,
        labels,
        pyramid,
        sun,
        sgrid,
        shade,
        furniture,
        terrain,
        resurfaced,
    )


def flat_town(albedo: np.ndarray, labels: np.ndarray, metres_per_pixel: float, seed: int = 0) -> Town:
    """A town with only the given ground raster (square, centred at the origin); for tests and calibration."""
    h, w = labels.shape
    if h != w:
        raise ValueError("flat_town needs a square raster")
    size = h * metres_per_pixel
    cfg = TownConfig(size_m=size, ground_metres_per_pixel=metres_per_pixel, moving_car_count=0)
    grid = TileGrid.from_north_west((-size / 2, size / 2), (h, w), metres_per_pixel)
    palette = make_palette(np.random.default_rng(seed))
    sun = sun_direction(0.3, math.radians(45.0))
    levels = 0
    while (h >> (levels + 1)) << (levels + 1) == h and levels < 5 and (h >> (levels + 1)) >= 8:
        levels += 1
    return Town(
        seed,
        cfg,
        palette,
        0.0,
        (),
        (),
        RoadGraph((), (), {}),
        (),
        (),
        (),
        (),
        grid,
        np.ascontiguousarray(albedo, dtype=np.uint8),
        np.ascontiguousarray(labels, dtype=np.uint8),
        build_pyramid(np.ascontiguousarray(albedo, dtype=np.uint8), levels),
        sun,
        grid,
        np.full(grid.size_hw, 255, dtype=np.uint8),
    )
