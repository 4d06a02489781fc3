"""Measurements as JSON Lines: one object per frame (``frame``, ``t``, ``x``, ``y``, ``yaw``, ``cov`` 3x3, quality).

``cov`` is the measurement's calibrated covariance. An optional ``cov_core`` (3x3) is the covariance of a right
registration alone (``fusion.measurement.PoseMeasurement.core_cov``); where a line has it, the pose factor takes
it under the robust kernel (``fusion.graph.GraphConfig.factor_covariance``).

A first line ``{"local_frame": {"lat": .., "lon": ..}}`` may give the local frame's origin for logs with
geography. Frames without a line get no factor.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_text

FACTOR_COVARIANCES = ("core", "calibrated")


def factor_covariance(cov: np.ndarray, core_cov: np.ndarray | None, which: str) -> np.ndarray:
    """A measurement's pose-factor covariance: ``core`` (the right registrations' scatter, under the graph's robust
    kernel: the mixture of right and wrong registrations as the robust kernel models it) where known, else the
    calibrated ``cov``; ``calibrated`` always ``cov``."""
    if which not in FACTOR_COVARIANCES:
        raise ValueError(f"factor covariance must be one of {FACTOR_COVARIANCES}, got {which!r}")
    return core_cov if which == "core" and core_cov is not None else cov


@dataclass(frozen=True)
class MeasurementRecord:
    frame: int
    t_s: float
    pose: np.ndarray  # (3,) x, y, yaw
    cov: np.ndarray  # (3, 3) world frame, calibrated
    quality: dict = field(default_factory=dict)
    cov_core: np.ndarray | None = None  # (3, 3) world frame: a right registration's scatter alone


def write_measurements(path: Path, records: list[MeasurementRecord], origin_lat_lon: tuple[float, float] | None = None) -> Path:
    lines = []
    if origin_lat_lon is not None:
        lines.append(json.dumps({"local_frame": {"lat": origin_lat_lon[0], "lon": origin_lat_lon[1]}}))
    for r in records:
        obj = {
            "frame": int(r.frame),
            "t": float(r.t_s),
            "x": float(r.pose[0]),
            "y": float(r.pose[1]),
            "yaw": float(r.pose[2]),
            "cov": np.asarray(r.cov, dtype=float).tolist(),
            **r.quality,
        }
        if r.cov_core is not None:
            obj["cov_core"] = np.asarray(r.cov_core, dtype=float).tolist()
        lines.append(json.dumps(obj))
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_measurements(path: Path) -> tuple[list[MeasurementRecord], tuple[float, float] | None]:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise DataError(path, f"cannot read measurements ({e.strerror})") from None
    records, origin, seen = [], None, {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path}, line {number}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise DataError(where, f"not JSON ({e.msg})") from None
        if not isinstance(obj, dict):
            raise DataError(where, "expected a JSON object per line")
        if "local_frame" in obj:
            origin = _origin(obj["local_frame"], where)
            continue
        missing = [k for k in ("frame", "t", "x", "y", "yaw", "cov") if k not in obj]
        if missing:
            raise DataError(where, f"missing fields {missing}")
        frame = obj["frame"]
        if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
            raise DataError(where, f"'frame' must be a non-negative integer (the pose's 0-based index), got {frame!r}")
        if frame in seen:
            raise DataError(where, f"frame {frame} appears twice (first on line {seen[frame]}); one measurement per frame")
        seen[frame] = number
        try:
            pose = np.array([obj["x"], obj["y"], obj["yaw"]], dtype=float)
            t = float(obj["t"])
        except (TypeError, ValueError):
            raise DataError(where, "expected numbers for t, x, y, yaw") from None
        if not np.all(np.isfinite(pose)) or not np.isfinite(t):
            raise DataError(where, "expected finite t, x, y, yaw")
        cov = _covariance(obj, "cov", where)
        cov_core = _covariance(obj, "cov_core", where) if "cov_core" in obj else None
        quality = {k: v for k, v in obj.items() if k not in ("frame", "t", "x", "y", "yaw", "cov", "cov_core")}
        records.append(MeasurementRecord(frame, t, pose, cov, quality, cov_core))
    return records, origin


def _origin(value: object, where: str) -> tuple[float, float]:
    """The local frame's origin (lat, lon degrees) of a ``{"local_frame": {"lat": .., "lon": ..}}`` line."""
    try:
        lat, lon = float(value["lat"]), float(value["lon"])  # type: ignore[index]
    except (TypeError, KeyError, ValueError):
        raise DataError(where, 'expected {"local_frame": {"lat": degrees, "lon": degrees}}') from None
    if not (-90 < lat < 90 and -180 <= lon <= 180):
        raise DataError(where, f"local frame origin out of range: lat {lat}, lon {lon}")
    return lat, lon


def _covariance(obj: dict, name: str, where: str) -> np.ndarray:
    """The 3x3 symmetric positive-definite matrix ``obj[name]``, or a DataError naming the line and the field."""
    try:
        cov = np.asarray(obj[name], dtype=float)
    except (TypeError, ValueError):
        raise DataError(where, f"'{name}' is not a 3x3 list of numbers") from None
    if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
        raise DataError(where, f"expected a finite 3x3 '{name}'")
    if not np.allclose(cov, cov.T, atol=1e-9) or np.linalg.eigvalsh(cov).min() <= 0:
        raise DataError(where, f"'{name}' is not symmetric positive definite")
    return cov
