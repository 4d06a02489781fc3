"""Factor-graph experiments on a real trajectory: KITTI odometry 00, its real ORB-SLAM (or S-PTAM) estimate as
odometry, registrations simulated from the ground truth with confident outliers.

Teaches: how robust kernels (none, Huber, Cauchy, GNC) and keyframe spacing change the fused trajectory.
Prints one table row per experiment.

    python examples/factor_graph_experiments.py --data ../shared/data/kitti_odometry_00
    python examples/factor_graph_experiments.py --data DIR --frames 800 --outlier-rate 0.3   # quicker, harsher
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fusion.graph import GraphConfig, fuse
from fusion.metrics import trajectory_metrics
from fusion.odometry import read_odometry_file, relative_poses
from fusion.simulate import RegistrationErrorModel, simulate_registrations


def experiment(odometry: np.ndarray, gt: np.ndarray, kernel: str, every: int, model: RegistrationErrorModel, seed: int) -> dict:
    sim = simulate_registrations(gt, model, np.random.default_rng(seed))
    measured = {i: (sim.poses[i], sim.covariances[i]) for i in range(0, len(gt), every)}
    started = time.perf_counter()
    # One solve of independent factors, so that the kernel alone faces the outliers (the default second solve, on the
    # first one's inliers with their shared errors modelled, would mask the difference: docs/method.md).
    result = fuse(relative_poses(odometry), measured, GraphConfig(robust_kernel=kernel, correlated_errors="none"))
    seconds = time.perf_counter() - started
    return {**trajectory_metrics(result.poses, gt, result.covariances), "seconds": seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="folder with KITTI_00_gt.txt and KITTI_00_ORB.txt")
    parser.add_argument("--odometry", default="KITTI_00_ORB.txt")
    parser.add_argument("--frames", type=int, default=None, help="use the first N poses")
    parser.add_argument("--outlier-rate", type=float, default=0.10)
    parser.add_argument("--outlier-max-m", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    gt = read_odometry_file(args.data / "KITTI_00_gt.txt").poses[: args.frames]
    odometry = read_odometry_file(args.data / args.odometry).poses[: args.frames]
    model = RegistrationErrorModel(outlier_rate=args.outlier_rate, outlier_max_m=args.outlier_max_m)
    print(
        f"{len(gt)} poses, {args.odometry} as odometry, {args.outlier_rate:.0%} outliers up to {args.outlier_max_m:g} m, seed {args.seed}"
    )
    print(f"{'kernel':8} {'every':>5} {'ATE m':>7} {'lat<=1m':>8} {'lon<=1m':>8} {'yaw<=1deg':>9} {'NEES':>7} {'time s':>7}")
    for kernel, every in [("none", 1), ("huber", 1), ("cauchy", 1), ("gnc", 1), ("cauchy", 5), ("cauchy", 10), ("cauchy", 25)]:
        m = experiment(odometry, gt, kernel, every, model, args.seed)
        print(
            f"{kernel:8} {every:5d} {m['ate_rmse_m']:7.2f} {100 * m['lateral_within_1m']:7.1f}% {100 * m['longitudinal_within_1m']:7.1f}% "
            f"{100 * m['yaw_within_1deg']:8.1f}% {m['nees_mean']:7.2f} {m['seconds']:7.2f}"
        )


if __name__ == "__main__":
    main()
