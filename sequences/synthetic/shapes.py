"""Plane geometry of the town frame (x east, y north, metres): polylines, bands, boxes and small vector helpers.

A polyline is a (K, 2) float array; its arc lengths ``s_cum`` (K,) come from
:func:`polyline_cumlength`. Lateral offsets are positive to the left of the
direction of travel. Polygons are (K, 2) arrays of vertices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------- vectors


def unit(v: np.ndarray) -> np.ndarray:
    """(2,) vector scaled to unit length (a zero vector stays near zero)."""
    return v / max(float(np.hypot(v[0], v[1])), 1e-12)


def rot90(v: np.ndarray) -> np.ndarray:
    """(2,) vector rotated a quarter turn counter-clockwise (the left normal of a direction)."""
    return np.array([-v[1], v[0]])


# --------------------------------------------------------------------------- polylines


def polyline_cumlength(p: np.ndarray) -> np.ndarray:
    """(K, 2) polyline -> (K,) cumulative arc length in metres."""
    seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(seg)])


def polyline_sample(p: np.ndarray, s_cum: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 2) and unit tangents (n, 2) at arc lengths ``s`` (n,)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, s_cum[-1])
    i = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, len(p) - 2)
    d = p[i + 1] - p[i]
    ln = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    f = (s - s_cum[i]) / ln
    return p[i] + d * f[:, None], d / ln[:, None]


def polyline_slice(p: np.ndarray, s_cum: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of the polyline between arc lengths s0 < s1, (M, 2)."""
    a, _ = polyline_sample(p, s_cum, np.array([s0]))
    b, _ = polyline_sample(p, s_cum, np.array([s1]))
    inner = p[(s_cum > s0) & (s_cum < s1)]
    return np.concatenate([a, inner, b], axis=0)


def polyline_offset(p: np.ndarray, offset_left_m: float) -> np.ndarray:
    """Offset a polyline to its left by ``offset_left_m`` (negative = right), (K, 2)."""
    d = np.diff(p, axis=0)
    d = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    vn = np.empty_like(p)
    vn[0], vn[-1] = n[0], n[-1]
    if len(p) > 2:
        m = n[:-1] + n[1:]
        m /= np.maximum(np.hypot(m[:, 0], m[:, 1]), 1e-12)[:, None]
        cosh = np.maximum(np.sum(m * n[1:], axis=1), 0.5)
        vn[1:-1] = m / cosh[:, None]
    return p + offset_left_m * vn


def band_polygon(p: np.ndarray, s_cum: np.ndarray, s0: float, s1: float, left_m: float, right_m: float) -> np.ndarray:
    """Polygon (M, 2) of the band between lateral offsets right_m < left_m and arc lengths s0..s1."""
    part = polyline_slice(p, s_cum, s0, s1)
    return np.concatenate([polyline_offset(part, left_m), polyline_offset(part, right_m)[::-1]], axis=0)


def cubic_bezier(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, step_m: float = 0.5) -> np.ndarray:
    """(K, 2) points of the cubic Bezier curve with control points a, b, c, d (2,), about every ``step_m``."""
    approx = float(np.hypot(*(b - a)) + np.hypot(*(c - b)) + np.hypot(*(d - c)))
    u = np.linspace(0.0, 1.0, max(3, int(math.ceil(approx / step_m)) + 1))[:, None]
    return ((1 - u) ** 3) * a + 3 * ((1 - u) ** 2) * u * b + 3 * (1 - u) * u * u * c + (u**3) * d


def path_yaw(path_xy: np.ndarray) -> np.ndarray:
    """(K,) unwrapped tangent yaw (rad) of a polyline (central differences)."""
    d = np.gradient(path_xy, axis=0)
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


# --------------------------------------------------------------------------- polygons and boxes


def frame_rect(centre: np.ndarray, t: np.ndarray, along0: float, along1: float, lat0: float, lat1: float) -> np.ndarray:
    """(4, 2) rectangle [along0, along1] x [lat0, lat1] in the frame at ``centre`` with axes t and rot90(t)."""
    n = rot90(t)
    return np.array([centre + a * t + b * n for a, b in ((along0, lat0), (along1, lat0), (along1, lat1), (along0, lat1))])


def counter_clockwise(poly: np.ndarray) -> np.ndarray:
    """The (K, 2) polygon with its vertices in counter-clockwise order (reversed copy if it was clockwise)."""
    area = 0.5 * float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    return poly if area > 0 else poly[::-1].copy()


@dataclass(frozen=True, eq=False)
class OrientedBox:
    """A box with vertical sides: centre (x, y), yaw of its length axis, z range."""

    centre_xy: tuple[float, float]
    yaw_rad: float
    length_m: float
    width_m: float
    z_min_m: float
    z_max_m: float

    def corners_xy(self) -> np.ndarray:
        """(4, 2) footprint corners, counter-clockwise."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hl, hw = self.length_m / 2.0, self.width_m / 2.0
        local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.asarray(self.centre_xy)
