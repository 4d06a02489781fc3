"""The fused trajectory in WGS84 for GIS tools: ``fused_wgs84.csv`` (lat/lon, true-ENU yaw and covariance) and
``fused.geojson`` (RFC 7946: the track as a LineString plus one Point per frame).

The local frame (:class:`sequences.local_frame.LocalFrame`) is a transverse Mercator grid whose north is true north
only on the origin's meridian. Elsewhere the grid is turned by the meridian convergence gamma: true north points
gamma counter-clockwise from grid north (gamma > 0 east of the origin's meridian in the northern hemisphere, about
``delta_lon * sin(lat)``: 1.4 mrad = 78 mdeg 5 km east of an origin at 60 deg N). A heading or a covariance in true
east/north/up at the point (ENU) is the grid one turned clockwise by gamma. The grid's scale error (below 1e-6
within 6 km of the origin) is ignored: grid metres are taken as metres on the ground.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyproj

from fusion.metrics import CHI2_2DOF_95
from sequences.files import atomic_write_text
from sequences.geometry import wrap_angle_rad
from sequences.local_frame import LocalFrame

WGS84_CSV_NAME = "fused_wgs84.csv"
GEOJSON_NAME = "fused.geojson"

#: The columns of ``fused_wgs84.csv``, in order.
CSV_COLUMNS = ("t", "lat_deg", "lon_deg", "yaw_enu_rad", "cov_ee_m2", "cov_en_m2", "cov_nn_m2", "cov_yaw_rad2")

#: Decimals of the GeoJSON coordinates and the CSV's lat/lon (1e-10 deg is about 0.01 mm).
COORDINATE_DECIMALS = 10

#: Per-frame GeoJSON properties written by this module (given properties may not use these names).
_RESERVED_PROPERTIES = ("kind", "frame", "t", "yaw_enu_deg")


@dataclass(frozen=True)
class GeoPoses:
    """A trajectory in WGS84: (N,) lat_deg, lon_deg, yaw_enu_rad, convergence_rad (NaN where the pose is), (N,) finite mask."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    yaw_enu_rad: np.ndarray
    convergence_rad: np.ndarray
    finite: np.ndarray


# Geometry --------------------------------------------------------------------------------------------


