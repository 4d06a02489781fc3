"""The ground raster of a town: materials painted as polygons, then colourised into albedo and labels.

Materials (:class:`Material`) are painted back to front on a uint8 working
raster (lots, yards, sidewalks, driveways, curbs, roads, markings); the
colouriser turns them into an RGB albedo with multi-scale noise, dry grass,
worn markings and paver joints, and maps them to :class:`~.labels.Label` s.
The raster is a :class:`~sequences.satellite_map.TileGrid` in the town frame
(see :mod:`.rasters`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .labels import Label
from .rasters import fill_polygons, town_grid
from .road_network import Intersection, RoadTopology, fillet_polygons
from .shapes import band_polygon, frame_rect, polyline_cumlength
from .town_config import Palette, TownConfig


class Material(enum.IntEnum):
    """Material codes of the working raster (0: unpainted, coloured and labelled as grass)."""

    GRASS = 1
    LOT = 2
    PAVED_LOT = 3
    SIDEWALK = 4
    CURB = 5
    ROAD = 6
    ROAD_PATCH = 7
    PARKING = 8
    WHITE_MARKING = 9
    YELLOW_MARKING = 10
    CROSSWALK = 11
    DRIVEWAY = 12
    YARD_GRASS = 13


def _material_labels() -> np.ndarray:
    """(256,) uint8 lookup table material code -> label."""
    table = np.zeros(256, dtype=np.uint8)
    for m, lab in [
        (Material.GRASS, Label.GRASS),
        (Material.LOT, Label.LOT),
        (Material.PAVED_LOT, Label.LOT),
        (Material.SIDEWALK, Label.SIDEWALK),
        (Material.CURB, Label.CURB),
        (Material.ROAD, Label.ROAD),
        (Material.ROAD_PATCH, Label.ROAD),
        (Material.PARKING, Label.ROAD),
        (Material.WHITE_MARKING, Label.LANE_MARKING),
        (Material.YELLOW_MARKING, Label.LANE_MARKING),
        (Material.CROSSWALK, Label.CROSSWALK),
        (Material.DRIVEWAY, Label.DRIVEWAY),
        (Material.YARD_GRASS, Label.GRASS),
    ]:
        table[m] = int(lab)
    table[0] = int(Label.GRASS)
    return table


_MATERIAL_LABEL = _material_labels()


@dataclass
class Plot:
    """The yard of a building: a polygon (K, 2) painted with one material."""

    polygon: np.ndarray
    material: int


class _Canvas:
    """A uint8 material raster with polygon helpers in town coordinates."""

    def __init__(self, grid: TileGrid, fill: int):
        self.grid = grid
        self.img = np.full(grid.size_hw, fill, dtype=np.uint8)
        self.resurfaced: list[np.ndarray] = []  # carriageway stretches laid anew (generator version 3)

    def polys(self, polys: list[np.ndarray], value: int) -> None:
        fill_polygons(self.img, self.grid, polys, int(value))


# --------------------------------------------------------------------------- painting materials


def _paint_materials(
    rng: np.random.Generator,
    cfg: TownConfig,
    palette: Palette,
    topo: RoadTopology,
    inters: list[Intersection],
    plots: list[Plot],
    driveways: list[np.ndarray],
    variety_rng: np.random.Generator | None = None,
) -> _Canvas:
    """Lots, yards, sidewalks, driveways, curbs, roads with rounded corners, then the markings."""
    canvas = _Canvas(town_grid(cfg.size_m, cfg.ground_metres_per_pixel, multiple_of=32), Material.GRASS)
    lots = []
    for _ in range(int(rng.poisson(cfg.size_m**2 / 2.5e4))):
        c = rng.uniform(-cfg.size_m / 2, cfg.size_m / 2, 2)
        a = rng.uniform(0, np.pi)
        t = np.array([math.cos(a), math.sin(a)])
        lots.append(frame_rect(c, t, -rng.uniform(5, 25), rng.uniform(5, 25), -rng.uniform(4, 15), rng.uniform(4, 15)))
    canvas.polys(lots, Material.LOT)
    for mat in (Material.YARD_GRASS, Material.PAVED_LOT, Material.LOT):
        canvas.polys([pl.polygon for pl in plots if pl.material == mat], mat)
    sidewalks, curbs, roads = [], [], []
    for seg in topo.segments:
        p = seg.centreline_xy
        s_cum = polyline_cumlength(p)
        L = s_cum[-1]
        hw = seg.half_width_m
        sw = hw + cfg.curb_width_m + seg.sidewalk_width_m
        sidewalks.append(band_polygon(p, s_cum, 0.0, L, sw, -sw))
        curbs.append(band_polygon(p, s_cum, 0.0, L, hw + cfg.curb_width_m, -hw - cfg.curb_width_m))
        roads.append(band_polygon(p, s_cum, 0.0, L, hw, -hw))
    canvas.polys(sidewalks, Material.SIDEWALK)
    canvas.polys(driveways, Material.DRIVEWAY)
    canvas.polys(curbs, Material.CURB)
    for k in range(len(topo.nodes)):
        canvas.polys(fillet_polygons(topo, k, cfg.curb_width_m, cfg.corner_radius_m), Material.CURB)
    canvas.polys(roads, Material.ROAD)
    for k in range(len(topo.nodes)):
        canvas.polys(fillet_polygons(topo, k, 0.0, cfg.corner_radius_m), Material.ROAD)
    _draw_markings(canvas, topo, inters, palette, rng, variety_rng)
    return canvas


def _pieces(
    s_start: float, s_end: float, rng: np.random.Generator | None, length_range_m: tuple[float, float] = (20.0, 80.0)
) -> list[tuple[float, float, bool]]:
    """The stretch [s_start, s_end] cut into pieces of 20-80 m, each on (True) or off; one piece, on, without ``rng``."""
    if rng is None:
        return [(s_start, s_end, True)]
    out, s, on = [], s_start, bool(rng.random() < 0.6)
    while s < s_end:
        e = min(s_end, s + float(rng.uniform(*length_range_m)))
        out.append((s, e, on))
        s, on = e, bool(rng.random() < 0.6)
    return out


def _draw_markings(
    canvas: _Canvas,
    topo: RoadTopology,
    inters: list[Intersection],
    palette: Palette,
    rng: np.random.Generator,
    variety_rng: np.random.Generator | None = None,
) -> None:
    """Parking strips, repair patches, lane lines, stop lines and crosswalks of every segment.

    With ``variety_rng`` (generator version 3) the layout changes along a road: the centre line of one-lane roads
    turns solid for stretches, edge lines and parking strips come and go, and stretches are resurfaced across the
    whole carriageway.
    """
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
            for a, b, dashed in _pieces(s_start, s_end, variety_rng):
                if dashed:
                    for s in np.arange(a, b - 3.0, 9.0):
                        centre_list.append(band_polygon(p, s_cum, s, s + 3.0, 0.07, -0.07))
                else:  # no overtaking here
                    centre_list.append(band_polygon(p, s_cum, a, b, 0.07, -0.07))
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
                for a, b, on in _pieces(s_start, s_end, variety_rng):
                    if on:
                        parking.append(band_polygon(p, s_cum, a, b, max(off0, sign * hw), min(off0, sign * hw)))
                        white.append(band_polygon(p, s_cum, a, b, off0 + 0.06, off0 - 0.06))
            elif seg.lanes_per_direction >= 2 or rng.random() < 0.5:
                off = sign * (hw - 0.35)
                for a, b, on in _pieces(s_start, s_end, variety_rng):
                    if on:
                        white.append(band_polygon(p, s_cum, a, b, off + 0.07, off - 0.07))
        # resurfaced stretches across the whole carriageway
        if variety_rng is not None:
            for a, b, on in _pieces(0.0, L, variety_rng, (15.0, 60.0)):
                if on and variety_rng.random() < 0.35:
                    canvas.resurfaced.append(band_polygon(p, s_cum, a, b, hw, -hw))
        # asphalt repair patches
        for _ in range(int(rng.poisson(L / 60.0))):
            s = float(rng.uniform(0.0, L))
            ln = float(rng.uniform(1.5, 8.0))
            lat = float(rng.uniform(-hw + 0.5, hw - 0.5))
            wd = float(rng.uniform(0.8, 3.0))
            patches.append(band_polygon(p, s_cum, s, min(L, s + ln), min(hw, lat + wd / 2), max(-hw, lat - wd / 2)))
    canvas.polys(parking, Material.PARKING)
    canvas.polys(canvas.resurfaced + patches, Material.ROAD_PATCH)
    canvas.polys(white, Material.WHITE_MARKING)
    canvas.polys(yellow, Material.YELLOW_MARKING)
    canvas.polys(zebra, Material.CROSSWALK)


# --------------------------------------------------------------------------- colourising


def _smooth_noise(rng: np.random.Generator, grid: TileGrid, sigma_px: float) -> np.ndarray:
    n = rng.standard_normal(grid.size_hw).astype(np.float32)
    if sigma_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    return (n / max(float(n.std()), 1e-6)).astype(np.float32)


def _noise_grid(grid: TileGrid, mpp: float) -> TileGrid:
    """A grid of ``mpp`` pixels covering ``grid`` with one spare pixel on every side."""
    height, width = grid.size_hw
    n_r = int(math.ceil(height * grid.metres_per_pixel / mpp)) + 2
    n_c = int(math.ceil(width * grid.metres_per_pixel / mpp)) + 2
    west_m, north_m = grid.corners_en()[0]
    return TileGrid.from_north_west((float(west_m) - mpp, float(north_m) + mpp), (n_r, n_c), mpp)


def _colourise(
    materials: np.ndarray, grid: TileGrid, palette: Palette, theta: float, rng: np.random.Generator, strip_rows: int = 256
) -> np.ndarray:
    """Material raster -> (H, W, 3) uint8 albedo; converts ``materials`` to labels in place."""
    lut = np.zeros((256, 3), dtype=np.float32)
    amp = np.zeros((256, 4), dtype=np.float32)  # noise amplitudes: 0.5 m, 4 m, 0.25 m, per-pixel
    spec = {
        Material.GRASS: (palette.grass, (0.10, 0.10, 0.10, 0.16)),
        Material.YARD_GRASS: (palette.grass, (0.10, 0.10, 0.10, 0.16)),
        Material.LOT: (palette.lot, (0.08, 0.06, 0.08, 0.14)),
        Material.PAVED_LOT: (palette.paved_lot, (0.05, 0.05, 0.04, 0.06)),
        Material.SIDEWALK: (palette.sidewalk, (0.04, 0.04, 0.04, 0.05)),
        Material.CURB: (palette.curb, (0.03, 0.03, 0.03, 0.05)),
        Material.ROAD: (palette.asphalt, (0.04, 0.07, 0.04, 0.07)),
        Material.ROAD_PATCH: (palette.asphalt_patch, (0.03, 0.03, 0.03, 0.06)),
        Material.PARKING: (palette.parking, (0.04, 0.07, 0.04, 0.07)),
        Material.WHITE_MARKING: (palette.marking_white, (0.02, 0.02, 0.03, 0.04)),
        Material.YELLOW_MARKING: (palette.marking_yellow, (0.02, 0.02, 0.03, 0.04)),
        Material.CROSSWALK: (palette.marking_white, (0.02, 0.02, 0.03, 0.04)),
        Material.DRIVEWAY: (palette.driveway, (0.04, 0.04, 0.04, 0.06)),
    }
    for m, (rgb, a) in spec.items():
        lut[m] = np.asarray(rgb, dtype=np.float32)
        amp[m] = a
    lut[0], amp[0] = lut[Material.GRASS], amp[Material.GRASS]
    g_a, g_b, g_c = _noise_grid(grid, 0.5), _noise_grid(grid, 4.0), _noise_grid(grid, 0.25)
    n_a = _smooth_noise(rng, g_a, 1.5)
    n_b = _smooth_noise(rng, g_b, 1.5)
    n_c = _smooth_noise(rng, g_c, 1.0)
    asphalt = np.asarray(palette.asphalt, dtype=np.float32)
    dry = np.asarray(palette.grass_dry, dtype=np.float32)
    # per-material mixing target: dry grass for grass, asphalt for (worn) markings
    is_grass = np.zeros(256, dtype=np.float32)
    is_grass[[0, Material.GRASS, Material.YARD_GRASS]] = 1.0
    is_mark = np.zeros(256, dtype=np.float32)
    is_mark[[Material.WHITE_MARKING, Material.YELLOW_MARKING, Material.CROSSWALK]] = 1.0
    mix_lut = lut.copy()
    mix_lut[is_grass > 0] = dry
    mix_lut[is_mark > 0] = asphalt
    lut_c = [np.ascontiguousarray(lut[:, c]) for c in range(3)]
    mix_c = [np.ascontiguousarray(mix_lut[:, c] - lut[:, c]) for c in range(3)]
    amp_c = [np.ascontiguousarray(amp[:, k]) for k in range(4)]
    joint = palette.paver_size_m
    ct, st = math.cos(theta), math.sin(theta)
    albedo = np.empty(grid.size_hw + (3,), dtype=np.uint8)
    H, W = grid.size_hw
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    wear = np.float32(palette.marking_wear)
    for r0 in range(0, H, strip_rows):
        h = min(strip_rows, H - r0)
        mat = materials[r0 : r0 + h]
        fa = cv2.warpAffine(n_a, grid.resample_affine_from(g_a, r0), (W, h), flags=flags)
        fb = cv2.warpAffine(n_b, grid.resample_affine_from(g_b, r0), (W, h), flags=flags)
        fc = cv2.warpAffine(n_c, grid.resample_affine_from(g_c, r0), (W, h), flags=flags)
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
        sm = np.nonzero(mat == Material.SIDEWALK)
        if sm[0].size:
            x, y = grid.pixel_to_en(sm[1], sm[0] + r0)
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
            albedo[r0 : r0 + h, :, c] = col
        materials[r0 : r0 + h] = _MATERIAL_LABEL[mat]
    return albedo


def paint_ground(
    rng: np.random.Generator,
    cfg: TownConfig,
    palette: Palette,
    topo: RoadTopology,
    inters: list[Intersection],
    grid_rotation_rad: float,
    plots: list[Plot],
    driveways: list[np.ndarray],
    variety_rng: np.random.Generator | None = None,
) -> tuple[TileGrid, np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """The ground raster: its grid, the (H, W, 3) uint8 RGB albedo, the (H, W) uint8 labels, and the polygons (K, 2)
    of the carriageway stretches resurfaced (only with ``variety_rng``: roads whose markings and surface change along
    them, generator version 3).
    """
    canvas = _paint_materials(rng, cfg, palette, topo, inters, plots, driveways, variety_rng)
    materials = canvas.img
    albedo = _colourise(materials, canvas.grid, palette, grid_rotation_rad, rng)
    return canvas.grid, albedo, materials, tuple(canvas.resurfaced)  # the materials were converted to labels in place


def build_pyramid(albedo: np.ndarray, levels: int) -> tuple[np.ndarray, ...]:
    """``albedo`` and up to ``levels`` successive 2x area-downsampled copies (while the size stays even, >= 8)."""
    out = [albedo]
    for _ in range(levels):
        prev = out[-1]
        h, w = prev.shape[:2]
        if h % 2 or w % 2 or h < 8:
            break
        out.append(cv2.resize(prev, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return tuple(out)
