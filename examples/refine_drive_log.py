"""The Python API of the whole pipeline on one drive log: priors -> satellite tiles -> registrations ->
calibrated measurements -> factor graph -> refined trajectory, with the comparison table.

    python examples/refine_drive_log.py --log TOWN/raw/2030_06_01/2030_06_01_drive_0001_sync \\
        --map TOWN/map/orthophoto.tif --out refined/ [--every 2] [--odometry oxts]

Without --log it makes a small synthetic town first (``g2s synth`` in Python).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fusion.pipeline.refine import RefineConfig, refine
from sequences.synthetic.synth import synthesize


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, help="a KITTI raw drive folder; default: a new synthetic town's drive")
    parser.add_argument("--map", type=Path, help="GeoTIFF orthophoto or satmap/ folder (with --log)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: the shipped weights")
    parser.add_argument("--odometry", default="kiss-icp", help="kiss-icp, oxts, or a trajectory file")
    parser.add_argument("--every", type=int, default=1, help="register every k-th frame")
    parser.add_argument("--frames", type=int, default=40, help="frames of the synthetic drive (without --log)")
    parser.add_argument("--seed", type=int, default=4243)
    args = parser.parse_args()

    log, map_path = args.log, args.map
    if log is None:
        town = synthesize(args.out / "town", seed=args.seed, frames=args.frames, drives=1)
        log, map_path = town.drives[0], town.orthophoto
    config = RefineConfig(odometry=args.odometry, keyframe_every=args.every)
    result = refine(log, map_path, args.out / "refined", args.checkpoint, config)

    accepted = sum(m.inlier for m in result.measurements)
    print(f"{len(result.poses)} poses refined; {accepted} of {len(result.measurements)} registrations accepted as factors")
    if result.table:
        print(result.table)
    last = result.poses[-1]
    sigma = result.covariances[-1].diagonal() ** 0.5
    print(f"last pose: x {last[0]:.2f} m, y {last[1]:.2f} m, yaw {last[2]:.3f} rad (1-sigma {sigma[0]:.2f} m, {sigma[1]:.2f} m)")
    print(f"outputs in {result.out}")


if __name__ == "__main__":
    main()
