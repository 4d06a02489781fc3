"""The local metric frame of a log: a transverse Mercator projection centred on it (pyproj).

x is east and y is true north at the origin, in metres, with unit scale at the origin: distances and
headings measured in it are true ones to well below a centimetre over a few kilometres. Every lat/lon
<-> metres conversion in the project goes through :class:`LocalFrame`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS, Transformer

from sequences.errors import DataError
from sequences.files import atomic_write_text


@dataclass(frozen=True)
class LocalFrame:
    """East/north metres around an origin (lat, lon in degrees, WGS84)."""

    origin_lat_deg: float
    origin_lon_deg: float
    _forward: Transformer = field(init=False, repr=False, compare=False)
    _inverse: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 < self.origin_lat_deg < 90.0) or not (-180.0 <= self.origin_lon_deg <= 180.0):
            raise ValueError(
                f"LocalFrame origin must be a latitude in (-90, 90) and a longitude in [-180, 180] degrees, "
                f"got lat={self.origin_lat_deg}, lon={self.origin_lon_deg}"
            )
        crs = self.crs
        object.__setattr__(self, "_forward", Transformer.from_crs("EPSG:4326", crs, always_xy=True))
        object.__setattr__(self, "_inverse", Transformer.from_crs(crs, "EPSG:4326", always_xy=True))

    @property
    def proj4(self) -> str:
        """This frame as a PROJ string (transverse Mercator, scale 1 at the origin, on the WGS84 datum)."""
        return (
            f"+proj=tmerc +lat_0={self.origin_lat_deg!r} +lon_0={self.origin_lon_deg!r} +k=1 +x_0=0 +y_0=0 +datum=WGS84 +units=m +no_defs"
        )

    @property
    def crs(self) -> CRS:
        """The pyproj CRS of this frame (on the WGS84 datum so that datum shifts to other CRSs apply)."""
        return CRS.from_proj4(self.proj4)

    def to_local(self, lat_deg: np.ndarray, lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latitude, longitude (degrees) -> east, north (metres); any matching shapes."""
        east, north = self._forward.transform(np.asarray(lon_deg, np.float64), np.asarray(lat_deg, np.float64))
        return np.asarray(east), np.asarray(north)

    def to_latlon(self, east_m: np.ndarray, north_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """East, north (metres) -> latitude, longitude (degrees)."""
        lon, lat = self._inverse.transform(np.asarray(east_m, np.float64), np.asarray(north_m, np.float64))
        return np.asarray(lat), np.asarray(lon)

    def transformer_to(self, crs: CRS | str | int) -> Transformer:
        """A transformer from this frame's (east, north) to another CRS's (x, y) (always x/east first)."""
        return Transformer.from_crs(self.crs, CRS.from_user_input(crs), always_xy=True)


LOCAL_FRAME_NAME = "local_frame.json"


def write_local_frame(path: Path, frame: LocalFrame) -> Path:
    """``local_frame.json``: the frame's origin and projection, so a trajectory in it can be taken elsewhere."""
    doc = {
        "origin_lat_deg": frame.origin_lat_deg,
        "origin_lon_deg": frame.origin_lon_deg,
        "proj4": frame.proj4,
        "axes": "x east, y north (metres); yaw counter-clockwise from east (radians)",
    }
    return atomic_write_text(Path(path), json.dumps(doc, indent=2) + "\n")


def read_local_frame(path: Path) -> LocalFrame:
    """A ``local_frame.json`` written by :func:`write_local_frame` (a DataError naming the file where it is not one)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        return LocalFrame(float(doc["origin_lat_deg"]), float(doc["origin_lon_deg"]))
    except OSError as e:
        raise DataError(path, f"cannot read the local frame ({e.strerror})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise DataError(path, f"not a local frame file (expected origin_lat_deg, origin_lon_deg: {e})") from None


def local_frame_beside(trajectory: Path) -> LocalFrame | None:
    """The local frame a trajectory file is in, from ``<name>.local_frame.json`` or its folder's ``local_frame.json``."""
    trajectory = Path(trajectory)
    for candidate in (trajectory.with_name(trajectory.stem + ".local_frame.json"), trajectory.parent / LOCAL_FRAME_NAME):
        if candidate.is_file():
            return read_local_frame(candidate)
    return None