def meridian_convergence_rad(local_frame: LocalFrame, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """(N,) angle (radians) from grid north counter-clockwise to true north at each point (finite lat/lon only).

    pyproj's ``meridian_convergence`` (degrees) has this sign: positive east of the central meridian in the
    northern hemisphere, where true north leans towards the meridian, i.e. west of grid north.
    """
    factors = pyproj.Proj(local_frame.crs).get_factors(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
    return np.radians(np.asarray(factors.meridian_convergence, np.float64))


def yaw_to_enu(yaw_local_rad: np.ndarray, convergence_rad: np.ndarray) -> np.ndarray:
    """(N,) yaw counter-clockwise from grid east -> from true east at the point, wrapped to [-pi, pi) (radians)."""
    return np.asarray(wrap_angle_rad(np.asarray(yaw_local_rad, np.float64) - convergence_rad))


def covariance_to_enu(covariances: np.ndarray, convergence_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 3) covariances of (x, y, yaw) in the grid -> of (east, north, yaw) in true ENU at each point.

    The position block (and its cross terms with yaw) turns clockwise by gamma: ``J C J^T`` with
    ``J = diag(R(-gamma), 1)``; the yaw variance is unchanged (a yaw offset does not change its spread).
    convergence_rad: (N,) gamma from :func:`meridian_convergence_rad`.
    """
    covariances = np.asarray(covariances, np.float64)
    c, s = np.cos(convergence_rad), np.sin(convergence_rad)
    rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # (N, 2, 2) R(-gamma)
    out = covariances.copy()  # block by block, so that a NaN in the position block leaves the yaw variance alone
    out[:, :2, :2] = rot @ covariances[:, :2, :2] @ np.transpose(rot, (0, 2, 1))
    out[:, :2, 2] = np.einsum("nij,nj->ni", rot, covariances[:, :2, 2])
    out[:, 2, :2] = np.einsum("nij,nj->ni", rot, covariances[:, 2, :2])
    return out


def ellipse95_axes(covariances: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) semi-major and semi-minor axes (metres) of the 95 % position ellipse and the major axis's angle (radians,
    counter-clockwise from the covariances' x axis, in [-pi/2, pi/2)); NaN where a covariance is not finite."""
    block = np.asarray(covariances, np.float64)[:, :2, :2]
    ok = np.all(np.isfinite(block), axis=(1, 2))
    major, minor, angle = (np.full(len(block), np.nan) for _ in range(3))
    values, vectors = np.linalg.eigh(block[ok])
    major[ok] = np.sqrt(CHI2_2DOF_95 * np.clip(values[:, 1], 0.0, None))
    minor[ok] = np.sqrt(CHI2_2DOF_95 * np.clip(values[:, 0], 0.0, None))
    angle[ok] = wrap_angle_rad(2.0 * np.arctan2(vectors[:, 1, 1], vectors[:, 0, 1])) / 2.0  # an axis: defined modulo pi
    return major, minor, angle


def to_geo_poses(poses: np.ndarray, local_frame: LocalFrame) -> GeoPoses:
    """(N, 3) [x_m, y_m, yaw_rad] in the local frame -> lat/lon, true-ENU yaw and convergence (NaN rows stay NaN)."""
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(poses), axis=1)
    lat, lon, yaw, gamma = (np.full(len(poses), np.nan) for _ in range(4))
    if finite.any():
        lat[finite], lon[finite] = local_frame.to_latlon(poses[finite, 0], poses[finite, 1])
        gamma[finite] = meridian_convergence_rad(local_frame, lat[finite], lon[finite])
        yaw[finite] = yaw_to_enu(poses[finite, 2], gamma[finite])
    return GeoPoses(lat, lon, yaw, gamma, finite)


def _check_lengths(times_s: np.ndarray, poses: np.ndarray, covariances: np.ndarray | None = None) -> None:
    """Raise a ValueError unless times (N,), poses (N, 3) and covariances (N, 3, 3) agree."""
    n = len(times_s)
    if poses.shape != (n, 3):
        raise ValueError(f"poses must be (N, 3) [x_m, y_m, yaw_rad] for {n} timestamps, got {poses.shape}")
    if covariances is not None and covariances.shape != (n, 3, 3):
        raise ValueError(f"covariances must be (N, 3, 3) for {n} timestamps, got {covariances.shape}")


# CSV ---------------------------------------------------------------------------------------------------


def _cell(value: float, spec: str) -> str:
    """One CSV field: the number formatted by ``spec``, empty when it is NaN or infinite."""
    return format(value, spec) if math.isfinite(value) else ""


def _csv_row(t: float, lat: float, lon: float, yaw: float, cov: np.ndarray) -> str:
    """One line of ``fused_wgs84.csv`` (every field but t empty when the pose is NaN)."""
    deg = f".{COORDINATE_DECIMALS}f"
    cells = [_cell(t, ".9f"), _cell(lat, deg), _cell(lon, deg), _cell(yaw, ".9f")]
    cells += [_cell(v, ".9e") if math.isfinite(lat) else "" for v in (cov[0, 0], cov[0, 1], cov[1, 1], cov[2, 2])]
    return ",".join(cells)


def write_wgs84_csv(path: Path, times_s: np.ndarray, poses: np.ndarray, covariances: np.ndarray, local_frame: LocalFrame) -> Path:
    """``fused_wgs84.csv``: one row per frame, written atomically, with the header line

    ``t,lat_deg,lon_deg,yaw_enu_rad,cov_ee_m2,cov_en_m2,cov_nn_m2,cov_yaw_rad2``

    t: seconds (as given); lat_deg, lon_deg: WGS84 degrees; yaw_enu_rad: heading counter-clockwise from true east at
    the point (radians, [-pi, pi)); cov_ee_m2, cov_en_m2, cov_nn_m2: the position covariance in true east/north at
    the point (m^2); cov_yaw_rad2: the yaw variance (rad^2).

    times_s: (N,) seconds; poses: (N, 3) [x_m, y_m, yaw_rad] in ``local_frame``; covariances: (N, 3, 3) of
    (x, y, yaw) in the local frame. A row whose pose has a NaN keeps its t and leaves every other field empty;
    a NaN covariance entry leaves its field empty (one in the position block, turned into ENU, all three position ones).
    """
    times_s, poses, covariances = (np.asarray(a, np.float64) for a in (times_s, poses, covariances))
    _check_lengths(times_s, poses, covariances)
    geo = to_geo_poses(poses, local_frame)
    cov_enu = covariance_to_enu(covariances, np.where(geo.finite, geo.convergence_rad, 0.0))
    rows = [_csv_row(*vals) for vals in zip(times_s, geo.lat_deg, geo.lon_deg, geo.yaw_enu_rad, cov_enu)]
    return atomic_write_text(Path(path), "\n".join([",".join(CSV_COLUMNS), *rows]) + "\n")


# GeoJSON -----------------------------------------------------------------------------------------------


def _json_value(value: object) -> object:
    """A numpy/Python scalar as a JSON-safe value: NaN, infinities and None become null."""
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value.item() if isinstance(value, np.generic) else value


def _position(lon: float, lat: float) -> list[float]:
    """An RFC 7946 position: [longitude, latitude] in degrees, rounded to :data:`COORDINATE_DECIMALS`."""
    return [round(float(lon), COORDINATE_DECIMALS), round(float(lat), COORDINATE_DECIMALS)]


def _track_feature(geo: GeoPoses) -> dict:
    """The trajectory as one LineString Feature through the finite poses (geometry null with fewer than two)."""
    coords = [_position(lon, lat) for lon, lat in zip(geo.lon_deg[geo.finite], geo.lat_deg[geo.finite])]
    geometry = {"type": "LineString", "coordinates": coords} if len(coords) >= 2 else None
    return {"type": "Feature", "geometry": geometry, "properties": {"kind": "trajectory", "frames": len(coords)}}


def _point_feature(i: int, t: float, geo: GeoPoses, extra: dict[str, np.ndarray]) -> dict:
    """Frame ``i`` as a Point Feature (geometry null where its pose is NaN) with its per-frame properties."""
    geometry = {"type": "Point", "coordinates": _position(geo.lon_deg[i], geo.lat_deg[i])} if geo.finite[i] else None
    props = {"kind": "pose", "frame": i, "t": _json_value(t), "yaw_enu_deg": _json_value(math.degrees(geo.yaw_enu_rad[i]))}
    props.update({name: _json_value(values[i]) for name, values in extra.items()})
    return {"type": "Feature", "geometry": geometry, "properties": props}


def _checked_properties(properties: dict[str, np.ndarray] | None, n: int) -> dict[str, np.ndarray]:
    """Given per-frame properties as (N,) arrays (a ValueError for a wrong length or a reserved name)."""
    out = {}
    for name, values in (properties or {}).items():
        values = np.asarray(values)
        if name in _RESERVED_PROPERTIES:
            raise ValueError(f"per-frame property {name!r} clashes with one this module writes ({', '.join(_RESERVED_PROPERTIES)})")
        if values.shape != (n,):
            raise ValueError(f"per-frame property {name!r} must have shape ({n},), got {values.shape}")
        out[name] = values
    return out


def write_geojson(
    path: Path, times_s: np.ndarray, poses: np.ndarray, local_frame: LocalFrame, properties: dict[str, np.ndarray] | None = None
) -> Path:
    """``fused.geojson``: an RFC 7946 FeatureCollection (WGS84, [lon, lat] order), written atomically.

    Features: first the trajectory as one LineString through the finite poses (properties ``kind: "trajectory"``,
    ``frames``), then one Point per frame (properties ``kind: "pose"``, ``frame`` index, ``t`` seconds,
    ``yaw_enu_deg`` counter-clockwise from true east, and each of ``properties``: name -> (N,) values, such as the
    95 % ellipse's semi-axes in metres or inlier flags). NaN poses give null geometry; NaN values give null.

    times_s: (N,) seconds; poses: (N, 3) [x_m, y_m, yaw_rad] in ``local_frame``.
    """
    times_s, poses = np.asarray(times_s, np.float64), np.asarray(poses, np.float64)
    _check_lengths(times_s, poses)
    extra = _checked_properties(properties, len(times_s))
    geo = to_geo_poses(poses, local_frame)
    features = [_track_feature(geo), *(_point_feature(i, t, geo, extra) for i, t in enumerate(times_s))]
    text = json.dumps({"type": "FeatureCollection", "features": features}, allow_nan=False, separators=(",", ":"))
    return atomic_write_text(Path(path), text + "\n")


# Both --------------------------------------------------------------------------------------------------


def ellipse95_properties(covariances: np.ndarray, local_frame: LocalFrame, poses: np.ndarray) -> dict[str, np.ndarray]:
    """(N,) GeoJSON properties of each frame's 95 % position ellipse: ``ellipse95_major_m``, ``ellipse95_minor_m``
    (semi-axes, metres) and ``ellipse95_major_enu_deg`` (the major axis's angle counter-clockwise from true east)."""
    geo = to_geo_poses(poses, local_frame)
    major, minor, angle = ellipse95_axes(covariances)
    angle_enu = np.degrees(wrap_angle_rad(2.0 * (angle - geo.convergence_rad)) / 2.0)  # NaN where the pose is NaN
    return {"ellipse95_major_m": major, "ellipse95_minor_m": minor, "ellipse95_major_enu_deg": angle_enu}


def write_geo_outputs(
    out_dir: Path,
    times_s: np.ndarray,
    poses: np.ndarray,
    covariances: np.ndarray,
    local_frame: LocalFrame,
    properties: dict[str, np.ndarray] | None = None,
) -> list[Path]:
    """``fused_wgs84.csv`` and ``fused.geojson`` in ``out_dir`` (beside ``fused.tum``); returns their paths.

    times_s: (N,) seconds; poses: (N, 3) [x_m, y_m, yaw_rad] and covariances (N, 3, 3) in ``local_frame``;
    properties: extra per-frame GeoJSON properties, name -> (N,) values (e.g. ``{"inlier": flags}``), added to the
    95 % ellipse's semi-axes and orientation.
    """
    out_dir = Path(out_dir)
    covariances = np.asarray(covariances, np.float64)
    props = {**ellipse95_properties(covariances, local_frame, poses), **(properties or {})}
    return [
        write_wgs84_csv(out_dir / WGS84_CSV_NAME, times_s, poses, covariances, local_frame),
        write_geojson(out_dir / GEOJSON_NAME, times_s, poses, local_frame, props),
    ]
