"""Street furniture and vertical clutter by the road: poles, signs, bollards, fences, railings, hedges, bus shelters.

Thin, tall things near the road are what smear furthest across a camera's ground projection, and from above they
are a few pixels at most. Each item is a box (a sign is two: its post and its plate) placed by the kerb or along the
back of the pavement of the town's road segments, off the carriageway. The camera and the lidar see them
(as boxes of the ray caster's scene), the satellite sees their tops (:mod:`.orthophoto`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sequences.satellite_map import TileGrid

from .labels import DRIVABLE_LABELS, Label
from .road_network import RoadSegment
from .shapes import OrientedBox, polyline_cumlength, polyline_sample, rot90
from .town_config import RGB

_CARRIAGEWAY = np.array(sorted(DRIVABLE_LABELS), dtype=np.uint8)
#: Items per 100 m of kerb, by kind (a fence, a railing or a hedge is a run of several metres).
DENSITY_PER_100M: dict[str, float] = {"pole": 2.5, "sign": 1.5, "bollard": 2.0, "fence": 0.8, "railing": 0.4, "hedge": 0.6, "shelter": 0.15}


@dataclass(frozen=True, eq=False)
class FurnitureItem:
    """One box of street furniture (town frame, metres) with its colour and class."""

    kind: str
    box: OrientedBox
    rgb: RGB
    label: int


def _box(centre: np.ndarray, t: np.ndarray, length_m: float, width_m: float, z0: float, z1: float) -> OrientedBox:
    return OrientedBox((float(centre[0]), float(centre[1])), math.atan2(t[1], t[0]), length_m, width_m, z0, z1)


def _grey(rng: np.random.Generator, lo: float, hi: float) -> RGB:
    g = int(rng.uniform(lo, hi))
    return (g, g, int(min(255, g + 4)))


def _items_at(kind: str, pos_kerb: np.ndarray, pos_back: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> list[FurnitureItem]:
    """The boxes of one item of ``kind``: kerb-side kinds at ``pos_kerb``, runs along the back at ``pos_back``."""
    F, T = int(Label.FURNITURE), int(Label.TREE)
    if kind == "pole":  # street light or utility pole
        h = float(rng.uniform(4.0, 9.0))
        return [FurnitureItem(kind, _box(pos_kerb, t, 0.22, 0.22, 0.0, h), _grey(rng, 70, 150), F)]
    if kind == "sign":
        h = float(rng.uniform(2.0, 2.8))
        plate = (int(rng.choice([200, 30, 210])), int(rng.choice([40, 90, 200])), int(rng.choice([40, 160, 210])))
        return [
            FurnitureItem(kind, _box(pos_kerb, t, 0.08, 0.08, 0.0, h), _grey(rng, 140, 190), F),
            FurnitureItem(kind, _box(pos_kerb, t, 0.7, 0.06, h, h + float(rng.uniform(0.5, 0.9))), plate, F),
        ]
    if kind == "bollard":
        out = []
        for k in range(int(rng.integers(2, 7))):
            out.append(
                FurnitureItem(kind, _box(pos_kerb + 1.5 * k * t, t, 0.2, 0.2, 0.0, float(rng.uniform(0.8, 1.1))), _grey(rng, 40, 200), F)
            )
        return out
    length = float(rng.uniform(6.0, 30.0))
    centre = pos_back + 0.5 * length * t
    if kind == "fence":
        rgb = (int(rng.uniform(90, 170)), int(rng.uniform(80, 140)), int(rng.uniform(60, 120)))
        return [FurnitureItem(kind, _box(centre, t, length, 0.06, 0.0, float(rng.uniform(1.0, 1.9))), rgb, F)]
    if kind == "railing":
        return [FurnitureItem(kind, _box(centre, t, length, 0.05, 0.6, 1.1), _grey(rng, 120, 210), F)]
    if kind == "hedge":
        green = (int(rng.uniform(40, 70)), int(rng.uniform(70, 105)), int(rng.uniform(30, 50)))
        return [FurnitureItem(kind, _box(centre, t, length, float(rng.uniform(0.6, 1.2)), 0.0, float(rng.uniform(0.9, 1.8))), green, T)]
    # bus shelter: a roofed box at the back of the pavement
    return [FurnitureItem("shelter", _box(pos_back + 2.0 * t, t, 4.0, 1.5, 0.0, 2.5), _grey(rng, 150, 200), F)]


def place_street_furniture(
    rng: np.random.Generator,
    segments: tuple[RoadSegment, ...],
    curb_width_m: float,
    half_size_m: float,
    ground_labels: np.ndarray,
    ground_grid: TileGrid,
) -> tuple[FurnitureItem, ...]:
    """Street furniture along both sides of every drivable segment, drawn from ``rng`` (Poisson per kind).

    Kerb-side items stand 0.4 m behind the kerb, runs (fences, railings, hedges, shelters) 0.3 m inside the back of
    the pavement; an item any of whose corners or centre falls on the carriageway of ``ground_labels`` (on
    ``ground_grid``: a junction, a crossing street) is left out.
    """
    items: list[FurnitureItem] = []
    for seg in segments:
        if not seg.drivable or seg.sidewalk_width_m < 1.5:
            continue
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = float(s_cum[-1])
        if L < 20.0:
            continue
        kerb = seg.half_width_m + curb_width_m + 0.4
        back = seg.half_width_m + curb_width_m + seg.sidewalk_width_m - 0.3
        for side in (1, -1):
            for kind, per100 in DENSITY_PER_100M.items():
                for s in rng.uniform(8.0, L - 8.0, int(rng.poisson(per100 * L / 100.0))):
                    (xy,), (t,) = polyline_sample(p, s_cum, np.array([s]))
                    n = side * rot90(t)
                    if np.abs(xy).max() > half_size_m:
                        continue
                    group = _items_at(kind, xy + kerb * n, xy + back * n, t, rng)
                    items.extend(it for it in group if not _on_carriageway(it.box, ground_labels, ground_grid))
    return tuple(items)


def _on_carriageway(box: OrientedBox, ground_labels: np.ndarray, grid: TileGrid) -> bool:
    pts = np.concatenate([box.corners_xy(), np.asarray(box.centre_xy, dtype=np.float64)[None]], axis=0)
    cols, rows = grid.en_to_pixel(pts[:, 0], pts[:, 1])
    h, w = ground_labels.shape
    c = np.clip(np.round(cols).astype(int), 0, w - 1)
    r = np.clip(np.round(rows).astype(int), 0, h - 1)
    return bool(np.isin(ground_labels[r, c], _CARRIAGEWAY).any())
