"""Placing a town's objects along its roads without overlaps: buildings with yards and driveways, street and
yard trees, parked cars, and the moving cars that drive the lane graph."""

from __future__ import annotations

import math

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .ground_texture import Material, Plot
from .lanes import RoadGraph
from .objects import Building, Canopy, Car, CarVisibility, MovingCar, Tree, make_car
from .rasters import SHIFT_BITS, SHIFT_SCALE, cv_points, fill_polygons
from .road_network import RoadTopology, fillet_polygons
from .shapes import OrientedBox, band_polygon, counter_clockwise, frame_rect, path_yaw, polyline_cumlength, polyline_sample, rot90, unit
from .town_config import RGB, Palette, TownConfig, jitter_rgb

# --------------------------------------------------------------------------- occupancy


class Occupancy:
    """A coarse (0.5 m) occupancy mask used to place objects without overlaps."""

    def __init__(self, size_m: float, margin_m: float, mpp: float = 0.5):
        n = int(math.ceil((size_m + 2 * margin_m) / mpp))
        self.grid = TileGrid.from_north_west((-size_m / 2 - margin_m, size_m / 2 + margin_m), (n, n), mpp)
        self.mask = np.zeros(self.grid.size_hw, dtype=np.uint8)

    def _crop(self, poly: np.ndarray) -> tuple[int, int, int, int]:
        cols, rows = self.grid.en_to_pixel(poly[:, 0], poly[:, 1])
        r0, r1 = int(np.floor(rows.min())) - 1, int(np.ceil(rows.max())) + 2
        c0, c1 = int(np.floor(cols.min())) - 1, int(np.ceil(cols.max())) + 2
        height, width = self.grid.size_hw
        return max(r0, 0), min(r1, height), max(c0, 0), min(c1, width)

    def is_free(self, poly: np.ndarray) -> bool:
        r0, r1, c0, c1 = self._crop(poly)
        if r1 <= r0 or c1 <= c0:
            return False  # outside the placement area
        cand = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
        pts = cv_points(self.grid, poly) - np.array([c0, r0], dtype=np.int32) * int(SHIFT_SCALE)
        cv2.fillPoly(cand, [pts], 1, cv2.LINE_8, SHIFT_BITS)
        return not bool(np.any(cand & self.mask[r0:r1, c0:c1]))

    def add(self, polys: list[np.ndarray]) -> None:
        fill_polygons(self.mask, self.grid, polys, 1)


def road_occupancy(topo: RoadTopology, cfg: TownConfig) -> Occupancy:
    """The occupancy of roads, curbs and sidewalks (grown by 0.5 m) over the town and a margin around it."""
    occ = Occupancy(cfg.size_m, cfg.object_margin_m + 30.0)
    road_bands = []
    for seg in topo.segments:
        s_cum = polyline_cumlength(seg.centreline_xy)
        outer = seg.half_width_m + cfg.curb_width_m + seg.sidewalk_width_m + 0.5
        road_bands.append(band_polygon(seg.centreline_xy, s_cum, 0.0, s_cum[-1], outer, -outer))
    occ.add(road_bands)
    for k in range(len(topo.nodes)):
        occ.add(fillet_polygons(topo, k, cfg.curb_width_m + 0.5, cfg.corner_radius_m))
    return occ


# --------------------------------------------------------------------------- buildings

DrivewaySpan = tuple[int, int, float, float]  # (segment id, side +1 left / -1 right, s0_m, s1_m) along the segment


def _box_from_local(centre: np.ndarray, t: np.ndarray, along0: float, along1: float, lat0: float, lat1: float, z1: float) -> OrientedBox:
    """The box over :func:`~.shapes.frame_rect` ``(centre, t, along0, along1, lat0, lat1)`` from z = 0 to ``z1``."""
    n = rot90(t)
    c = centre + 0.5 * (along0 + along1) * t + 0.5 * (lat0 + lat1) * n
    return OrientedBox((float(c[0]), float(c[1])), math.atan2(t[1], t[0]), abs(along1 - along0), abs(lat1 - lat0), 0.0, z1)


