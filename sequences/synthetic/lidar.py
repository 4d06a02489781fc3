"""A Velodyne HDL-64-like spinning lidar: beams over an elevation range, full 360 deg azimuth."""

from __future__ import annotations

import numpy as np

from .labels import Label
from .raycast import Scene, build_scene, cast_rays
from .town import Town

# base reflectance per label (index = Label value)
_REFLECTANCE = np.zeros(256, dtype=np.float32)
for _label, _r in [
    (Label.ROAD, 0.10),
    (Label.LANE_MARKING, 0.70),
    (Label.CROSSWALK, 0.65),
    (Label.CURB, 0.30),
    (Label.SIDEWALK, 0.25),
    (Label.GRASS, 0.35),
    (Label.FACADE, 0.30),
    (Label.ROOF, 0.25),
    (Label.TREE, 0.40),
    (Label.CAR, 0.45),
    (Label.TRUNK, 0.30),
    (Label.DRIVEWAY, 0.22),
    (Label.LOT, 0.28),
    (Label.FURNITURE, 0.50),
]:
    _REFLECTANCE[int(_label)] = _r


def lidar_directions(n_beams: int, n_azimuth: int, elevation_deg: tuple[float, float] = (2.0, -24.8)) -> np.ndarray:
    """(n_beams * n_azimuth, 3) unit directions in the lidar frame (x forward, y left, z up).

    Beam-major order: beam 0 is the top beam; azimuth starts forward and turns counter-clockwise.
    """
    el = np.deg2rad(np.linspace(elevation_deg[0], elevation_deg[1], n_beams))
    az = 2.0 * np.pi * np.arange(n_azimuth) / n_azimuth
    e, a = np.meshgrid(el, az, indexing="ij")
    ce = np.cos(e)
    return np.stack([ce * np.cos(a), ce * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)


def cast_lidar(
    town: Town,
    T_world_lidar: np.ndarray,
    time_s: float,
    n_beams: int,
    n_azimuth: int,
    rng: np.random.Generator,
    max_range_m: float = 120.0,
    range_noise_m: float = 0.02,
    elevation_deg: tuple[float, float] = (2.0, -24.8),
    scene: Scene | None = None,
) -> np.ndarray:
    """One sweep: (N, 4) float32 points (x, y, z in the lidar frame, reflectance in [0, 1]); misses dropped.

    Ranges get Gaussian noise (``range_noise_m``); reflectance depends on the label,
    the incidence angle and a little noise. Moving cars at ``time_s`` are included.
    """
    T = np.asarray(T_world_lidar, dtype=np.float64)
    d_lidar = lidar_directions(n_beams, n_azimuth, elevation_deg)
    origin = T[:3, 3]
    d_world = d_lidar @ T[:3, :3].T
    if scene is None:
        scene = build_scene(town, time_s, centre_xy=origin[:2], radius_m=max_range_m + 10.0, exclude_xy=origin[:2])
    hits = cast_rays(scene, origin, d_world, max_distance_m=max_range_m, shade=False)
    keep = np.isfinite(hits.t)
    r = hits.t[keep] + rng.normal(0.0, range_noise_m, int(keep.sum()))
    pts = d_lidar[keep] * r[:, None]
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[keep].astype(np.float64), d_world[keep]))
    refl = _REFLECTANCE[hits.label[keep]] * (0.4 + 0.6 * cos_inc) + rng.normal(0.0, 0.02, int(keep.sum()))
    out = np.empty((pts.shape[0], 4), dtype=np.float32)
    out[:, :3] = pts
    out[:, 3] = np.clip(refl, 0.0, 1.0)
    return out
