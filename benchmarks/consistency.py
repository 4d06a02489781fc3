"""Correlated registration errors: each way of handling them (``GraphConfig.correlated_errors``) side by side.

On KITTI odometry 00 (real visual odometry, registrations simulated with errors that persist from frame to frame)
and on refine run folders (the registrations of the shipped weights on a synthetic town, with the town's ground
truth): accuracy (ATE, lateral / longitudinal within 1 m, yaw within 1 deg) and consistency (mean NEES, 3 when
honest; the share of frames whose 95 % position ellipse holds the truth, 95 % when honest), with the persistence
each drive's data gave.

    python benchmarks/consistency.py --kitti-00 ../shared/data/kitti_odometry_00 --seed 5 \\
        --run g2s-demo/refined=g2s-demo/gt.tum

A run folder is what ``g2s refine`` writes (``measurements.jsonl``, ``odometry.tum``); its ground truth is a TUM
file (``g2s info LOG --trajectory GT.tum --source gt``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from fusion.graph import CORRELATED_ERRORS, GraphConfig, fuse
from fusion.measurement_io import read_measurements
from fusion.metrics import trajectory_metrics
from fusion.odometry import read_odometry_file, relative_poses
from fusion.simulate import RegistrationErrorModel, simulate_registrations


def kitti_cases(root: Path, seed: int, model: RegistrationErrorModel) -> list[tuple[str, np.ndarray, dict, np.ndarray]]:
    times = root / "KITTI_00_gt_times.txt"
    gt = read_odometry_file(root / "KITTI_00_gt.txt", timestamps=times if times.is_file() else None).poses
    sim = simulate_registrations(gt, model, np.random.default_rng(seed))
    measured = {i: (sim.poses[i], sim.covariances[i]) for i in range(len(gt))}
    cases = []
    for name in ("SPTAM", "ORB"):
        odometry = root / f"KITTI_00_{name}.txt"
        if odometry.is_file():
            cases.append((f"KITTI 00, {name}", relative_poses(read_odometry_file(odometry).poses), measured, gt))
    return cases


def run_case(run: Path, gt_path: Path) -> tuple[str, np.ndarray, dict, np.ndarray]:
    records, _ = read_measurements(run / "measurements.jsonl")
    # As refine fuses them: the inliers of its quality rule, each with a right registration's covariance.
    measured = {r.frame: (r.pose, r.cov_core if r.cov_core is not None else r.cov) for r in records if r.quality.get("inlier", True)}
    return run.name, relative_poses(read_odometry_file(run / "odometry.tum").poses), measured, read_odometry_file(gt_path).poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti-00", type=Path, help="the KITTI odometry 00 folder (ground truth, S-PTAM and ORB odometry)")
    parser.add_argument("--seed", type=int, default=5, help="seed of the simulated registrations")
    parser.add_argument("--sigmas", type=float, nargs=3, default=(4.0, 0.8, 0.4), metavar=("ALONG_M", "ACROSS_M", "YAW_DEG"))
    parser.add_argument("--correlations", type=float, nargs=3, default=(0.97, 0.9, 0.95), metavar=("ALONG", "ACROSS", "YAW"))
    parser.add_argument("--outlier-rate", type=float, default=0.1)
    parser.add_argument("--outlier-max-m", type=float, default=25.0)
    parser.add_argument("--run", action="append", default=[], metavar="RUN=GT.tum", help="a refine run folder and its ground truth")
    parser.add_argument("--modes", nargs="+", default=list(CORRELATED_ERRORS), choices=CORRELATED_ERRORS)
    parser.add_argument("--odometry-sigma-scale", type=float, default=1.0, help="the odometry noise model's sigmas times this")
    args = parser.parse_args()

    cases = []
    if args.kitti_00 is not None:
        model = RegistrationErrorModel(
            longitudinal_sigma_m=args.sigmas[0],
            lateral_sigma_m=args.sigmas[1],
            yaw_sigma_deg=args.sigmas[2],
            longitudinal_correlation=args.correlations[0],
            lateral_correlation=args.correlations[1],
            yaw_correlation=args.correlations[2],
            outlier_rate=args.outlier_rate,
            outlier_max_m=args.outlier_max_m,
        )
        cases += kitti_cases(args.kitti_00, args.seed, model)
    for spec in args.run:
        run, _, gt = spec.partition("=")
        cases.append(run_case(Path(run), Path(gt)))
    if not cases:
        parser.error("give --kitti-00 and/or --run")

    print(
        f"{'drive':22} {'handling':12} {'ATE m':>6} {'lat 1m':>7} {'lon 1m':>7} {'yaw 1d':>7} {'NEES':>7} {'in 95%':>7} {'s':>6}   persistence (rho along/across/yaw)"
    )
    for name, relative, measured, gt in cases:
        for mode in args.modes:
            started = time.perf_counter()
            config = GraphConfig(correlated_errors=mode)
            config = GraphConfig(correlated_errors=mode, odometry_noise=config.odometry_noise.scaled(args.odometry_sigma_scale))
            result = fuse(relative, measured, config)
            seconds = time.perf_counter() - started
            m = trajectory_metrics(result.poses, gt, result.covariances)
            c = result.correlation
            rho = "-" if c is None else " / ".join(f"{r:.3f}" for r in c.rho)
            print(
                f"{name:22} {mode:12} {m['ate_rmse_m']:6.2f} {100 * m['lateral_within_1m']:7.1f} {100 * m['longitudinal_within_1m']:7.1f} "
                f"{100 * m['yaw_within_1deg']:7.1f} {m['nees_mean']:7.2f} {100 * m['ellipse95_coverage']:7.1f} {seconds:6.1f}   {rho}"
            )


if __name__ == "__main__":
    main()
