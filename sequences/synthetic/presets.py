"""The synthetic rig and the two presets: ``kitti`` (the paper's sizes) and ``cpu`` (small, for this machine).

The rig copies KITTI's geometry: the body is the OXTS/IMU frame 0.93 m above the road; the velodyne sits
0.81 m ahead of it and 0.80 m higher (1.73 m above the road); camera 0 is 0.27 m ahead of the velodyne and
0.08 m lower (1.65 m above the road); the colour camera 2 is 6 cm left of camera 0. Intrinsics are KITTI's
rectified ones (2011_09_26) rescaled from 1242x375 to the preset's image size, as the paper's data loaders do.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sequences.geometry import invert_transform, make_transform
from sequences.kitti_calib import scale_intrinsics

KITTI_NATIVE_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_NATIVE_WH = (1242, 375)

BODY_HEIGHT_M = 0.93  # the IMU above the road
VELO_IN_BODY_M = (0.81, -0.32, 0.80)
CAM0_IN_BODY_M = (1.08, -0.31, 0.72)
COLOUR_OFFSET_M = 0.06  # camera 2 left of camera 0
#: Camera axes (x right, y down, z forward) in body axes (x forward, y left, z up): rows of R_cam_body.
R_CAM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class Rig:
    """Where the sensors are on the synthetic car, and what they deliver."""

    image_size_wh: tuple[int, int]
    lidar_beams: int
    lidar_azimuth_steps: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) rectified intrinsics at ``image_size_wh`` (shared by cameras 0 and 2)."""
        return scale_intrinsics(KITTI_NATIVE_K, KITTI_NATIVE_WH, self.image_size_wh)

    @property
    def T_velo_body(self) -> np.ndarray:
        return make_transform(np.eye(3), -np.asarray(VELO_IN_BODY_M))

    @property
    def T_cam0_velo(self) -> np.ndarray:
        cam0_in_velo = np.asarray(CAM0_IN_BODY_M) - np.asarray(VELO_IN_BODY_M)
        return make_transform(R_CAM_BODY, -R_CAM_BODY @ cam0_in_velo)

    @property
    def T_body_cam2(self) -> np.ndarray:
        """(4, 4) colour camera 2 -> body."""
        T_cam0_body = self.T_cam0_velo @ self.T_velo_body
        T_cam2_cam0 = make_transform(np.eye(3), [COLOUR_OFFSET_M, 0.0, 0.0])
        return invert_transform(T_cam2_cam0 @ T_cam0_body)

    @property
    def T_body_velo(self) -> np.ndarray:
        return invert_transform(self.T_velo_body)

    @property
    def camera_height_m(self) -> float:
        return BODY_HEIGHT_M + CAM0_IN_BODY_M[2]


@dataclass(frozen=True)
class SynthPreset:
    """Everything ``g2s synth`` needs besides the seed and the frame count."""

    name: str
    rig: Rig
    town_size_m: float = 600.0
    ground_texture_mpp: float = 0.05
    orthophoto_mpp: float = 0.2
    frame_rate_hz: float = 10.0
    speed_mps: float = 9.0
    png_compression: int = 3
    extra: dict = field(default_factory=dict)


PRESETS: dict[str, SynthPreset] = {
    "kitti": SynthPreset("kitti", Rig((1024, 256), lidar_beams=64, lidar_azimuth_steps=2048)),
    "cpu": SynthPreset("cpu", Rig((512, 128), lidar_beams=32, lidar_azimuth_steps=1024), ground_texture_mpp=0.08),
}


def get_preset(name: str) -> SynthPreset:
    if name not in PRESETS:
        raise ValueError(f"unknown synth preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]
