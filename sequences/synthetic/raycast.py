"""A vectorised numpy ray caster over the synthetic town.

The scene (:class:`Scene`) holds yaw-rotated boxes (building parts, car bodies
and cabins, tree trunks), vertical-axis ellipsoids (tree canopies) and the
textured ground plane z = 0. :func:`build_scene` builds it from a
:class:`~sequences.synthetic.town.Town` at a time t, culled to a radius around
the sensor. :func:`cast_rays` intersects N rays with it.

Acceleration: the rays are sorted by azimuth about a reference origin; each
primitive only tests the rays inside its azimuth interval (a contiguous run of
the sorted rays, found with ``searchsorted``) whose elevation lies within the
primitive's bounding-sphere cone. All candidate (ray, primitive) pairs are then
tested in one vectorised pass (chunked), and the nearest hit per ray wins.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sequences.geometry import wrap_angle_rad
from sequences.satellite_map import TileGrid

from .labels import Label
from .objects import Car, CarVisibility
from .rasters import bilinear_sample
from .shapes import OrientedBox
from .street_furniture import FurnitureItem
from .terrain import Terrain
from .town import Town

_LOG = logging.getLogger(__name__)

# box materials
MAT_PLAIN, MAT_FACADE, MAT_CAR_BODY, MAT_CAR_CABIN, MAT_TRUNK = 0, 1, 2, 3, 4
# hit kinds
HIT_SKY, HIT_GROUND, HIT_BOX, HIT_ELLIPSOID = 0, 1, 2, 3

_SKY_HORIZON = np.array([0.80, 0.85, 0.90], dtype=np.float32)
_SKY_ZENITH = np.array([0.30, 0.48, 0.78], dtype=np.float32)
_PAIR_CHUNK = 400_000


def _rgb01(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    return (rgb[0] / 255.0, rgb[1] / 255.0, rgb[2] / 255.0)


# --------------------------------------------------------------------------- primitives


@dataclass(frozen=True)
class BoxSet:
    """M yaw-rotated boxes. Side faces use ``label``/``rgb``; the top face ``top_label``/``top_rgb``.

    ``alt_rgb`` is the window (facades) or glass (car cabins) colour; ``params``
    (M, 6) the facade parameters (floor height m, window spacing m, window width
    fraction, window height fraction, shopfront flag, door position fraction).
    """

    centre_xyz: np.ndarray  # (M, 3) float64
    half_extents_m: np.ndarray  # (M, 3) float64, local x (along yaw), y, z
    yaw_rad: np.ndarray  # (M,)
    material: np.ndarray  # (M,) int8
    label: np.ndarray  # (M,) uint8
    top_label: np.ndarray  # (M,) uint8
    rgb: np.ndarray  # (M, 3) float32 in 0..1
    top_rgb: np.ndarray  # (M, 3) float32
    alt_rgb: np.ndarray  # (M, 3) float32
    params: np.ndarray  # (M, 6) float32
    object_id: np.ndarray  # (M,) int64

    @property
    def count(self) -> int:
        return int(self.centre_xyz.shape[0])

    @staticmethod
    def from_rows(rows: list[tuple]) -> BoxSet:
        """Rows of (cx, cy, cz, hx, hy, hz, yaw, material, label, top_label, rgb, top_rgb, alt_rgb, params, id)."""
        if not rows:
            return BoxSet(
                np.zeros((0, 3)),
                np.zeros((0, 3)),
                np.zeros(0),
                np.zeros(0, np.int8),
                np.zeros(0, np.uint8),
                np.zeros(0, np.uint8),
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.float32),
                np.zeros((0, 6), np.float32),
                np.zeros(0, np.int64),
            )
        cols = list(zip(*rows))
        return BoxSet(
            centre_xyz=np.array(list(zip(cols[0], cols[1], cols[2])), dtype=np.float64),
            half_extents_m=np.array(list(zip(cols[3], cols[4], cols[5])), dtype=np.float64),
            yaw_rad=np.array(cols[6], dtype=np.float64),
            material=np.array(cols[7], dtype=np.int8),
            label=np.array(cols[8], dtype=np.uint8),
            top_label=np.array(cols[9], dtype=np.uint8),
            rgb=np.array(cols[10], dtype=np.float32).reshape(-1, 3),
            top_rgb=np.array(cols[11], dtype=np.float32).reshape(-1, 3),
            alt_rgb=np.array(cols[12], dtype=np.float32).reshape(-1, 3),
            params=np.array(cols[13], dtype=np.float32).reshape(-1, 6),
            object_id=np.array(cols[14], dtype=np.int64),
        )

    def subset(self, keep: np.ndarray) -> BoxSet:
        return BoxSet(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class EllipsoidSet:
    """M ellipsoids with vertical axis: radii (rx, ry, rz)."""

    centre_xyz: np.ndarray  # (M, 3)
    radii_m: np.ndarray  # (M, 3)
    label: np.ndarray  # (M,) uint8
    rgb: np.ndarray  # (M, 3) float32
    object_id: np.ndarray  # (M,)

    @property
    def count(self) -> int:
        return int(self.centre_xyz.shape[0])

    @staticmethod
    def from_rows(rows: list[tuple]) -> EllipsoidSet:
        """Rows of (cx, cy, cz, rx, ry, rz, label, rgb, id)."""
        if not rows:
            return EllipsoidSet(
                np.zeros((0, 3)), np.ones((0, 3)), np.zeros(0, np.uint8), np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
            )
        cols = list(zip(*rows))
        return EllipsoidSet(
            np.array(list(zip(cols[0], cols[1], cols[2])), dtype=np.float64),
            np.array(list(zip(cols[3], cols[4], cols[5])), dtype=np.float64),
            np.array(cols[6], dtype=np.uint8),
            np.array(cols[7], dtype=np.float32).reshape(-1, 3),
            np.array(cols[8], dtype=np.int64),
        )

    def subset(self, keep: np.ndarray) -> EllipsoidSet:
        return EllipsoidSet(*(getattr(self, f)[keep] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class GroundTexture:
    """The textured plane z = 0: albedo mip levels (level k has 2^k larger pixels), labels, sun shade."""

    grid: TileGrid
    albedo_levels: tuple[np.ndarray, ...]  # each (H_k, W_k, 3) uint8 RGB
    labels: np.ndarray  # (H, W) uint8 on grid
    shade_grid: TileGrid | None = None
    shade: np.ndarray | None = None  # (h, w) uint8, 255 = sun-lit


@dataclass(frozen=True)
class Scene:
    boxes: BoxSet
    ellipsoids: EllipsoidSet
    ground: GroundTexture | None
    sun_dir: np.ndarray  # (3,) unit vector towards the sun
    ambient: float = 0.45
    diffuse: float = 0.75
    terrain: Terrain | None = None  # the ground's height (None: the plane z = 0)


@dataclass(frozen=True)
class Hits:
    """Per-ray results of :func:`cast_rays` (N rays)."""

    t: np.ndarray  # (N,) float64 distance along the unit direction, inf on miss
    label: np.ndarray  # (N,) uint8 (Label.SKY on miss)
    colour: np.ndarray  # (N, 3) float32 shaded RGB in 0..1 before exposure (sky colour on miss)
    albedo: np.ndarray  # (N, 3) float32 unshaded RGB
    point: np.ndarray  # (N, 3) float64 world hit point, nan on miss
    normal: np.ndarray  # (N, 3) float32 world surface normal, 0 on miss
    kind: np.ndarray  # (N,) int8 HIT_SKY / HIT_GROUND / HIT_BOX / HIT_ELLIPSOID
    primitive: np.ndarray  # (N,) int64 index into scene.boxes or scene.ellipsoids, -1 otherwise


# --------------------------------------------------------------------------- scene from town


def _box_row(box: OrientedBox, material: int, label: int, top_label: int, rgb, top_rgb, alt_rgb, params, object_id: int) -> tuple:
    """One row of :meth:`BoxSet.from_rows` for an upright ``box`` (colours 0..1 RGB triples)."""
    return (
        box.centre_xy[0],
        box.centre_xy[1],
        0.5 * (box.z_min_m + box.z_max_m),
        box.length_m / 2,
        box.width_m / 2,
        0.5 * (box.z_max_m - box.z_min_m),
        box.yaw_rad,
        material,
        label,
        top_label,
        rgb,
        top_rgb,
        alt_rgb,
        params,
        object_id,
    )


def _car_rows(car, rows: list[tuple]) -> None:
    rgb = _rgb01(car.rgb)
    glass = (0.16, 0.19, 0.22)
    for box, mat in ((car.body, MAT_CAR_BODY), (car.cabin, MAT_CAR_CABIN)):
        rows.append(_box_row(box, mat, int(Label.CAR), int(Label.CAR), rgb, rgb, glass, (0.0,) * 6, 1_000_000 + car.car_id))


def _furniture_rows(items: tuple[FurnitureItem, ...], rows: list[tuple], first_id: int = 3_000_000) -> None:
    for k, it in enumerate(items):
        rgb = _rgb01(it.rgb)
        rows.append(_box_row(it.box, MAT_PLAIN, it.label, it.label, rgb, rgb, rgb, (0.0,) * 6, first_id + k))


def build_scene(
    town: Town,
    time_s: float = 0.0,
    centre_xy: np.ndarray | None = None,
    radius_m: float = 150.0,
    exclude_xy: np.ndarray | None = None,
    exclude_radius_m: float = 6.0,
    include_moving_cars: bool = True,
    extra_cars: Sequence[Car] = (),
) -> Scene:
    """The ground-view scene of ``town`` at ``time_s``.

    Primitives farther than ``radius_m`` from ``centre_xy`` (if given) are culled.
    Moving cars within ``exclude_radius_m`` of ``exclude_xy`` (the ego vehicle) are
    dropped so that the sensor never sits inside one. ``extra_cars`` (e.g. a vehicle close ahead of the ego,
    :mod:`.occluders`) join the scene as they are; the town's street furniture is part of it.
    """
    rows: list[tuple] = []
    for b in town.buildings:
        facade, roof, window = _rgb01(b.facade_rgb), _rgb01(b.roof_rgb), _rgb01(b.window_rgb)
        door = ((b.building_id * 0.6180339887) % 1.0) * 0.6 + 0.2
        params = (b.floor_height_m, b.window_spacing_m, b.window_width_frac, b.window_height_frac, 1.0 if b.has_shopfront else 0.0, door)
        for part in b.parts:
            rows.append(_box_row(part, MAT_FACADE, int(Label.FACADE), int(Label.ROOF), facade, roof, window, params, b.building_id))
    ell: list[tuple] = []
    for tr in town.trees:
        top = tr.canopies[0].centre_xyz[2]
        rows.append(
            (
                tr.trunk_xy[0],
                tr.trunk_xy[1],
                top / 2,
                tr.trunk_radius_m,
                tr.trunk_radius_m,
                top / 2,
                0.0,
                MAT_TRUNK,
                int(Label.TRUNK),
                int(Label.TRUNK),
                _rgb01(tr.trunk_rgb),
                _rgb01(tr.trunk_rgb),
                _rgb01(tr.trunk_rgb),
                (0.0,) * 6,
                2_000_000 + tr.tree_id,
            )
        )
        rgb = _rgb01(tr.canopy_rgb)
        for cp in tr.canopies:
            ell.append((*cp.centre_xyz, cp.radius_xy_m, cp.radius_xy_m, cp.radius_z_m, int(Label.TREE), rgb, tr.tree_id))
    cars = [c for c in town.parked_cars if c.visibility != CarVisibility.SATELLITE_ONLY]
    if include_moving_cars:
        for m in town.moving_cars:
            car = m.car_at(time_s)
            if (
                exclude_xy is not None
                and math.hypot(car.body.centre_xy[0] - exclude_xy[0], car.body.centre_xy[1] - exclude_xy[1]) < exclude_radius_m
            ):
                continue
            cars.append(car)
    for c in list(cars) + list(extra_cars):
        _car_rows(c, rows)
    _furniture_rows(town.street_furniture, rows)
    boxes = BoxSet.from_rows(rows)
    ellipsoids = EllipsoidSet.from_rows(ell)
    if town.terrain is not None:
        _stand_on_terrain(boxes, ellipsoids, town.terrain)
    if centre_xy is not None:
        cxy = np.asarray(centre_xy, dtype=np.float64)[:2]
        rb = np.hypot(boxes.half_extents_m[:, 0], boxes.half_extents_m[:, 1])
        boxes = boxes.subset(np.hypot(*(boxes.centre_xyz[:, :2] - cxy).T) - rb <= radius_m)
        re = ellipsoids.radii_m[:, 0]
        ellipsoids = ellipsoids.subset(np.hypot(*(ellipsoids.centre_xyz[:, :2] - cxy).T) - re <= radius_m)
    ground = GroundTexture(town.ground_grid, town.ground_albedo_pyramid, town.ground_labels, town.shade_grid, town.ground_shade)
    return Scene(boxes, ellipsoids, ground, np.asarray(town.camera_sun_dir, dtype=np.float64), terrain=town.terrain)


#: How far a building's walls reach below the terrain at its centre (m): a footprint on a slope stays closed.
_FOUNDATION_M = 0.6


def _stand_on_terrain(boxes: BoxSet, ellipsoids: EllipsoidSet, terrain: Terrain) -> None:
    """Lift every box and ellipsoid (in place) by the terrain's height below its centre; buildings reach below it."""
    if boxes.count:
        boxes.centre_xyz[:, 2] += terrain.height_at(boxes.centre_xyz[:, 0], boxes.centre_xyz[:, 1])
        walls = boxes.material == MAT_FACADE
        boxes.centre_xyz[walls, 2] -= _FOUNDATION_M / 2
        boxes.half_extents_m[walls, 2] += _FOUNDATION_M / 2
    if ellipsoids.count:
        ellipsoids.centre_xyz[:, 2] += terrain.height_at(ellipsoids.centre_xyz[:, 0], ellipsoids.centre_xyz[:, 1])


