"""The satellite image of another day: what changes between the day the map was flown and the day of the drive.

Applied to the painted orthophoto (float RGB 0..255 with its label raster), before its sensor degradation:
- materials: each ground class's brightness drawn anew, and for some classes the contrast against the road
  inverted (a pavement lighter than the asphalt in the camera is darker in the map, as concrete often is);
- markings: some faded nearly to the road, some freshly repainted;
- road patches and sealed cracks, and a few construction sites, that only the satellite saw; and the other way
  round, half the stretches of road resurfaced since (road variety) still show the old asphalt;
- the season of the vegetation (grass and canopies greener or drier, some trees bare);
- a coarser sensor: resampling, stronger blur and a second, harsher JPEG pass (:func:`degrade`).
More parked cars differ between the views too (the town's car fractions, :func:`town_config_for_day`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .labels import Label
from .rasters import fill_polygons
from .town_config import TownConfig

#: Classes whose contrast against the road may invert, and the chance each one does in a town.
INVERTIBLE_LABELS: tuple[int, ...] = (int(Label.SIDEWALK), int(Label.CURB), int(Label.LOT), int(Label.DRIVEWAY))
INVERSION_PROBABILITY = 0.5
_MARKINGS = (int(Label.LANE_MARKING), int(Label.CROSSWALK))


@dataclass(frozen=True)
class SatelliteDay:
    """What one town's satellite day changed (recorded in ``town.json``)."""

    gains: dict[str, float]  # class name -> brightness gain applied to it
    inverted: tuple[str, ...]  # classes whose brightness against the road changed side
    faded_markings: int
    repainted_markings: int
    patches: int
    construction_sites: int
    bare_trees: bool
    resurfaced_since: int = 0  # resurfaced stretches the satellite saw before they were laid

    def as_dict(self) -> dict:
        return {
            "gains": {k: round(v, 4) for k, v in self.gains.items()},
            "inverted": list(self.inverted),
            "faded_markings": self.faded_markings,
            "repainted_markings": self.repainted_markings,
            "patches": self.patches,
            "construction_sites": self.construction_sites,
            "bare_trees": self.bare_trees,
            "resurfaced_since": self.resurfaced_since,
        }


def town_config_for_day(config: TownConfig) -> TownConfig:
    """``config`` with three parked cars in ten seen by one view only each way (version 2: 0.15 each)."""
    return replace(config, ground_only_car_fraction=0.3, satellite_only_car_fraction=0.3)


def _class_mean(grey: np.ndarray, labels: np.ndarray, label: int) -> float | None:
    mask = labels == label
    return float(grey[mask].mean()) if np.count_nonzero(mask) > 50 else None


def _rect(centre: np.ndarray, yaw: float, length_m: float, width_m: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) * [length_m / 2, width_m / 2]
    return local @ np.array([[c, s], [-s, c]]) + centre


