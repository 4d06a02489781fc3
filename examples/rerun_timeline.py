"""Logging a drive log's registrations to rerun, frame by frame on one timeline.

Teaches: the Localizer's Python API on single frames, and rerun's timeline, images, overlays and points.
For the whole pipeline's recording (trajectories, covariances, map view, error plots, blueprint) use
``g2s refine --rrd`` or ``fusion.viz.RerunRecorder``.

    python examples/rerun_timeline.py --log DRIVE --map ORTHOPHOTO.tif --rrd out.rrd [--frames 20]
    rerun out.rrd     # or: g2s view out.rrd
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import rerun as rr

from fusion.viz import heat, similarity_overlay
from localizer.checkpoint import default_checkpoint
from localizer.registration import Localizer
from sequences.kitti_raw import KittiRawLog, KittiRawOptions
from sequences.satellite_map import GeoTiffMap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, required=True)
    parser.add_argument("--map", type=Path, required=True, help="GeoTIFF orthophoto")
    parser.add_argument("--rrd", type=Path, required=True)
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()

    localizer = Localizer.from_checkpoint(default_checkpoint(args.checkpoint))
    g = localizer.config.geometry
    log = KittiRawLog(args.log, KittiRawOptions(image_size_wh=tuple(g.ground_size_wh)))
    satellite = GeoTiffMap(args.map, log.local_frame)

    rec = rr.RecordingStream("g2s_rerun_timeline")
    rec.save(args.rrd)
    for i in range(min(args.frames, len(log))):
        frame = log[i]
        p = frame.prior
        tile = satellite.cut_tile((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp)
        reg = localizer.register(frame, tile, keep_views=True)
        rec.set_time("frame", sequence=i)  # one timeline: the frame index
        rec.log("camera/image", rr.Image(frame.image))
        rec.log("camera/confidence", rr.Image(heat(reg.views.confidence, 0.0, 1.0)))
        rec.log("satellite/tile", rr.Image(tile.image))
        rec.log("satellite/similarity", rr.Image(similarity_overlay(reg, g.satellite_px, g.satellite_mpp)))
        points = {"prior": p, "estimate": reg.pose, "ground truth": frame.ground_truth}
        names = [k for k, v in points.items() if v is not None]
        cols, rows = tile.grid.en_to_pixel(np.array([points[k].x_m for k in names]), np.array([points[k].y_m for k in names]))
        rec.log(
            "satellite/positions",
            rr.Points2D(
                np.column_stack([cols, rows]), labels=names, radii=3.0, colors=[(255, 165, 0), (0, 120, 255), (40, 200, 40)][: len(names)]
            ),
        )
        rec.log("similarity/peak", rr.Scalars([float(reg.similarity.max())]))
    rec.flush()
    print(f"logged {min(args.frames, len(log))} frames to {args.rrd}")


if __name__ == "__main__":
    main()
