"""Measurements as JSON Lines: one object per frame (``frame``, ``t``, ``x``, ``y``, ``yaw``, ``cov`` 3x3, quality).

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


@dataclass(frozen=True)
class MeasurementRecord:
    frame: int
    t_s: float
    pose: np.ndarray  # (3,) x, y, yaw
    cov: np.ndarray  # (3, 3) world frame
    quality: dict = field(default_factory=dict)


def write_measurements(path: Path, records: list[MeasurementRecord], origin_lat_lon: tuple[float, float] | None = None) -> Path:
    lines = []
    if origin_lat_lon is not None:
        lines.append(json.dumps({"local_frame": {"lat": origin_lat_lon[0], "lon": origin_lat_lon[1]}}))
    for r in records:
        obj = {"frame": int(r.frame), "t": float(r.t_s), "x": float(r.pose[0]), "y": float(r.pose[1]),
               "yaw": float(r.pose[2]), "cov": np.asarray(r.cov, dtype=float).tolist(), **r.quality}
        lines.append(json.dumps(obj))
    return atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_measurements(path: Path) -> tuple[list[MeasurementRecord], tuple[float, float] | None]:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise DataError(path, f"cannot read measurements ({e.strerror})") from None
    records, origin = [], None
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path}, line {number}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise DataError(where, f"not JSON ({e.msg})") from None
        if "local_frame" in obj:
            origin = (float(obj["local_frame"]["lat"]), float(obj["local_frame"]["lon"]))
            continue
        missing = [k for k in ("frame", "t", "x", "y", "yaw", "cov") if k not in obj]
        if missing:
            raise DataError(where, f"missing fields {missing}")
        cov = np.asarray(obj["cov"], dtype=float)
        pose = np.array([obj["x"], obj["y"], obj["yaw"]], dtype=float)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)) or not np.all(np.isfinite(pose)) or not np.isfinite(float(obj["t"])):
            raise DataError(where, "expected finite t, x, y, yaw and a 3x3 'cov'")
        if not np.allclose(cov, cov.T, atol=1e-9) or np.linalg.eigvalsh(cov).min() <= 0:
            raise DataError(where, "'cov' is not symmetric positive definite")
        quality = {k: v for k, v in obj.items() if k not in ("frame", "t", "x", "y", "yaw", "cov")}
        records.append(MeasurementRecord(int(obj["frame"]), float(obj["t"]), pose, cov, quality))
    return records, origin
