"""Open a drive log by path, whatever its format: a KITTI raw drive folder, or a ROS bag (``sequences.ros_bag``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.kitti_raw import KittiRawLog, KittiRawOptions
from sequences.ros_bag import RosBagLog, RosBagOptions, is_ros_bag


def open_log(
    path: Path,
    image_size_wh: tuple[int, int] | None = None,
    prior: str = "auto",
    prior_seed: int = 0,
    bag: RosBagOptions | None = None,
) -> DriveLog:
    """A ROS bag (``.bag``, ``.mcap``, ``.db3``, a ROS 2 bag folder) as :class:`RosBagLog`, else a KITTI raw drive
    folder as :class:`KittiRawLog`; images resized to ``image_size_wh`` (None: native), priors from ``prior``
    (auto: the log's own GPS/compass where it has them, else simulated from its ground truth with ``prior_seed``)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "drive log not found (expected a KITTI raw drive folder or a ROS bag)")
    if is_ros_bag(path):
        options = replace(bag or RosBagOptions(), image_size_wh=image_size_wh, prior=prior, prior_seed=prior_seed)
        return RosBagLog(path, options)
    if path.is_file():
        raise DataError(path, "not a drive log: expected a KITTI raw drive folder, a .bag or .mcap file, or a ROS 2 bag folder")
    if prior not in ("auto", "file", "gps", "uniform", "none"):
        raise ValueError(f"prior {prior!r}; expected auto | file | gps | uniform | none")
    return KittiRawLog(path, KittiRawOptions(image_size_wh=image_size_wh, prior=prior, prior_seed=prior_seed))  # type: ignore[arg-type]