def place_buildings(
    rng: np.random.Generator, cfg: TownConfig, palette: Palette, topo: RoadTopology, occ: Occupancy
) -> tuple[list[Building], list[Plot], list[np.ndarray], list[DrivewaySpan]]:
    """Buildings along both sides of every segment; also yard plots, driveways (4, 2) and driveway spans.

    Each building's footprint, grown by 0.6 m, is added to ``occ``.
    """
    buildings: list[Building] = []
    plots: list[Plot] = []
    driveways: list[np.ndarray] = []
    driveway_spans: list[DrivewaySpan] = []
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
                        parts = (
                            _box_from_local(mid, t, -w / 2, w / 2, lat0, lat0 + d1, height),
                            _box_from_local(mid, t, a0, a1, lat0 + d1 - 0.01, lat0 + d, h2),
                        )
                        n = rot90(t)
                        loc = [
                            (-w / 2, lat0),
                            (w / 2, lat0),
                            (w / 2, lat0 + d1),
                            (a1, lat0 + d1),
                            (a1, lat0 + d),
                            (a0, lat0 + d),
                            (a0, lat0 + d1),
                            (-w / 2, lat0 + d1),
                        ]
                        fp = np.array([mid + a * t + b * n for a, b in loc])
                        fp = np.array([q for k, q in enumerate(fp) if k == 0 or np.hypot(*(q - fp[k - 1])) > 1e-3])
                    else:
                        parts = (_box_from_local(mid, t, -w / 2, w / 2, lat0, lat0 + d, height),)
                        fp = frame_rect(mid, t, -w / 2, w / 2, lat0, lat0 + d)
                    fp = counter_clockwise(fp)
                    if not occ.is_free(fp):
                        continue
                    grown = frame_rect(mid, t, -w / 2 - 0.6, w / 2 + 0.6, lat0 - 0.6, lat0 + d + 0.6)
                    occ.add([grown])
                    buildings.append(_make_building(rng, len(buildings), fp, parts, height, palette))
                    plot_mat = int(rng.choice([Material.YARD_GRASS, Material.PAVED_LOT, Material.LOT, Material.YARD_GRASS]))
                    yard = frame_rect(mid, t, -w / 2 - gap / 2, w / 2 + gap / 2, edge, lat0 + d + 2.0)
                    plots.append(Plot(yard, plot_mat))
                    if setback >= 3.0 and rng.random() < 0.35:
                        along = float(rng.uniform(-w / 2 + 1.5, w / 2 - 1.5))
                        driveways.append(frame_rect(mid, t, along - 1.5, along + 1.5, seg.half_width_m + cfg.curb_width_m, lat0))
                        s_dw = s + w / 2 + (along if side > 0 else -along)
                        driveway_spans.append((seg.segment_id, int(side), s_dw - 2.5, s_dw + 2.5))
                    placed = True
                    break
                s += (w if placed else 3.0) + gap
    return buildings, plots, driveways, driveway_spans


def _make_building(
    rng: np.random.Generator, bid: int, fp: np.ndarray, parts: tuple[OrientedBox, ...], height: float, palette: Palette
) -> Building:
    """A building on footprint ``fp`` (K, 2): roof type and colours, windows and rooftop structures."""
    if height > 12.0:
        roof_type = "flat" if rng.random() < 0.85 else "hip"
    else:
        roof_type = str(rng.choice(["flat", "gable", "gable", "hip"]))
    roof_rgb = (
        palette.flat_roofs[int(rng.integers(len(palette.flat_roofs)))]
        if roof_type == "flat"
        else palette.roofs[int(rng.integers(len(palette.roofs)))]
    )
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
            structures.append(OrientedBox((cx, cy), main.yaw_rad, ln, wd, main.z_max_m, main.z_max_m + float(rng.uniform(0.8, 2.0))))
    return Building(
        building_id=bid,
        footprint_xy=fp,
        height_m=height,
        parts=parts,
        roof_type=roof_type,
        roof_rgb=roof_rgb,
        facade_rgb=jitter_rgb(rng, palette.facades[int(rng.integers(len(palette.facades)))], 0.05),
        window_rgb=palette.windows[int(rng.integers(len(palette.windows)))],
        floor_height_m=float(rng.uniform(2.8, 3.6)),
        window_spacing_m=float(rng.uniform(2.2, 4.0)),
        window_width_frac=float(rng.uniform(0.35, 0.6)),
        window_height_frac=float(rng.uniform(0.35, 0.55)),
        has_shopfront=bool(height > 8.0 and rng.random() < 0.3),
        roof_structures=tuple(structures),
    )


