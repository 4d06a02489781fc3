"""``Frame`` and ``DriveLog``: the typed boundary between the readers and everything downstream."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.geometry import PlanarPose
from sequences.local_frame import LocalFrame


@dataclass(frozen=True)
class Frame:
    """One camera frame of a drive log, with everything known about it.

    Poses are of the body (x forward, y left, z up) in the log's local frame (east, north metres).
    """

    index: int  # 0-based position in the log
    timestamp_s: float  # seconds since the UNIX epoch
    image: np.ndarray  # (H, W, 3) uint8 RGB (a grey camera's image repeated in the three channels)
    K: np.ndarray  # (3, 3) intrinsics of ``image`` as delivered (rescaled with it)
    T_cam_body: np.ndarray  # (4, 4) body -> camera (OpenCV axes)
    camera_height_m: float  # camera centre above the road
    prior: PlanarPose | None  # noisy GPS/compass pose
    ground_truth: PlanarPose | None  # accurate pose, where the log has one
    lidar: np.ndarray | None = None  # (N, 4) float32 x, y, z, reflectance in the lidar frame
    T_lidar_body: np.ndarray | None = None  # (4, 4) body -> lidar

    @property
    def image_size_wh(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])


class DriveLog(ABC):
    """A sequence of frames with a name and a local frame, read lazily: frame ``i`` is loaded on access.

    Per-frame poses and timestamps are small and held as arrays; images and scans are read from disk
    each time a frame is asked for, so a log of any length fits in memory.
    """

    name: str
    local_frame: LocalFrame
    path: Path  # where the log is stored (a drive folder, a bag file or folder): errors name it
    prior_source: str  # where the priors come from, in words (``g2s info``)
    ground_truth_source: str  # where the ground truth comes from, in words
    camera_height_m: float  # camera centre above the road
    T_cam_body: np.ndarray  # (4, 4) body -> camera (OpenCV axes)
    T_lidar_body: np.ndarray | None  # (4, 4) body -> lidar, where the log has a lidar

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def __getitem__(self, index: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @property
    @abstractmethod
    def timestamps_s(self) -> np.ndarray:
        """(N,) float64 seconds since the UNIX epoch."""

    @abstractmethod
    def ground_truth_poses(self) -> np.ndarray | None:
        """(N, 3) [x_m, y_m, yaw_rad] in the local frame, or None when the log has no ground truth."""

    @abstractmethod
    def prior_poses(self) -> np.ndarray | None:
        """(N, 3) [x_m, y_m, yaw_rad] noisy priors in the local frame, or None."""

    @property
    @abstractmethod
    def sensors(self) -> tuple[str, ...]:
        """Names of the sensors this log holds, e.g. ``("image_02", "oxts", "velodyne_points")``."""

    def heights_m(self) -> np.ndarray | None:
        """(N,) the body's height in metres above the first frame's, from the log's own GNSS altitude; None without."""
        return None

    @property
    def has_ground_truth(self) -> bool:
        return self.ground_truth_poses() is not None

    @property
    def has_lidar(self) -> bool:
        return False

    def lidar(self, index: int) -> np.ndarray | None:
        """(N, 4) float32 scan of frame ``index`` in the lidar frame (x, y, z, reflectance), or None."""
        return None

    def describe_camera(self) -> str:
        """The camera in a few words (``g2s info``)."""
        return ""

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.name}: frame {index} out of range (log has {n} frames)")
        return index % n
