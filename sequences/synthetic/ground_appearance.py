"""How the ground camera sees the ground's materials, against the satellite's nadir view of the same albedo.

The orthophoto and the camera sample one albedo raster, so without this step the ground looks the same to
both up to lighting, and raw pixels correlate almost as well as learned features do. Real pairs differ more:
the satellite image is months or years old (grass green in one, dry in the other; markings repainted or worn;
asphalt resurfaced), and asphalt, paint and paving reflect differently at the camera's grazing angles than
straight down (a sheen that grows towards the horizon and when looking into the sun). Each drive draws its own
appearance (its own day), so the relative brightness of road, sidewalk, curb and grass, and even which of
them is the brighter, changes between the two views while every edge stays where it was.

Gains multiply the shaded colour of ground hits by their semantic class; the sheen is added on the classes
that carry it. Colours are 0..1 floats (the renderer's, before exposure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .labels import Label

#: Classes whose sheen the camera sees (asphalt and the paint on it).
SHEEN_LABELS: tuple[int, ...] = (int(Label.ROAD), int(Label.LANE_MARKING), int(Label.CROSSWALK))


@dataclass(frozen=True)
class GroundAppearanceConfig:
    """Ranges a drive's ground appearance is drawn from (brightness gains are log-uniform between the bounds).

    ``tint``: each channel's extra gain is uniform in [1 - tint, 1 + tint]; ``grass_season``: how far towards dry
    (more red and blue, a little less green) the camera's grass may be; ``sheen_range``: the added brightness at
    the horizon when looking straight into the sun (0..1 colour units).
    """

    road_gain: tuple[float, float] = (0.75, 1.45)
    marking_gain: tuple[float, float] = (0.6, 1.0)
    curb_gain: tuple[float, float] = (0.7, 1.3)
    sidewalk_gain: tuple[float, float] = (0.7, 1.2)
    lot_gain: tuple[float, float] = (0.75, 1.3)
    grass_gain: tuple[float, float] = (0.8, 1.15)
    grass_season: float = 0.7
    tint: float = 0.05
    sheen_range: tuple[float, float] = (0.0, 0.25)

    def __post_init__(self) -> None:
        for name in ("road_gain", "marking_gain", "curb_gain", "sidewalk_gain", "lot_gain", "grass_gain"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise ValueError(f"GroundAppearanceConfig.{name} = {(lo, hi)}: expected 0 < low <= high")
        if not 0.0 <= self.sheen_range[0] <= self.sheen_range[1]:
            raise ValueError(f"GroundAppearanceConfig.sheen_range = {self.sheen_range}: expected 0 <= low <= high")
        if not (0.0 <= self.tint < 1.0 and self.grass_season >= 0.0):
            raise ValueError(f"GroundAppearanceConfig: tint {self.tint} must lie in [0, 1), grass_season {self.grass_season} must be >= 0")


@dataclass(frozen=True)
class GroundAppearance:
    """One drive's look of the ground: per-class RGB gains and the asphalt's sheen."""

    gains_rgb: np.ndarray  # (len(Label), 3) float32, row = Label value; 1 for classes left alone
    sheen: float  # added 0..1 brightness at the horizon looking into the sun

    @staticmethod
    def identity() -> GroundAppearance:
        return GroundAppearance(np.ones((len(Label), 3), dtype=np.float32), 0.0)

    def as_dict(self) -> dict:
        """JSON-ready summary (class name -> RGB gain, and the sheen) for the town's manifest."""
        gains = {Label(i).name: [round(float(g), 4) for g in row] for i, row in enumerate(self.gains_rgb) if not np.allclose(row, 1.0)}
        return {"gains_rgb": gains, "sheen": round(float(self.sheen), 4)}


def _log_uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    lo, hi = bounds
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def draw_ground_appearance(rng: np.random.Generator, config: GroundAppearanceConfig) -> GroundAppearance:
    """A drive's ground appearance drawn from ``rng`` within ``config``'s ranges."""
    gains = np.ones((len(Label), 3), dtype=np.float64)

    def set_gain(labels: tuple[Label, ...], bounds: tuple[float, float]) -> None:
        g = _log_uniform(rng, bounds) * (1.0 + rng.uniform(-config.tint, config.tint, 3))
        for lab in labels:
            gains[int(lab)] = g

    set_gain((Label.ROAD,), config.road_gain)
    set_gain((Label.LANE_MARKING, Label.CROSSWALK), config.marking_gain)
    set_gain((Label.CURB,), config.curb_gain)
    set_gain((Label.SIDEWALK,), config.sidewalk_gain)
    set_gain((Label.DRIVEWAY, Label.LOT), config.lot_gain)
    dry = float(rng.uniform(0.0, config.grass_season))
    season = np.array([1.0 + dry, 1.0 - 0.07 * dry, 1.0 + 0.7 * dry])
    gains[int(Label.GRASS)] = _log_uniform(rng, config.grass_gain) * season
    sheen = float(rng.uniform(*config.sheen_range))
    return GroundAppearance(gains.astype(np.float32), sheen)


def sheen_weight(directions_world: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    """(N,) weight in 0..1 of the sheen along unit ray ``directions_world`` (N, 3): grows towards grazing
    incidence (``(1 - cos)^5``, cos = the ray's downward component) and when the ray heads towards the sun."""
    d = np.asarray(directions_world, dtype=np.float64)
    grazing = (1.0 - np.clip(-d[:, 2], 0.0, 1.0)) ** 5
    sun_h = np.asarray(sun_dir, dtype=np.float64)[:2]
    ray_h = d[:, :2] / np.maximum(np.linalg.norm(d[:, :2], axis=1, keepdims=True), 1e-12)
    towards = np.clip(ray_h @ (sun_h / max(float(np.linalg.norm(sun_h)), 1e-12)), 0.0, 1.0)
    return (grazing * (0.35 + 0.65 * towards) ** 2).astype(np.float32)


def apply_ground_appearance(
    colour: np.ndarray,
    labels: np.ndarray,
    on_ground: np.ndarray,
    directions_world: np.ndarray,
    sun_dir: np.ndarray,
    appearance: GroundAppearance,
) -> np.ndarray:
    """``colour`` (N, 3) with the ground hits (``on_ground``, (N,) bool) seen as ``appearance`` says.

    ``labels`` (N,) are the hits' classes, ``directions_world`` (N, 3) the unit rays. Returns a new array.
    """
    out = np.array(colour, dtype=np.float32, copy=True)
    g = np.nonzero(on_ground)[0]
    if g.size == 0:
        return out
    out[g] *= appearance.gains_rgb[labels[g]]
    if appearance.sheen > 0.0:
        shiny = np.isin(labels[g], SHEEN_LABELS)
        gs = g[shiny]
        out[gs] += appearance.sheen * sheen_weight(directions_world[gs], sun_dir)[:, None]
    return out
