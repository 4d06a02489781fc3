"""Satellite-like orthophoto of a town (true orthographic, north-up).

The ground albedo is resampled from the town's texture pyramid; building roofs
(gable / hip slopes shaded by the sun, flat roofs with parapets and rooftop
structures), tree canopies and the satellite's cars are painted in order of
their top height; building, tree and car shadows are cast for a seeded sun.
Finally an appearance gap to the ground camera is applied: colour balance,
gamma, haze, saturation, blur, sensor noise and JPEG degradation.

Generator version 3 adds an off-nadir view (:mod:`.relief`: everything above the ground leans, the walls facing
the satellite show), the satellite's other day (:mod:`.satellite_day`) and the street furniture's tops.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from sequences.satellite_map import TileGrid

from .labels import Label
from .objects import Building, Car, Tree
from .rasters import SHIFT_BITS, cv_points, fill_polygons, town_grid
from .relief import SatelliteView, visible_walls
from .satellite_day import SatelliteDay, apply_satellite_day, degrade, jpeg_again
from .shadows import ground_shadow_polygons, rasterize_shadows, sun_direction
from .shapes import OrientedBox
from .street_furniture import FurnitureItem
from .town import Town

_AMBIENT, _DIFFUSE = 0.5, 0.6


def orthophoto_grid(town: Town, metres_per_pixel: float) -> TileGrid:
    """The raster grid of :func:`render_orthophoto` for this town and resolution."""
    return town_grid(town.config.size_m, metres_per_pixel)


def _rotate_local(box_centre: tuple[float, float], yaw: float, local: np.ndarray) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(box_centre)


def _shade(normal: np.ndarray, sun: np.ndarray) -> float:
    flat = _AMBIENT + _DIFFUSE * max(float(sun[2]), 0.0)
    return (_AMBIENT + _DIFFUSE * max(float(normal @ sun), 0.0)) / flat


class _Painter:
    def __init__(self, grid: TileGrid, rgb: np.ndarray, labels: np.ndarray, sun: np.ndarray, rng: np.random.Generator, view: SatelliteView):
        self.grid, self.rgb, self.labels, self.sun, self.rng, self.view = grid, rgb, labels, sun, rng, view

    def poly(self, poly: np.ndarray, colour: np.ndarray, label: int | None, z_m: float = 0.0) -> None:
        """Fill a polygon given at ground level as the satellite sees it at height ``z_m``."""
        if z_m:
            poly = self.view.shift(poly, z_m)
        fill_polygons(self.rgb, self.grid, [poly], tuple(float(c) for c in colour))
        if label is not None:
            fill_polygons(self.labels, self.grid, [poly], int(label))

    def roof(self, b: Building) -> None:
        rng = self.rng
        base = np.asarray(b.roof_rgb, dtype=np.float64) * rng.uniform(0.92, 1.08)
        pitch = math.radians(rng.uniform(25.0, 40.0))
        sp, cp = math.sin(pitch), math.cos(pitch)
        for part in b.parts:
            self.walls(b, part)
        for part in b.parts:
            z = part.z_max_m
            L, W = part.length_m, part.width_m
            c, s = math.cos(part.yaw_rad), math.sin(part.yaw_rad)
            ex, ey = np.array([c, s]), np.array([-s, c])
            swap = W > L  # ridge along the longer axis
            if swap:
                L, W, ex, ey = W, L, ey, -ex
            yaw = math.atan2(ex[1], ex[0])
            ctr = part.centre_xy
            faces: list[tuple[np.ndarray, np.ndarray]] = []
            if b.roof_type == "gable":
                faces.append((np.array([[-L / 2, 0], [L / 2, 0], [L / 2, W / 2], [-L / 2, W / 2]]), sp * ey))
                faces.append((np.array([[-L / 2, 0], [L / 2, 0], [L / 2, -W / 2], [-L / 2, -W / 2]]), -sp * ey))
            elif b.roof_type == "hip":
                r = (L - W) / 2
                faces.append((np.array([[-L / 2, W / 2], [L / 2, W / 2], [r, 0], [-r, 0]]), sp * ey))
                faces.append((np.array([[-L / 2, -W / 2], [L / 2, -W / 2], [r, 0], [-r, 0]]), -sp * ey))
                faces.append((np.array([[L / 2, -W / 2], [L / 2, W / 2], [r, 0]]), sp * ex))
                faces.append((np.array([[-L / 2, -W / 2], [-L / 2, W / 2], [-r, 0]]), -sp * ex))
            if faces:
                for local, nh in faces:
                    n = np.array([nh[0], nh[1], cp])
                    self.poly(_rotate_local(ctr, yaw, local), base * _shade(n, self.sun), int(Label.ROOF), z)
                ridge = _rotate_local(
                    ctr,
                    yaw,
                    np.array(
                        [[-L / 2 if b.roof_type == "gable" else -(L - W) / 2, 0.0], [L / 2 if b.roof_type == "gable" else (L - W) / 2, 0.0]]
                    ),
                )
                self._line(ridge, base * 1.15, 0.25, z)
            else:
                corners = part.corners_xy()
                self.poly(corners, base, int(Label.ROOF), z)
                self._line(np.concatenate([corners, corners[:1]]), base * 0.75, 0.35, z)
        for st in b.roof_structures:
            k = -self.sun[:2] / max(self.sun[2], 0.1) * (st.z_max_m - st.z_min_m)
            self.poly(st.corners_xy() + k, base * 0.55, None, st.z_min_m)
            self.poly(st.corners_xy(), np.asarray((185.0, 185.0, 180.0)) * rng.uniform(0.8, 1.1), int(Label.ROOF), st.z_max_m)

    def walls(self, b: Building, part: OrientedBox) -> None:
        """The walls of one part facing an off-nadir satellite: facade colour, a window band per floor."""
        facade = np.asarray(b.facade_rgb, dtype=np.float64)
        window = np.asarray(b.window_rgb, dtype=np.float64)
        floors = np.arange(part.z_min_m, part.z_max_m - 0.5 * b.floor_height_m, b.floor_height_m)
        for quad, normal in visible_walls(part.corners_xy(), self.view, part.z_min_m, part.z_max_m):
            shade = _shade(np.array([normal[0], normal[1], 0.0]), self.sun)
            fill_polygons(self.rgb, self.grid, [quad], tuple(float(c) for c in facade * shade))
            fill_polygons(self.labels, self.grid, [quad], int(Label.FACADE))
            lean = self.view.lean_per_metre
            p0, p1 = quad[0] - part.z_min_m * lean, quad[1] - part.z_min_m * lean  # the wall's ends on the ground
            for z in floors:
                z0 = z + 0.3 * b.floor_height_m
                z1 = z0 + 0.6 * b.window_height_frac * b.floor_height_m
                band = np.array([p0 + z0 * lean, p1 + z0 * lean, p1 + z1 * lean, p0 + z1 * lean])
                fill_polygons(self.rgb, self.grid, [band], tuple(float(c) for c in window * shade))

    def _line(self, pts: np.ndarray, colour: np.ndarray, width_m: float, z_m: float = 0.0) -> None:
        if z_m:
            pts = self.view.shift(pts, z_m)
        th = max(1, int(round(width_m / self.grid.metres_per_pixel)))
        cv2.polylines(self.rgb, [cv_points(self.grid, pts)], False, tuple(float(c) for c in colour), th, cv2.LINE_AA, SHIFT_BITS)

    def canopy(self, t: Tree) -> None:
        rng = self.rng
        base = np.asarray(t.canopy_rgb, dtype=np.float64)
        sun_h = self.sun[:2] / max(float(np.hypot(*self.sun[:2])), 1e-9)
        ang = np.linspace(0, 2 * np.pi, 28, endpoint=False)
        ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
        if np.any(self.view.lean_per_metre):  # the trunk, seen from the side, up to the lowest canopy
            trunk = np.array([t.trunk_xy, t.trunk_xy]) + np.outer([0.0, t.trunk_height_m], self.view.lean_per_metre)
            self._line(trunk, np.asarray(t.trunk_rgb, dtype=np.float64), 2.0 * t.trunk_radius_m)
        for cp in t.canopies:
            c = self.view.shift(np.asarray(cp.centre_xyz[:2]), cp.centre_xyz[2])
            r = cp.radius_xy_m * rng.uniform(0.95, 1.05)
            wobble = 1.0 + 0.08 * np.sin(3 * ang + rng.uniform(0, 6.28)) + 0.05 * np.sin(5 * ang + rng.uniform(0, 6.28))
            self.poly(c + r * ring * wobble[:, None], base * 0.8, int(Label.TREE))
            for _ in range(int(8 + 4 * r)):
                off = rng.normal(0.0, 0.38 * r, 2)
                if np.hypot(*off) > 0.75 * r:
                    continue
                rr = r * rng.uniform(0.18, 0.38)
                f = 0.85 + 0.35 * float(off @ sun_h) / r + rng.uniform(-0.08, 0.12)
                self.poly(c + off + rr * ring, base * f, None)

    def furniture(self, item: FurnitureItem) -> None:
        """A piece of street furniture: its sides facing the satellite, then its top."""
        rgb = np.asarray(item.rgb, dtype=np.float64)
        b = item.box
        for quad, normal in visible_walls(b.corners_xy(), self.view, b.z_min_m, b.z_max_m):
            self.poly(quad, rgb * _shade(np.array([normal[0], normal[1], 0.0]), self.sun), item.label)
        self.poly(b.corners_xy(), rgb, item.label, b.z_max_m)

    def car(self, car: Car) -> None:
        rgb = np.asarray(car.rgb, dtype=np.float64)
        self.poly(car.body.corners_xy(), rgb * 0.9, int(Label.CAR), car.body.z_max_m)
        cab = car.cabin
        self.poly(cab.corners_xy(), np.asarray((35.0, 40.0, 45.0)), None, cab.z_max_m)
        roof = type(cab)(cab.centre_xy, cab.yaw_rad, cab.length_m * 0.6, cab.width_m * 0.85, cab.z_min_m, cab.z_max_m)
        self.poly(roof.corners_xy(), rgb, None, cab.z_max_m)


def _appearance_gap(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Colour balance, gamma, haze, saturation, blur, noise and JPEG on a float32 (H, W, 3) 0..255 image."""
    gains = rng.uniform(0.88, 1.12, 3)
    gains = gains / gains.mean() * rng.uniform(0.9, 1.1)
    img = np.clip(rgb * gains.astype(np.float32), 0.0, 255.0) / 255.0
    img = img ** np.float32(rng.uniform(0.85, 1.2))
    haze = float(rng.uniform(0.03, 0.15))
    img = img * (1 - haze) + haze * np.array([0.8, 0.82, 0.86], dtype=np.float32)
    grey = img.mean(axis=2, keepdims=True)
    img = grey + np.float32(rng.uniform(0.7, 1.1)) * (img - grey)
    img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.5, 1.1)))
    img = img * 255.0 + rng.normal(0.0, rng.uniform(1.5, 3.5), img.shape).astype(np.float32)
    out = np.clip(np.round(img), 0, 255).astype(np.uint8)
    ok, enc = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(50, 86))])
    if ok:
        out = cv2.cvtColor(cv2.imdecode(enc, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def render_orthophoto(town: Town, metres_per_pixel: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """North-up true orthophoto of the whole town (generator version 2): rgb (H, W, 3) uint8 and labels (H, W) uint8.

    ``seed`` draws the satellite's sun, roof/canopy details and the appearance gap.
    The satellite sees the parked cars of both views plus the satellite-only ones,
    never the moving cars nor the ground-only parked cars.
    """
    rgb, labels, _ = render_satellite(town, metres_per_pixel, seed)
    return rgb, labels


def render_satellite(
    town: Town,
    metres_per_pixel: float,
    seed: int,
    view: SatelliteView | None = None,
    day_rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, SatelliteDay | None]:
    """The town's satellite image: rgb (H, W, 3) uint8, labels (H, W) uint8 and what its other day changed.

    ``view``: an off-nadir satellite (None: nadir, a true ortho); ``day_rng``: the stream of the satellite's other
    day (:mod:`.satellite_day`; None: the day of version 2). Everything else is drawn from ``seed`` as in
    :func:`render_orthophoto`, so with neither the image is version 2's. Street furniture
    (``town.street_furniture``) is painted with the buildings.
    """
    view = view if view is not None else SatelliteView.nadir()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0A7]))
    grid = orthophoto_grid(town, metres_per_pixel)
    g0 = town.ground_grid
    level = 0
    while level + 1 < len(town.ground_albedo_pyramid) and g0.metres_per_pixel * (1 << (level + 1)) <= metres_per_pixel * (1 + 1e-9):
        level += 1
    src_grid = g0 if level == 0 else g0.coarser(1 << level)
    flags = cv2.WARP_INVERSE_MAP
    H, W = grid.size_hw
    rgb = cv2.warpAffine(
        town.ground_albedo_pyramid[level],
        grid.resample_affine_from(src_grid),
        (W, H),
        flags=cv2.INTER_LINEAR | flags,
        borderMode=cv2.BORDER_REPLICATE,
    ).astype(np.float32)
    labels = cv2.warpAffine(
        town.ground_labels, grid.resample_affine_from(g0), (W, H), flags=cv2.INTER_NEAREST | flags, borderMode=cv2.BORDER_REPLICATE
    )
    sun = sun_direction(float(rng.uniform(0, 2 * np.pi)), math.radians(float(rng.uniform(35.0, 65.0))))
    cars = town.satellite_cars()
    shadow = rasterize_shadows(ground_shadow_polygons(town.buildings, town.trees, cars, sun), grid, blur_m=0.35)
    strength = float(rng.uniform(0.45, 0.65))
    tint = np.array([1.0, 1.03, 1.12], dtype=np.float32)
    rgb *= (1.0 - strength * shadow)[..., None] * (1.0 + (tint - 1.0) * shadow[..., None])
    painter = _Painter(grid, rgb, labels, sun, rng, view)
    items: list[tuple[float, int, int, object]] = []
    for b in town.buildings:
        items.append((b.height_m, 2, b.building_id, b))
    for t in town.trees:
        items.append((max(cp.centre_xyz[2] + cp.radius_z_m for cp in t.canopies), 1, t.tree_id, t))
    for c in cars:
        items.append((c.cabin.z_max_m, 0, c.car_id, c))
    for k, f in enumerate(town.street_furniture):
        items.append((f.box.z_max_m, 3, k, f))
    items.sort(key=lambda it: (it[0], it[1], it[2]))
    for _, kind, _, obj in items:
        if kind == 2:
            painter.roof(obj)  # type: ignore[arg-type]
        elif kind == 1:
            painter.canopy(obj)  # type: ignore[arg-type]
        elif kind == 3:
            painter.furniture(obj)  # type: ignore[arg-type]
        else:
            painter.car(obj)  # type: ignore[arg-type]
    day = None
    if day_rng is not None:
        old_over_new = np.asarray(town.palette.asphalt, np.float64) / np.maximum(np.asarray(town.palette.asphalt_patch, np.float64), 1.0)
        day = apply_satellite_day(rgb, labels, grid, town.grid_rotation_rad, day_rng, town.resurfaced, old_over_new)
        rgb = degrade(rgb, day_rng)
    out = _appearance_gap(rgb, rng)
    if day_rng is not None:
        out = jpeg_again(out, day_rng)
    return out, labels, day