# --------------------------------------------------------------------------- candidate pairs


@dataclass(frozen=True)
class _RayIndex:
    """Rays sorted by azimuth about a reference origin."""

    ref: np.ndarray  # (3,)
    eps: float  # max distance of any origin from ref
    order: np.ndarray  # (N,) ray indices sorted by azimuth
    az_sorted: np.ndarray  # (N,)
    el: np.ndarray  # (N,) elevation of each ray
    vertical: np.ndarray  # ray indices with no horizontal component


def _ray_index(o: np.ndarray, d: np.ndarray) -> _RayIndex:
    ref = o.mean(axis=0)
    eps = float(np.sqrt(((o - ref) ** 2).sum(axis=1)).max()) if len(o) else 0.0
    if eps < 1e-9:
        eps = 0.0
    horiz = np.hypot(d[:, 0], d[:, 1])
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arctan2(d[:, 2], horiz)
    order = np.argsort(az, kind="stable")
    return _RayIndex(ref, eps, order, az[order], el, np.nonzero(horiz < 1e-9)[0])


def _candidate_pairs(
    ri: _RayIndex,
    centre: np.ndarray,
    disk_r: np.ndarray,
    sphere_r: np.ndarray,
    corners_xy: np.ndarray | None = None,
    max_distance_m: float = np.inf,
    t_limit: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(ray, primitive) index pairs whose ray may hit the primitive (conservative).

    ``t_limit`` (N,): a known hit distance per ray (e.g. the ground); primitives
    entirely beyond it are skipped.
    """
    m = centre.shape[0]
    if m == 0 or ri.order.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rel = centre - ri.ref
    rho = np.hypot(rel[:, 0], rel[:, 1])
    dist = np.sqrt(rho**2 + rel[:, 2] ** 2)
    azc = np.arctan2(rel[:, 1], rel[:, 0])
    pad = 1e-7
    if corners_xy is not None and ri.eps == 0.0:
        ca = np.arctan2(corners_xy[..., 1] - ri.ref[1], corners_xy[..., 0] - ri.ref[0])
        diff = wrap_angle_rad(ca - azc[:, None])
        lo, hi = azc + diff.min(axis=1) - pad, azc + diff.max(axis=1) + pad
        # origin inside the (convex) footprint -> all azimuths
        e = np.roll(corners_xy, -1, axis=1) - corners_xy
        w = ri.ref[None, None, :2] - corners_xy
        cross = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
        full_az = np.all(cross >= -1e-9, axis=1) | np.all(cross <= 1e-9, axis=1) | (diff.max(1) - diff.min(1) > np.pi - 1e-6)
    else:
        rr = disk_r + ri.eps
        half = np.arcsin(np.clip(rr / np.maximum(rho, 1e-12), 0.0, 1.0))
        lo, hi = azc - half - pad, azc + half + pad
        full_az = rho <= rr * (1 + 1e-9)
    lo = np.where(full_az, -np.pi - pad, lo)
    hi = np.where(full_az, np.pi + pad, hi)
    rs = sphere_r + ri.eps
    full_el = dist <= rs
    he = np.arcsin(np.clip(rs / np.maximum(dist, 1e-12), 0.0, 1.0))
    elc = np.arctan2(rel[:, 2], rho)
    el_lo = np.where(full_el, -np.inf, elc - he - pad)
    el_hi = np.where(full_el, np.inf, elc + he + pad)
    alive = dist - rs <= max_distance_m
    ids = np.arange(m)
    # split intervals that wrap around +-pi
    iv_id, iv_lo, iv_hi = [ids], [np.maximum(lo, -np.pi)], [np.minimum(hi, np.pi)]
    wl = lo < -np.pi
    iv_id.append(ids[wl])
    iv_lo.append(lo[wl] + 2 * np.pi)
    iv_hi.append(np.full(int(wl.sum()), np.pi))
    wh = hi > np.pi
    iv_id.append(ids[wh])
    iv_lo.append(np.full(int(wh.sum()), -np.pi))
    iv_hi.append(hi[wh] - 2 * np.pi)
    iv_id_a = np.concatenate(iv_id)
    iv_lo_a, iv_hi_a = np.concatenate(iv_lo), np.concatenate(iv_hi)
    keep = alive[iv_id_a]
    iv_id_a, iv_lo_a, iv_hi_a = iv_id_a[keep], iv_lo_a[keep], iv_hi_a[keep]
    start = np.searchsorted(ri.az_sorted, iv_lo_a, side="left")
    stop = np.searchsorted(ri.az_sorted, iv_hi_a, side="right")
    lens = np.maximum(stop - start, 0)
    total = int(lens.sum())
    if total:
        offs = np.cumsum(lens) - lens
        pos = np.arange(total, dtype=np.int64) + np.repeat(start - offs, lens)
        rays = ri.order[pos]
        prims = np.repeat(iv_id_a, lens)
        e = ri.el[rays]
        ok = (e >= el_lo[prims]) & (e <= el_hi[prims])
        if t_limit is not None:
            ok &= (dist - rs)[prims] <= t_limit[rays]
        rays, prims = rays[ok], prims[ok]
    else:
        rays, prims = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if ri.vertical.size:
        alive_ids = ids[alive]
        rays = np.concatenate([rays, np.repeat(ri.vertical, alive_ids.size)])
        prims = np.concatenate([prims, np.tile(alive_ids, ri.vertical.size)])
    return rays.astype(np.int64), prims.astype(np.int64)


# --------------------------------------------------------------------------- intersection kernels


def intersect_boxes(boxes: BoxSet, o: np.ndarray, d: np.ndarray, prims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-box distances (n,) (inf on miss or origin inside) and hit faces (n,) int8.

    ``o`` (n, 3) or (1, 3) world origins and ``d`` (n, 3) unit directions paired
    with ``prims`` (n,). Face code = 2 * axis + (1 if the outward normal is +axis else 0).
    """
    c = boxes.centre_xyz[prims]
    yaw = boxes.yaw_rad[prims]
    cy, sy = np.cos(yaw), np.sin(yaw)
    ox, oy, oz = o[:, 0] - c[:, 0], o[:, 1] - c[:, 1], o[:, 2] - c[:, 2]
    h = boxes.half_extents_m[prims]
    lo = (cy * ox + sy * oy, -sy * ox + cy * oy, oz)
    ld = (cy * d[:, 0] + sy * d[:, 1], -sy * d[:, 0] + cy * d[:, 1], d[:, 2])
    tn = tf = None
    tmins = []
    for a in range(3):
        da = np.where(np.abs(ld[a]) < 1e-12, 1e-12, ld[a])
        inv = 1.0 / da
        t1 = (-h[:, a] - lo[a]) * inv
        t2 = (h[:, a] - lo[a]) * inv
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        tmins.append(tmin)
        tn = tmin if tn is None else np.maximum(tn, tmin)
        tf = tmax if tf is None else np.minimum(tf, tmax)
    hit = (tn <= tf) & (tn > 1e-6)
    axis = np.where(tmins[0] >= tn, 0, np.where(tmins[1] >= tn, 1, 2))
    dsel = np.where(axis == 0, ld[0], np.where(axis == 1, ld[1], ld[2]))
    face = (2 * axis + (dsel < 0)).astype(np.int8)
    return np.where(hit, tn, np.inf), face


def intersect_ellipsoids(ells: EllipsoidSet, o: np.ndarray, d: np.ndarray, prims: np.ndarray) -> np.ndarray:
    """Ray-ellipsoid entry distances (n,) (inf on miss or origin inside)."""
    r = ells.radii_m[prims]
    p = (o - ells.centre_xyz[prims]) / r
    q = d / r
    a = np.einsum("ij,ij->i", q, q)
    b = 2.0 * np.einsum("ij,ij->i", p, q)
    cc = np.einsum("ij,ij->i", p, p) - 1.0
    disc = b * b - 4.0 * a * cc
    ok = (disc >= 0) & (cc > 0)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return np.where(ok & (t > 1e-6), t, np.inf)


# --------------------------------------------------------------------------- texturing


def _hash01(*ints: np.ndarray) -> np.ndarray:
    """Deterministic per-integer-tuple pseudo-random values in [0, 1)."""
    h = np.full(np.broadcast(*ints).shape, 0x9E3779B97F4A7C15, dtype=np.uint64)
    for k, v in enumerate(ints):
        x = np.asarray(v).astype(np.int64).astype(np.uint64)
        h ^= x * np.uint64([0xBF58476D1CE4E5B9, 0x94D049BB133111EB, 0xD6E8FEB86659FD93, 0xA0761D6478BD642F][k % 4])
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xFF51AFD7ED558CCD)
        h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def sample_ground(
    ground: GroundTexture,
    x: np.ndarray,
    y: np.ndarray,
    across_m: np.ndarray | None = None,
    along_m: np.ndarray | None = None,
    along_xy: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Filtered ground albedo (n, 3) float32 0..1 and nearest labels (n,) uint8 at town points (n,).

    ``across_m`` / ``along_m`` are a pixel's footprint on the ground across and along
    the viewing direction ``along_xy`` (n, 2, unit). The mip level follows
    max(across, along / 3) and three taps spread along the footprint (a cheap
    anisotropic filter). Without footprints: bilinear at full resolution.
    """
    n = x.shape[0]
    albedo = np.zeros((n, 3), dtype=np.float32)
    mpp0 = ground.grid.metres_per_pixel
    n_levels = len(ground.albedo_levels)
    if across_m is None:
        level = np.zeros(n, dtype=np.int64)
        taps = [(x, y, 1.0)]
    else:
        along = along_m if along_m is not None else across_m
        fp = np.maximum(across_m, along / 3.0)
        level = np.clip(np.floor(np.log2(np.maximum(fp, 1e-9) / mpp0) + 0.5), 0, n_levels - 1).astype(np.int64)
        if along_xy is None:
            taps = [(x, y, 1.0)]
        else:
            step = along / 3.0
            taps = [(x + k * step * along_xy[:, 0], y + k * step * along_xy[:, 1], 1.0 / 3.0) for k in (-1, 0, 1)]
    for lv in range(n_levels):
        m = level == lv
        if not m.any():
            continue
        g = ground.grid if lv == 0 else ground.grid.coarser(1 << lv)
        acc = np.zeros((int(m.sum()), 3), dtype=np.float32)
        for tx, ty, w in taps:
            acc += bilinear_sample(ground.albedo_levels[lv], g, tx[m], ty[m]) * np.float32(w / 255.0)
        albedo[m] = acc
    c, r = ground.grid.en_to_index(x, y)
    return albedo, ground.labels[r, c]


def sky_colour(d: np.ndarray) -> np.ndarray:
    """(n, 3) float32 sky colour for unit directions (n, 3): a gradient by elevation."""
    el = np.clip(d[:, 2], 0.0, 1.0).astype(np.float32)
    f = np.sqrt(el)[:, None]
    return _SKY_HORIZON * (1 - f) + _SKY_ZENITH * f


def _facade_albedo(boxes: BoxSet, prim: np.ndarray, face: np.ndarray, local: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Procedural windows, floors, door and plinth on building walls (n hits)."""
    h = boxes.half_extents_m[prim]
    prm = boxes.params[prim].astype(np.float64)
    floor_h, spacing, wfrac, hfrac, shop, door_frac = (prm[:, k] for k in range(6))
    axis = face // 2
    along = np.where(axis == 0, local[:, 1] + h[:, 1], local[:, 0] + h[:, 0])
    wall = np.where(axis == 0, 2 * h[:, 1], 2 * h[:, 0])
    height = 2 * h[:, 2]
    n_cols = np.maximum(np.floor((wall - 1.0) / spacing), 1.0)
    margin = 0.5 * (wall - n_cols * spacing)
    u = (along - margin) / spacing
    col = np.floor(u)
    fu = u - col
    fz = z / floor_h
    flo = np.floor(fz)
    fv = fz - flo
    n_floors = np.floor(height / floor_h)
    in_col = (col >= 0) & (col < n_cols) & (np.abs(fu - 0.5) < wfrac / 2)
    in_row = (fv > 0.35) & (fv < 0.35 + hfrac) & (flo < n_floors) & (z < height - 0.6)
    shop_row = (flo == 0) & (shop > 0.5)
    in_row = np.where(shop_row, (fv > 0.1) & (fv < 0.8), in_row)
    in_col = np.where(shop_row, (col >= 0) & (col < n_cols) & (np.abs(fu - 0.5) < 0.42), in_col)
    window = in_col & in_row
    oid = boxes.object_id[prim]
    base = boxes.rgb[prim] * (0.94 + 0.08 * _hash01(oid, flo, face)).astype(np.float32)[:, None]
    jitter = _hash01(oid, flo, col, face).astype(np.float32)
    glass = boxes.alt_rgb[prim] * (0.65 + 0.5 * jitter)[:, None] + 0.12 * (jitter > 0.85)[:, None]
    out = np.where(window[:, None], glass, base)
    band = (np.abs(fv) < 0.03) | (np.abs(fv - 1) < 0.03)
    out = np.where((band & ~window)[:, None], out * 0.85, out)
    door = (face == 2) & (np.abs(along - door_frac * wall) < 0.6) & (z < 2.2) & (shop < 0.5)
    out = np.where(door[:, None], np.array([0.28, 0.2, 0.14], dtype=np.float32), out)
    out = np.where((z < 0.35)[:, None], out * 0.7, out)
    return out.astype(np.float32)


# --------------------------------------------------------------------------- main entry


def cast_rays(
    scene: Scene,
    origins: np.ndarray,
    directions: np.ndarray,
    pixel_angle_rad: float = 0.0,
    max_distance_m: float = np.inf,
    shade: bool = True,
) -> Hits:
    """Nearest hits of N rays (origins (N, 3) or (3,), directions (N, 3), any length) with the scene.

    ``pixel_angle_rad`` (the angular size of one ray's pixel) selects the ground
    texture's mip level. ``shade=False`` skips texturing and shading (colour =
    albedo = 0) for speed, e.g. for lidar.
    """
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = d.shape[0]
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), (n, 3))
    ri = _ray_index(o, d)
    single = ri.eps == 0.0
    cand: list[tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]] = []
    t_ground = np.full(n, np.inf)
    # the ground: the plane z = 0, or the terrain
    if scene.ground is not None:
        if scene.terrain is not None:
            tg_all = scene.terrain.intersect(o, d)
            gm = np.nonzero(np.isfinite(tg_all))[0]
            tg = tg_all[gm]
        else:
            gm = np.nonzero((d[:, 2] < -1e-9) & (o[:, 2] > 0))[0]
            tg = -o[gm, 2] / d[gm, 2]
        ok = tg <= max_distance_m
        t_ground[gm[ok]] = tg[ok]
        cand.append((gm[ok], tg[ok], HIT_GROUND, np.full(int(ok.sum()), -1, np.int64), np.zeros(int(ok.sum()), np.int8)))
    # boxes
    bx = scene.boxes
    if bx.count:
        cy, sy = np.cos(bx.yaw_rad), np.sin(bx.yaw_rad)
        hx, hy = bx.half_extents_m[:, 0], bx.half_extents_m[:, 1]
        loc = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64)
        lx = loc[None, :, 0] * hx[:, None]
        ly = loc[None, :, 1] * hy[:, None]
        corners = np.stack(
            [bx.centre_xyz[:, 0:1] + cy[:, None] * lx - sy[:, None] * ly, bx.centre_xyz[:, 1:2] + sy[:, None] * lx + cy[:, None] * ly],
            axis=2,
        )
        rays, prims = _candidate_pairs(
            ri, bx.centre_xyz, np.hypot(hx, hy), np.linalg.norm(bx.half_extents_m, axis=1), corners, max_distance_m, t_ground
        )
        for k in range(0, rays.size, _PAIR_CHUNK):
            r, p = rays[k : k + _PAIR_CHUNK], prims[k : k + _PAIR_CHUNK]
            t, face = intersect_boxes(bx, ri.ref[None] if single else o[r], d[r], p)
            hit = np.isfinite(t) & (t <= max_distance_m)
            cand.append((r[hit], t[hit], HIT_BOX, p[hit], face[hit]))
    el = scene.ellipsoids
    if el.count:
        rays, prims = _candidate_pairs(
            ri, el.centre_xyz, el.radii_m[:, :2].max(axis=1), el.radii_m.max(axis=1), None, max_distance_m, t_ground
        )
        for k in range(0, rays.size, _PAIR_CHUNK):
            r, p = rays[k : k + _PAIR_CHUNK], prims[k : k + _PAIR_CHUNK]
            t = intersect_ellipsoids(el, ri.ref[None] if single else o[r], d[r], p)
            hit = np.isfinite(t) & (t <= max_distance_m)
            cand.append((r[hit], t[hit], HIT_ELLIPSOID, p[hit], np.zeros(int(hit.sum()), np.int8)))
    # nearest candidate per ray
    best_t = np.full(n, np.inf)
    kind = np.zeros(n, dtype=np.int8)
    prim = np.full(n, -1, dtype=np.int64)
    face = np.zeros(n, dtype=np.int8)
    if cand:
        c_ray = np.concatenate([c[0] for c in cand])
        c_t = np.concatenate([c[1] for c in cand])
        c_kind = np.concatenate([np.full(c[0].size, c[2], np.int8) for c in cand])
        c_prim = np.concatenate([c[3] for c in cand])
        c_face = np.concatenate([c[4] for c in cand])
        np.minimum.at(best_t, c_ray, c_t)
        win = np.nonzero(c_t == best_t[c_ray])[0]
        kind[c_ray[win]] = c_kind[win]
        prim[c_ray[win]] = c_prim[win]
        face[c_ray[win]] = c_face[win]
    hit = kind != HIT_SKY
    point = np.full((n, 3), np.nan)
    point[hit] = o[hit] + best_t[hit, None] * d[hit]
    label = np.zeros(n, dtype=np.uint8)
    normal = np.zeros((n, 3), dtype=np.float32)
    albedo = np.zeros((n, 3), dtype=np.float32)
    lit = np.ones(n, dtype=np.float32)
    # ground
    g = np.nonzero(kind == HIT_GROUND)[0]
    normal[g, 2] = 1.0
    if g.size and scene.terrain is not None:
        slope = scene.terrain.sample(point[g, 0], point[g, 1])
        up = np.stack([-slope[:, 1], -slope[:, 2], np.ones(g.size, np.float32)], axis=1)
        normal[g] = up / np.linalg.norm(up, axis=1, keepdims=True)
    if g.size:
        across = along = along_xy = None
        if pixel_angle_rad > 0:
            across = best_t[g] * pixel_angle_rad
            along = across / np.maximum(-d[g, 2], 0.01)
            hd = d[g, :2]
            along_xy = hd / np.maximum(np.linalg.norm(hd, axis=1, keepdims=True), 1e-12)
        if shade:
            albedo[g], label[g] = sample_ground(scene.ground, point[g, 0], point[g, 1], across, along, along_xy)
            if scene.ground.shade is not None and scene.ground.shade_grid is not None:
                lit[g] = bilinear_sample(scene.ground.shade, scene.ground.shade_grid, point[g, 0], point[g, 1]) / 255.0
        else:
            c_, r_ = scene.ground.grid.en_to_index(point[g, 0], point[g, 1])
            label[g] = scene.ground.labels[r_, c_]
    # boxes
    b = np.nonzero(kind == HIT_BOX)[0]
    if b.size:
        pb, fb = prim[b], face[b]
        axis = fb // 2
        sgn = np.where(fb % 2 == 1, 1.0, -1.0)
        yaw = bx.yaw_rad[pb]
        cy, sy = np.cos(yaw), np.sin(yaw)
        nl = np.zeros((b.size, 3))
        nl[np.arange(b.size), axis] = sgn
        normal[b] = np.stack([cy * nl[:, 0] - sy * nl[:, 1], sy * nl[:, 0] + cy * nl[:, 1], nl[:, 2]], axis=1)
        top = fb == 5
        label[b] = np.where(top, bx.top_label[pb], bx.label[pb])
        if shade:
            rel = point[b] - bx.centre_xyz[pb]
            local = np.stack([cy * rel[:, 0] + sy * rel[:, 1], -sy * rel[:, 0] + cy * rel[:, 1], rel[:, 2]], axis=1)
            col = np.where(top[:, None], bx.top_rgb[pb], bx.rgb[pb])
            mat = bx.material[pb]
            fac = (mat == MAT_FACADE) & ~top & (axis < 2)
            if fac.any():
                zb = point[b[fac], 2] - (bx.centre_xyz[pb[fac], 2] - bx.half_extents_m[pb[fac], 2])
                if scene.terrain is not None:  # floors count from the terrain at the centre, not the foundation
                    zb = zb - _FOUNDATION_M
                col[fac] = _facade_albedo(bx, pb[fac], fb[fac], local[fac], zb)
            cab = (mat == MAT_CAR_CABIN) & ~top
            col[cab] = bx.alt_rgb[pb[cab]]
            low = (mat == MAT_CAR_BODY) & (local[:, 2] < -bx.half_extents_m[pb, 2] + 0.18)
            col[low] = np.array([0.08, 0.08, 0.09], dtype=np.float32)
            albedo[b] = col
    # ellipsoids (canopies)
    shading_normal = normal
    e = np.nonzero(kind == HIT_ELLIPSOID)[0]
    if e.size and shade:
        shading_normal = normal.copy()
    if e.size:
        pe = prim[e]
        rel = (point[e] - el.centre_xyz[pe]) / el.radii_m[pe] ** 2
        nrm = rel / np.linalg.norm(rel, axis=1, keepdims=True)
        label[e] = el.label[pe]
        if shade:
            q = np.floor(point[e] * 4.0).astype(np.int64)
            q2 = np.floor(point[e] * 1.2).astype(np.int64)
            v1 = _hash01(q[:, 0], q[:, 1], q[:, 2])
            v2 = _hash01(q2[:, 0], q2[:, 1], q2[:, 2], el.object_id[pe])
            albedo[e] = el.rgb[pe] * (0.7 + 0.35 * v1 + 0.25 * v2).astype(np.float32)[:, None]
        normal[e] = nrm
        if shade:
            jit = np.stack([_hash01(q[:, 0], q[:, 1], q[:, 2], np.full(e.size, k)) for k in range(3)], axis=1) - 0.5
            leafy = nrm + 0.45 * jit
            shading_normal[e] = leafy / np.linalg.norm(leafy, axis=1, keepdims=True)
    if shade:
        ndl = np.maximum(shading_normal @ scene.sun_dir.astype(np.float32), 0.0)
        colour = albedo * (scene.ambient + scene.diffuse * ndl * lit)[:, None]
        colour[~hit] = sky_colour(d[~hit])
    else:
        colour = albedo
    return Hits(best_t, label, colour.astype(np.float32), albedo, point, normal, kind, prim)
