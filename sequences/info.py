"""What a drive log holds, as text and as a trajectory file (the ``g2s info`` command's function)."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Literal

import numpy as np

from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.local_frame import write_local_frame
from sequences.trajectory_io import planar_to_poses, write_tum_trajectory


def describe_log(log: DriveLog) -> str:
    """A few lines: frames, time span, sensors, image size, the local frame's origin, path length."""
    t = log.timestamps_s
    gt = log.ground_truth_poses()
    start = _dt.datetime.fromtimestamp(float(t[0]), tz=_dt.UTC).isoformat()
    lines = [
        f"log            {log.name}  ({log.path})",
        f"frames         {len(log)}",
        f"time span      {t[-1] - t[0]:.3f} s from {start} ({(len(t) - 1) / max(t[-1] - t[0], 1e-9):.2f} Hz)",
        f"sensors        {', '.join(log.sensors)}",
        f"camera         {log.describe_camera()}",
        f"local origin   lat {log.local_frame.origin_lat_deg:.9f} deg, lon {log.local_frame.origin_lon_deg:.9f} deg",
        f"prior          {log.prior_source}",
        f"ground truth   {log.ground_truth_source if gt is not None else 'none'}",
    ]
    if gt is not None and len(gt) > 1:
        length = float(np.sum(np.hypot(*np.diff(gt[:, :2], axis=0).T)))
        lines.append(f"path length    {length:.1f} m (ground truth)")
    return "\n".join(lines)


def write_log_trajectory(log: DriveLog, out: Path, source: Literal["gt", "prior"]) -> Path:
    """Write the log's ground-truth or prior poses in the local frame as a TUM file, with the frame's origin beside
    it (``NAME.local_frame.json``)."""
    poses = log.ground_truth_poses() if source == "gt" else log.prior_poses()
    if poses is None:
        raise DataError(log.path, f"the log has no {source} poses")
    out = Path(out)
    path = write_tum_trajectory(out, planar_to_poses(poses), log.timestamps_s)
    write_local_frame(out.with_name(out.stem + ".local_frame.json"), log.local_frame)
    return path
