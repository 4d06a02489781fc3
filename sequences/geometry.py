"""Planar poses and rigid transforms: the one place for the conventions every module shares.

World: local east-north-up metres (x east, y north). Yaw: radians, counter-clockwise from east.
Body: x forward, y left, z up. Camera: OpenCV (x right, y down, z forward).
A transform named ``T_a_b`` maps coordinates in frame ``b`` to frame ``a``: ``p_a = T_a_b @ p_b``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def wrap_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class PlanarPose:
    """A pose in the ground plane of the local frame: position in metres, heading in radians (CCW from east)."""

    x_m: float
    y_m: float
    yaw_rad: float

    def as_array(self) -> np.ndarray:
        """(3,) float64 [x_m, y_m, yaw_rad]."""
        return np.array([self.x_m, self.y_m, self.yaw_rad], dtype=np.float64)

    @classmethod
    def from_array(cls, xyyaw: np.ndarray) -> PlanarPose:
        x, y, yaw = (float(v) for v in np.asarray(xyyaw, dtype=np.float64).reshape(3))
        return cls(x, y, yaw)

    def as_matrix(self, z_m: float = 0.0) -> np.ndarray:
        """(4, 4) T_world_body of this pose, the body origin at height ``z_m``."""
        return planar_to_matrix(self.as_array(), z_m)


def planar_to_matrix(xyyaw: np.ndarray, z_m: float = 0.0) -> np.ndarray:
    """(3,) [x, y, yaw] -> (4, 4) homogeneous transform (rotation about z only)."""
    x, y, yaw = np.asarray(xyyaw, dtype=np.float64).reshape(3)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [x, y, z_m]
    return T


def matrix_to_planar(T: np.ndarray) -> np.ndarray:
    """(4, 4) transform -> (3,) [x, y, yaw]: the translation's x, y and the heading of the body x axis."""
    T = np.asarray(T, dtype=np.float64)
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    T = np.asarray(T, dtype=np.float64)
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def yaw_to_quaternion_xyzw(yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) yaw -> (N, 4) unit quaternions [qx, qy, qz, qw] of a rotation about z."""
    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quaternion_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions [qx, qy, qz, qw] -> (N, 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions [qx, qy, qz, qw] with qw >= 0."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    out = np.empty((R.shape[0], 4))
    for i, m in enumerate(R):
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
        q = np.array([x, y, z, w])
        out[i] = q if w >= 0 else -q
    return out / np.linalg.norm(out, axis=1, keepdims=True)
