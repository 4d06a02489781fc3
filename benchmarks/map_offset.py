"""How well drives through one map tell its georeference error: the joint graph's map offset against the truth.

    python benchmarks/map_offset.py --kitti-00 ../shared/data/kitti_odometry_00 [--seeds 6] [--frames 300]

KITTI 00's ground truth is cut into drives of ``--frames`` poses (10 Hz); each drive gets registrations simulated
against a map whose georeference is off by (1.0, -0.7) m (``fusion.simulate``, the offset added), its own
consumer GPS track (``sequences.priors.GpsNoiseModel``: a bias of 2.5 m wandering over 60 s, 0.6 m white) and its
ORB-SLAM odometry. 1, 2, 4 and 8 drives are fused in one graph (``fusion.graph.fuse_joint``, the map offset's
prior sigma 2 m). Per row: the RMS error of the estimated offset over ``--seeds`` seeds, the mean stated standard
deviation, and the share of seeds whose error lies inside the stated 95 % ellipse. The GPS is the only absolute
reference in the graph, so the offset is known to about its bias over the number of independent bias samples the
drives hold (one per ~2 tau of driving), whatever the registrations' quality.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fusion.graph import GpsTrack, GraphConfig, fuse_joint
from fusion.odometry import read_odometry_file, relative_poses
from fusion.simulate import RegistrationErrorModel, simulate_registrations
from sequences.priors import GpsNoiseModel, gps_prior

MAP_OFFSET_M = np.array([1.0, -0.7])
CHI2_2DOF_95 = 5.991


def drive(gt: np.ndarray, odometry: np.ndarray, start: int, frames: int, rng: np.random.Generator) -> tuple:
    """One simulated drive through the offset map: (relative odometry, registrations, [], GPS track)."""
    truth = gt[start : start + frames]
    sim = simulate_registrations(truth, RegistrationErrorModel(), rng)
    measured = {i: (sim.poses[i] + np.array([*MAP_OFFSET_M, 0.0]), sim.covariances[i]) for i in range(frames)}
    times = 0.1 * np.arange(frames)
    track = GpsTrack.from_priors(gps_prior(truth, times, GpsNoiseModel(), rng), times)
    return relative_poses(odometry[start : start + frames]), measured, [], track


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti-00", type=Path, required=True)
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--frames", type=int, default=300, help="poses per drive (10 Hz)")
    args = parser.parse_args()
    gt = read_odometry_file(args.kitti_00 / "KITTI_00_gt.txt").poses
    odometry = read_odometry_file(args.kitti_00 / "KITTI_00_ORB.txt").poses
    config = GraphConfig(map_offset_sigma_m=2.0)
    print(f"map off by {MAP_OFFSET_M.tolist()} m; drives of {args.frames} frames ({args.frames / 10:.0f} s); {args.seeds} seeds")
    print(f"{'drives':>6} {'minutes':>8} {'rms error m':>12} {'stated sd m':>12} {'in 95 %':>8} {'s / solve':>10}")
    for count in (1, 2, 4, 8):
        errors, sds, inside, seconds = [], [], [], []
        for seed in range(args.seeds):
            rng = np.random.default_rng(1000 + seed)
            starts = rng.choice(np.arange(0, len(gt) - args.frames, args.frames), count, replace=False)
            drives = [drive(gt, odometry, int(s), args.frames, rng) for s in starts]
            t = time.perf_counter()
            estimate = fuse_joint(drives, config)[0].map_offset
            seconds.append(time.perf_counter() - t)
            e = estimate.offset_m - MAP_OFFSET_M
            errors.append(e)
            sds.append(np.sqrt(np.trace(estimate.covariance_m2) / 2))
            inside.append(float(e @ np.linalg.solve(estimate.covariance_m2, e)) <= CHI2_2DOF_95)
        rms = float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1)) / 2))  # per axis
        minutes = count * args.frames / 600
        print(f"{count:6d} {minutes:8.1f} {rms:12.2f} {np.mean(sds):12.2f} {100 * np.mean(inside):7.0f}% {np.mean(seconds):10.1f}")


if __name__ == "__main__":
    main()