# --------------------------------------------------------------------------- trees and cars


def _make_tree(rng: np.random.Generator, tid: int, xy: np.ndarray, palette: Palette, scale: float = 1.0) -> Tree:
    """A tree at ``xy`` (2,): a trunk and one to three ellipsoidal canopies."""
    r = float(rng.uniform(2.0, 4.2)) * scale
    trunk_h = float(rng.uniform(1.8, 3.5))
    rz = r * float(rng.uniform(0.8, 1.25))
    cz = trunk_h + 0.8 * rz
    canopies = [Canopy((float(xy[0]), float(xy[1]), cz), r, rz)]
    for _ in range(int(rng.integers(0, 3))):
        ang = rng.uniform(0, 2 * np.pi)
        off = r * float(rng.uniform(0.3, 0.55))
        rr = r * float(rng.uniform(0.5, 0.75))
        canopies.append(
            Canopy(
                (float(xy[0] + off * math.cos(ang)), float(xy[1] + off * math.sin(ang)), cz + float(rng.uniform(-0.3, 0.6)) * rz),
                rr,
                rr * float(rng.uniform(0.8, 1.2)),
            )
        )
    rgb = jitter_rgb(rng, palette.canopies[int(rng.integers(len(palette.canopies)))], 0.1)
    return Tree(tid, (float(xy[0]), float(xy[1])), float(rng.uniform(0.12, 0.25)), trunk_h, tuple(canopies), rgb, palette.trunk)


def place_trees_and_cars(
    rng: np.random.Generator,
    cfg: TownConfig,
    palette: Palette,
    topo: RoadTopology,
    occ: Occupancy,
    driveway_spans: list[DrivewaySpan],
    driveways: list[np.ndarray],
) -> tuple[list[Tree], list[Car]]:
    """Street trees by the curbs, cars in the parking strips and on driveways, then yard trees where ``occ`` is free."""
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
        return jitter_rgb(rng, palette.cars[int(rng.integers(len(palette.cars)))], 0.05)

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
                    pos = xy + side * (hw + cfg.curb_width_m + 0.8) * rot90(t)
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
                    n = rot90(t)
                    pos = xy + side * (hw - seg.parking_width_m / 2 + float(rng.uniform(-0.1, 0.1))) * n
                    if np.abs(pos).max() > half:
                        continue
                    yaw = math.atan2(t[1], t[0]) if side < 0 else math.atan2(-t[1], -t[0])
                    yaw += float(rng.normal(0.0, 0.02))
                    cars.append(
                        make_car(
                            len(cars),
                            float(pos[0]),
                            float(pos[1]),
                            yaw,
                            car_colour(),
                            visibility(),
                            float(rng.uniform(4.0, 4.9)),
                            float(rng.uniform(1.7, 1.9)),
                            float(rng.uniform(1.4, 1.7)),
                        )
                    )
    # cars on driveways
    for dw in driveways:
        if rng.random() > 0.5:
            continue
        a, b = 0.5 * (dw[0] + dw[1]), 0.5 * (dw[2] + dw[3])  # road end, building end
        ln = float(np.hypot(*(b - a)))
        if ln < 6.5:
            continue
        t = unit(b - a)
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


def make_moving_cars(rng: np.random.Generator, cfg: TownConfig, palette: Palette, graph: RoadGraph) -> list[MovingCar]:
    """``cfg.moving_car_count`` cars driving random routes of at least 2.5 km through ``graph`` (none without lanes)."""
    out: list[MovingCar] = []
    if not graph.lanes:
        return out
    for k in range(cfg.moving_car_count):
        route = graph.random_route(rng, 2500.0)
        path = graph.route_path(route, step_m=1.0)
        s = polyline_cumlength(path)
        out.append(
            MovingCar(
                k,
                path,
                s,
                path_yaw(path),
                float(rng.uniform(*cfg.moving_car_speed_range_mps)),
                float(rng.uniform(0.0, s[-1])),
                jitter_rgb(rng, palette.cars[int(rng.integers(len(palette.cars)))], 0.05),
            )
        )
    return out
