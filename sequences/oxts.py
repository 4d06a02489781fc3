"""KITTI OXTS records (the GPS/IMU unit's 30 fields per frame) and KITTI timestamp files."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_text

#: The 30 fields of a KITTI OXTS line, in file order (see KITTI's ``dataformat.txt``).
OXTS_FIELDS: tuple[str, ...] = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy",
    "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
OXTS_INDEX: dict[str, int] = {name: i for i, name in enumerate(OXTS_FIELDS)}
_INTEGER_FIELDS = {"navstat", "numsats", "posmode", "velmode", "orimode"}

OXTS_DATAFORMAT = """lat:   latitude of the oxts-unit (deg)
lon:   longitude of the oxts-unit (deg)
alt:   altitude of the oxts-unit (m)
roll:  roll angle (rad),    0 = level, positive = left side up,      range: -pi   .. +pi
pitch: pitch angle (rad),   0 = level, positive = front down,        range: -pi/2 .. +pi/2
yaw:   heading (rad),       0 = east,  positive = counter clockwise, range: -pi   .. +pi
vn:    velocity towards north (m/s)
ve:    velocity towards east (m/s)
vf:    forward velocity, i.e. parallel to earth-surface (m/s)
vl:    leftward velocity, i.e. parallel to earth-surface (m/s)
vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)
ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)
ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)
az:    acceleration in z, i.e. in direction of vehicle top (m/s^2)
af:    forward acceleration (m/s^2)
al:    leftward acceleration (m/s^2)
au:    upward acceleration (m/s^2)
wx:    angular rate around x (rad/s)
wy:    angular rate around y (rad/s)
wz:    angular rate around z (rad/s)
wf:    angular rate around forward axis (rad/s)
wl:    angular rate around leftward axis (rad/s)
wu:    angular rate around upward axis (rad/s)
pos_accuracy:  position accuracy (north/east in m)
vel_accuracy:  velocity accuracy (north/east in m/s)
navstat:       navigation status
numsats:       number of satellites tracked by primary GPS receiver
posmode:       position mode of primary GPS receiver
velmode:       velocity mode of primary GPS receiver
orimode:       orientation mode of primary GPS receiver
"""


def parse_oxts_line(line: str, where: str | Path) -> np.ndarray:
    """One OXTS line -> (30,) float64, in the order of :data:`OXTS_FIELDS`."""
    tokens = line.split()
    if len(tokens) != len(OXTS_FIELDS):
        raise DataError(where, f"expected {len(OXTS_FIELDS)} OXTS fields (lat lon alt ... orimode), found {len(tokens)}")
    values = np.empty(len(OXTS_FIELDS))
    for i, token in enumerate(tokens):
        try:
            values[i] = float(token)
        except ValueError:
            raise DataError(where, f"OXTS field {i} ({OXTS_FIELDS[i]}) is not a number: {token!r}") from None
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:  # "nan" and "inf" parse as floats; a pose or a velocity of them would poison every later step
        raise DataError(where, f"OXTS field {bad[0]} ({OXTS_FIELDS[bad[0]]}) is not finite: {tokens[bad[0]]!r}")
    if not (-90.0 <= values[0] <= 90.0 and -180.0 <= values[1] <= 180.0):
        raise DataError(where, f"OXTS lat/lon out of range: {values[0]}, {values[1]}")
    return values


def read_oxts_file(path: Path) -> np.ndarray:
    """Read one ``oxts/data/XXXXXXXXXX.txt`` file -> (30,) float64."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise DataError(path, f"cannot read OXTS file ({e.strerror})") from None
    return parse_oxts_line(text, path)


def format_oxts_line(values: np.ndarray) -> str:
    """(30,) values -> one OXTS line (integers for the five status fields, as KITTI writes them)."""
    values = np.asarray(values, dtype=np.float64).reshape(len(OXTS_FIELDS))
    parts = []
    for name, v in zip(OXTS_FIELDS, values):
        parts.append(str(int(round(v))) if name in _INTEGER_FIELDS else repr(float(v)))
    return " ".join(parts)


def write_oxts_file(path: Path, values: np.ndarray) -> None:
    atomic_write_text(Path(path), format_oxts_line(values) + "\n")


_TIME_FORMAT = "%Y-%m-%d %H:%M:%S"


def parse_kitti_timestamp(text: str, where: str | Path) -> float:
    """``2011-09-26 13:02:25.964389445`` -> seconds since the UNIX epoch (UTC assumed)."""
    text = text.strip()
    try:
        whole, _, fraction = text.partition(".")
        stamp = _dt.datetime.strptime(whole, _TIME_FORMAT).replace(tzinfo=_dt.UTC)
        return stamp.timestamp() + (float("0." + fraction) if fraction else 0.0)
    except ValueError:
        raise DataError(where, f"expected a timestamp like '2011-09-26 13:02:25.964389445', got {text!r}") from None


def read_kitti_timestamps(path: Path) -> np.ndarray:
    """A KITTI ``timestamps.txt`` -> (N,) float64 seconds since the UNIX epoch."""
    try:
        lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    except OSError as e:
        raise DataError(path, f"cannot read timestamps ({e.strerror})") from None
    return np.array([parse_kitti_timestamp(ln, f"{path}, line {i + 1}") for i, ln in enumerate(lines)])


def format_kitti_timestamp(seconds: float) -> str:
    """Seconds since the UNIX epoch -> ``YYYY-MM-DD HH:MM:SS.fffffffff`` (UTC)."""
    whole = int(np.floor(seconds))
    nanos = int(round((seconds - whole) * 1e9))
    if nanos >= 1_000_000_000:
        whole, nanos = whole + 1, nanos - 1_000_000_000
    stamp = _dt.datetime.fromtimestamp(whole, tz=_dt.UTC)
    return f"{stamp.strftime(_TIME_FORMAT)}.{nanos:09d}"


def write_kitti_timestamps(path: Path, seconds: np.ndarray) -> None:
    atomic_write_text(Path(path), "".join(format_kitti_timestamp(s) + "\n" for s in np.asarray(seconds)))
