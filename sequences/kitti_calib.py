"""KITTI raw calibration: ``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``, ``calib_imu_to_velo.txt``.

The body frame is the OXTS/IMU frame (x forward, y left, z up). The camera frame is the *rectified*
camera ``i`` (OpenCV axes), whose images are the ``image_0i`` folders of a ``_sync`` drive:

    T_cam_body = T_cami_rect0 @ R_rect_00 @ T_cam0_velo @ T_velo_imu

where ``P_rect_0i = K_i [I | t_i]`` gives ``T_cami_rect0`` (a translation along the stereo baseline).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_text
from sequences.geometry import make_transform

CAM_TO_CAM = "calib_cam_to_cam.txt"
VELO_TO_CAM = "calib_velo_to_cam.txt"
IMU_TO_VELO = "calib_imu_to_velo.txt"


def read_calib_file(path: Path) -> dict[str, np.ndarray]:
    """``key: v1 v2 ...`` lines -> {key: float64 array}; non-numeric values (``calib_time``) are skipped."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise DataError(path, f"cannot read calibration file ({e.strerror})") from None
    values: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            values[key.strip()] = np.array([float(t) for t in rest.split()])
        except ValueError:
            continue
    return values


def _require(values: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in values:
        raise DataError(path, f"missing calibration key '{key}' (expected {size} numbers)")
    if values[key].size != size:
        raise DataError(path, f"calibration key '{key}' has {values[key].size} numbers, expected {size}")
    return values[key]


@dataclass(frozen=True)
class KittiCalibration:
    """One rectified camera of a KITTI raw recording day, and the lidar, related to the body (IMU) frame."""

    camera_index: int
    K: np.ndarray  # (3, 3) intrinsics of the rectified image at its native size
    image_size_wh: tuple[int, int]  # native rectified image size (width, height) in pixels
    T_cam_body: np.ndarray  # (4, 4) body (IMU) -> rectified camera
    T_velo_body: np.ndarray  # (4, 4) body (IMU) -> velodyne

    @property
    def T_cam_velo(self) -> np.ndarray:
        return self.T_cam_body @ np.linalg.inv(self.T_velo_body)


def load_kitti_calibration(date_dir: Path, camera_index: int) -> KittiCalibration:
    """Read the three calibration files of a recording day (the folder holding the drives)."""
    date_dir = Path(date_dir)
    c2c_path, v2c_path, i2v_path = date_dir / CAM_TO_CAM, date_dir / VELO_TO_CAM, date_dir / IMU_TO_VELO
    c2c, v2c, i2v = read_calib_file(c2c_path), read_calib_file(v2c_path), read_calib_file(i2v_path)

    P = _require(c2c, f"P_rect_0{camera_index}", 12, c2c_path).reshape(3, 4)
    R_rect = _require(c2c, "R_rect_00", 9, c2c_path).reshape(3, 3)
    size = _require(c2c, f"S_rect_0{camera_index}", 2, c2c_path)
    K = P[:, :3].copy()
    T_cami_rect0 = make_transform(np.eye(3), np.linalg.solve(K, P[:, 3]))
    T_rect0_cam0 = make_transform(R_rect, np.zeros(3))
    T_cam0_velo = make_transform(_require(v2c, "R", 9, v2c_path).reshape(3, 3), _require(v2c, "T", 3, v2c_path))
    T_velo_imu = make_transform(_require(i2v, "R", 9, i2v_path).reshape(3, 3), _require(i2v, "T", 3, i2v_path))
    return KittiCalibration(
        camera_index=camera_index,
        K=K,
        image_size_wh=(int(round(size[0])), int(round(size[1]))),
        T_cam_body=T_cami_rect0 @ T_rect0_cam0 @ T_cam0_velo @ T_velo_imu,
        T_velo_body=T_velo_imu,
    )


def scale_intrinsics(K, from_wh: tuple[int, int], to_wh: tuple[int, int]):
    """Intrinsics of an image resized from ``from_wh`` to ``to_wh`` (fx, cx by the width ratio; fy, cy by the height).

    Pixel centres at integer coordinates: a pixel's centre ``u`` maps to ``(u + 0.5) * s - 0.5``.
    ``K`` is a (..., 3, 3) numpy array or torch tensor; the result is a new one of the same kind.
    """
    sx, sy = to_wh[0] / from_wh[0], to_wh[1] / from_wh[1]
    K2 = K.clone() if hasattr(K, "clone") else np.array(K, dtype=np.float64)
    K2[..., 0, 0] = K[..., 0, 0] * sx
    K2[..., 0, 1] = K[..., 0, 1] * sx
    K2[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K2[..., 1, 1] = K[..., 1, 1] * sy
    K2[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K2


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(values, dtype=np.float64).ravel())


def write_kitti_calibration(
    date_dir: Path,
    K: np.ndarray,
    image_size_wh: tuple[int, int],
    T_cam0_velo: np.ndarray,
    T_velo_imu: np.ndarray,
    baseline_m: float = 0.54,
    colour_offset_m: float = 0.06,
) -> None:
    """Write the three calibration files for a rig of rectified cameras sharing ``K`` (R_rect_00 = I).

    Camera 0 is the reference; camera 2 (colour) sits ``colour_offset_m`` to its left (KITTI: about 6 cm),
    cameras 1 and 3 a stereo ``baseline_m`` to the right of 0 and 2.
    """
    date_dir = Path(date_dir)
    w, h = image_size_wh
    offsets_x = {0: 0.0, 1: -baseline_m, 2: colour_offset_m, 3: colour_offset_m - baseline_m}
    lines = ["calib_time: synthetic", "corner_dist: 0.000000000e+00"]
    for i, tx in offsets_x.items():
        P = np.hstack([K, K @ np.array([[tx], [0.0], [0.0]])])
        lines += [
            f"S_0{i}: {_fmt([w, h])}",
            f"K_0{i}: {_fmt(K)}",
            f"D_0{i}: {_fmt(np.zeros(5))}",
            f"R_0{i}: {_fmt(np.eye(3))}",
            f"T_0{i}: {_fmt([tx, 0.0, 0.0])}",
            f"S_rect_0{i}: {_fmt([w, h])}",
            f"R_rect_0{i}: {_fmt(np.eye(3))}",
            f"P_rect_0{i}: {_fmt(P)}",
        ]
    atomic_write_text(date_dir / CAM_TO_CAM, "\n".join(lines) + "\n")
    for name, T in ((VELO_TO_CAM, T_cam0_velo), (IMU_TO_VELO, T_velo_imu)):
        extra = "\ndelta_f: 0 0\ndelta_c: 0 0" if name == VELO_TO_CAM else ""
        atomic_write_text(date_dir / name, f"calib_time: synthetic\nR: {_fmt(T[:3, :3])}\nT: {_fmt(T[:3, 3])}{extra}\n")