def _random_pixels_of(labels: np.ndarray, wanted: tuple[int, ...], n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) (row, col) of random pixels whose class is in ``wanted`` (fewer if the class is rare)."""
    rows, cols = np.nonzero(np.isin(labels, wanted))
    if rows.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pick = rng.integers(0, rows.size, size=n)
    return np.stack([rows[pick], cols[pick]], axis=1)


def apply_satellite_day(
    rgb: np.ndarray,
    labels: np.ndarray,
    grid: TileGrid,
    grid_rotation_rad: float,
    rng: np.random.Generator,
    resurfaced: tuple[np.ndarray, ...] = (),
    old_over_new_rgb: np.ndarray | None = None,
) -> SatelliteDay:
    """Change ``rgb`` (H, W, 3) float32 0..255 in place as another day would; ``labels`` (H, W) is the orthophoto's.

    ``grid_rotation_rad``: the street grid's rotation (patches and sites are laid along the streets);
    ``resurfaced``: polygons (K, 2) of road laid anew, each, with probability 1/2, after the satellite's day: there
    the road gets back its old tone, ``old_over_new_rgb`` (3,) times the new one.
    """
    grey = rgb.mean(axis=2)
    road = _class_mean(grey, labels, int(Label.ROAD)) or 100.0
    gains: dict[str, float] = {"ROAD": float(np.exp(rng.uniform(np.log(0.75), np.log(1.35))))}
    inverted: list[str] = []
    for lab in INVERTIBLE_LABELS:
        mean = _class_mean(grey, labels, lab)
        flip = rng.random() < INVERSION_PROBABILITY
        strength = float(rng.uniform(0.6, 1.0))
        jitter = float(np.exp(rng.uniform(np.log(0.85), np.log(1.2))))
        if mean is None:
            continue
        g = jitter
        if flip and abs(math.log(mean / road)) > 0.05:
            # mirror the class's log brightness about the road's: the brighter one becomes the darker one
            g = (road / mean) ** (1.0 + strength)
            inverted.append(Label(lab).name)
        gains[Label(lab).name] = float(g)
    season = float(rng.uniform(-1.0, 1.0))  # -1 lush, +1 dry
    bare_trees = bool(rng.random() < 0.3)
    gains["GRASS"] = float(np.exp(rng.uniform(np.log(0.8), np.log(1.25))))
    for name, g in gains.items():
        rgb[labels == int(Label[name])] *= np.float32(g)
    grass = labels == int(Label.GRASS)
    rgb[grass] *= np.array([1.0 + 0.25 * season, 1.0 - 0.05 * season, 1.0 + 0.2 * season], dtype=np.float32)
    trees = labels == int(Label.TREE)
    if bare_trees:  # leaf-off: branches over the ground, grey-brown
        rgb[trees] = 0.45 * rgb[trees] + 0.55 * np.array([112.0, 100.0, 86.0], dtype=np.float32)
    else:
        rgb[trees] *= np.array([1.0 + 0.15 * season, 1.0 - 0.05 * season, 1.0], dtype=np.float32)

    # markings: each painted mark faded, repainted or kept
    marks = np.isin(labels, _MARKINGS).astype(np.uint8)
    n_comp, comp = cv2.connectedComponents(marks, connectivity=8)
    fate = rng.random(n_comp)
    road_rgb = rgb[labels == int(Label.ROAD)].mean(axis=0) if np.any(labels == int(Label.ROAD)) else np.full(3, road, np.float32)
    faded_ids = np.nonzero(fate < 0.35)[0]
    faded_ids = faded_ids[faded_ids > 0]
    repainted_ids = np.nonzero((fate >= 0.35) & (fate < 0.5))[0]
    repainted_ids = repainted_ids[repainted_ids > 0]
    if faded_ids.size:
        m = np.isin(comp, faded_ids)
        k = np.float32(rng.uniform(0.6, 0.95))
        rgb[m] = (1 - k) * rgb[m] + k * road_rgb.astype(np.float32)
    if repainted_ids.size:
        rgb[np.isin(comp, repainted_ids)] *= np.float32(rng.uniform(1.15, 1.3))

    # patches, sealed cracks and construction sites: only the satellite saw them
    area_km2 = float(np.count_nonzero(labels == int(Label.ROAD))) * grid.metres_per_pixel**2 / 1e6
    n_patch = int(rng.poisson(120.0 * area_km2 + 2.0))
    for r, c in _random_pixels_of(labels, (int(Label.ROAD),), n_patch, rng):
        x, y = grid.pixel_to_en(np.array([c]), np.array([r]))
        yaw = grid_rotation_rad + (0.0 if rng.random() < 0.7 else math.pi / 2)
        poly = _rect(np.array([float(x[0]), float(y[0])]), yaw, float(rng.uniform(2.0, 12.0)), float(rng.uniform(1.0, 4.0)))
        tone = float(rng.choice([0.7, 0.8, 1.2, 1.3]))
        fill_polygons(rgb, grid, [poly], tuple(float(v) for v in road_rgb * tone))
    for r, c in _random_pixels_of(labels, (int(Label.ROAD),), int(rng.poisson(200.0 * area_km2)), rng):
        pts = np.cumsum(rng.normal(0.0, 3.0, (int(rng.integers(3, 8)), 2)), axis=0) + [c, r]
        cv2.polylines(rgb, [pts.astype(np.int32)], False, tuple(float(v) for v in road_rgb * 0.55), 1, cv2.LINE_AA)
    n_sites = int(rng.integers(0, 4))
    for r, c in _random_pixels_of(labels, (int(Label.ROAD), int(Label.SIDEWALK)), n_sites, rng):
        x, y = grid.pixel_to_en(np.array([c]), np.array([r]))
        centre = np.array([float(x[0]), float(y[0])])
        site = _rect(centre, grid_rotation_rad, float(rng.uniform(8.0, 25.0)), float(rng.uniform(4.0, 10.0)))
        fill_polygons(rgb, grid, [site], tuple(float(v) for v in np.array([150.0, 122.0, 85.0]) * rng.uniform(0.85, 1.1)))
        for corner in site:  # barriers and a skip at the corners
            fill_polygons(rgb, grid, [_rect(corner, grid_rotation_rad, 1.2, 1.2)], (230.0, 120.0, 30.0))
    # resurfaced since the satellite flew: the old asphalt there (drawn last: the other draws stay as they were)
    since = [poly for poly in resurfaced if rng.random() < 0.5]
    if since and old_over_new_rgb is not None:
        mask = np.zeros(labels.shape, dtype=np.uint8)
        fill_polygons(mask, grid, since, 1)
        old_road = (mask > 0) & (labels == int(Label.ROAD))
        rgb[old_road] *= np.asarray(old_over_new_rgb, dtype=np.float32)

    np.clip(rgb, 0.0, 255.0, out=rgb)
    return SatelliteDay(
        gains=gains,
        inverted=tuple(inverted),
        faded_markings=int(faded_ids.size),
        repainted_markings=int(repainted_ids.size),
        patches=n_patch,
        construction_sites=n_sites,
        bare_trees=bare_trees,
        resurfaced_since=len(since),
    )


def degrade(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A coarser sensor than the map's pixels: resampled down by 1.3-2x and back, then blurred (float32, new array)."""
    h, w = rgb.shape[:2]
    f = float(rng.uniform(1.3, 2.0))
    small = cv2.resize(rgb, (max(1, int(w / f)), max(1, int(h / f))), interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(back, (0, 0), float(rng.uniform(0.3, 0.8)))


def jpeg_again(rgb_u8: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A second JPEG pass at quality 30-60 (uint8 RGB in, uint8 RGB out): the map server's recompression."""
    ok, enc = cv2.imencode(".jpg", cv2.cvtColor(rgb_u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 61))])
    return cv2.cvtColor(cv2.imdecode(enc, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else rgb_u8
