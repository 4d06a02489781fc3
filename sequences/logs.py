"""Open a drive log by path, whatever its format: a KITTI raw drive folder, or a ROS bag (``sequences.ros_bag``)."""

from __future__ import annotations

from pathlib import Path

from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.kitti_raw import KittiRawLog, KittiRawOptions


def open_log(path: Path, kitti_options: KittiRawOptions | None = None) -> DriveLog:
    """A KITTI raw ``_sync`` drive folder as :class:`KittiRawLog`."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "drive log not found (expected a KITTI raw drive folder)")
    return KittiRawLog(path, kitti_options)
