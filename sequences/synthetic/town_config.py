"""The inputs of a town: the generator's parameters and the per-town colour palette.

Lengths are metres; colours are RGB tuples of ints in 0..255.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RGB = tuple[int, int, int]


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
    street_furniture: bool = False  # generator version 3: poles, signs, fences, ... (street_furniture.py)
    terrain: bool = False  # generator version 3: hills, grades, crowned roads, kerbs (terrain.py)
    road_variety: bool = False  # generator version 3: markings and surfaces that change along a road (ground_texture.py)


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


def jitter_rgb(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float) -> RGB:
    """``rgb`` with each channel scaled by a uniform factor in [1 - amount, 1 + amount], rounded and clipped."""
    v = np.asarray(rgb, dtype=np.float64) * (1.0 + rng.uniform(-amount, amount, 3))
    return tuple(int(c) for c in np.clip(np.round(v), 0, 255))  # type: ignore[return-value]


def make_palette(rng: np.random.Generator) -> Palette:
    """Draw a town palette: asphalt tone, marking wear, roof/facade colours, vegetation."""
    grey = rng.uniform(62.0, 112.0)
    tint = rng.uniform(-6.0, 6.0)
    asphalt = jitter_rgb(rng, (grey + tint, grey, grey - tint), 0.02)
    patch_k = rng.choice([0.78, 0.85, 1.15, 1.22])
    veg_hue = rng.uniform(0.0, 1.0)
    grass = jitter_rgb(rng, (70 + 50 * veg_hue, 110 + 25 * veg_hue, 45 + 10 * veg_hue), 0.08)
    roof_bases = [(150, 70, 50), (120, 60, 45), (90, 90, 95), (60, 60, 66), (130, 110, 90), (100, 50, 40), (75, 95, 80), (165, 150, 130)]
    idx = rng.permutation(len(roof_bases))[: int(rng.integers(3, 6))]
    facade_bases = [
        (215, 205, 185),
        (190, 180, 165),
        (170, 120, 95),
        (200, 190, 170),
        (160, 160, 158),
        (225, 220, 210),
        (185, 150, 110),
        (140, 110, 90),
        (205, 185, 150),
    ]
    fidx = rng.permutation(len(facade_bases))[: int(rng.integers(4, 7))]
    car_bases = [
        (230, 230, 232),
        (20, 20, 24),
        (150, 152, 158),
        (95, 98, 104),
        (160, 25, 25),
        (25, 55, 130),
        (35, 75, 45),
        (200, 190, 170),
        (120, 20, 30),
        (60, 110, 170),
    ]
    canopy_bases = [(55, 85, 35), (70, 100, 40), (45, 75, 40), (85, 110, 50), (60, 80, 30)]
    cidx = rng.permutation(len(canopy_bases))[:3]
    return Palette(
        asphalt=asphalt,
        asphalt_patch=jitter_rgb(rng, tuple(np.asarray(asphalt) * patch_k), 0.02),
        parking=jitter_rgb(rng, asphalt, 0.05),
        marking_white=jitter_rgb(rng, (225, 225, 218), 0.04),
        marking_yellow=jitter_rgb(rng, (220, 175, 45), 0.05),
        yellow_centre_lines=bool(rng.random() < 0.4),
        marking_wear=float(rng.uniform(0.05, 0.6)),
        curb=jitter_rgb(rng, (165, 163, 158), 0.06),
        sidewalk=jitter_rgb(rng, (rng.uniform(140, 190),) * 3, 0.06),
        paver_size_m=float(rng.choice([0.3, 0.4, 0.5, 0.6])),
        grass=grass,
        grass_dry=jitter_rgb(rng, (150, 140, 85), 0.08),
        lot=jitter_rgb(rng, (135, 125, 110), 0.08),
        paved_lot=jitter_rgb(rng, (150, 148, 142), 0.08),
        driveway=jitter_rgb(rng, (170, 162, 150), 0.08),
        roofs=tuple(jitter_rgb(rng, roof_bases[i], 0.08) for i in idx),
        flat_roofs=tuple(jitter_rgb(rng, c, 0.06) for c in [(170, 170, 168), (120, 120, 122), (200, 198, 190), (80, 80, 84)]),
        facades=tuple(jitter_rgb(rng, facade_bases[i], 0.06) for i in fidx),
        windows=tuple(jitter_rgb(rng, c, 0.08) for c in [(55, 70, 85), (40, 50, 60), (80, 95, 110)]),
        canopies=tuple(jitter_rgb(rng, canopy_bases[i], 0.1) for i in cidx),
        trunk=jitter_rgb(rng, (85, 65, 45), 0.1),
        cars=tuple(car_bases),
    )


#: Generator version 3's block lengths (version 2: 75-140 m): long stretches of near-identical road.
LONG_BLOCK_LENGTH_RANGE_M: tuple[float, float] = (75.0, 220.0)
