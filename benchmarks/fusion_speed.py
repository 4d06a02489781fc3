"""Fusion speed: batch Levenberg-Marquardt and iSAM2 on KITTI odometry 00 (4,541 poses), and KISS-ICP.

    python benchmarks/fusion_speed.py --kitti-00 ../shared/data/kitti_odometry_00 \
        [--lidar ../shared/data/kitti_lidar_sample --calib ../shared/data/kitti_raw_0001/2011_09_26]

Rows: graph construction + LM + all marginals (``fusion.graph.fuse``) with independent factors under Cauchy and
under GNC (GTSAM's schedule step 1.4 and the default 3); the two-solve graph that estimates the registrations'
shared errors and widens their factors under the map's offset state (after a Cauchy or a GNC first solve; the
latter is the default of ``g2s fuse``); the same with a simulated consumer GPS track in the graph (its bias
states: the default of ``g2s refine``); iSAM2 over the whole sequence with its per-update latency (median, 95th
percentile); and KISS-ICP frames per second on the 20 real velodyne scans. Best of ``--repeats`` runs; the last
column is each row's time over the first row's, measured in the same run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from timing import best_of

from fusion.graph import GpsTrack, GraphConfig, fuse, measurement_factor, odometry_factor
from fusion.odometry import kiss_icp_poses, read_odometry_file, relative_poses
from fusion.simulate import RegistrationErrorModel, simulate_registrations
from sequences.priors import GpsNoiseModel, gps_prior


def isam2_latencies(relative: np.ndarray, measured: dict, config: GraphConfig) -> np.ndarray:
    """Seconds of each iSAM2 update (one pose, its odometry factor and its measurement per update)."""
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    pose = np.array(measured[0][0])
    out = []
    for i in range(len(relative) + 1):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if i > 0:
            graph.add(odometry_factor(i - 1, relative[i - 1], config))
            prev = isam.calculateEstimatePose2(X(i - 1))
            c, s = np.cos(prev.theta()), np.sin(prev.theta())
            dx, dy, dyaw = relative[i - 1]
            pose = np.array([prev.x() + c * dx - s * dy, prev.y() + s * dx + c * dy, prev.theta() + dyaw])
        if i in measured:
            graph.add(measurement_factor(i, *measured[i], config))
        values.insert(X(i), gtsam.Pose2(*pose))
        t = time.perf_counter()
        isam.update(graph, values)
        out.append(time.perf_counter() - t)
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti-00", type=Path, required=True)
    parser.add_argument("--lidar", type=Path, default=None, help="kitti_lidar_sample folder (velodyne .bin scans)")
    parser.add_argument("--calib", type=Path, default=None, help="KITTI date folder with the calibration files (the day's, for --lidar)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    gt = read_odometry_file(args.kitti_00 / "KITTI_00_gt.txt").poses
    relative = relative_poses(read_odometry_file(args.kitti_00 / "KITTI_00_ORB.txt").poses)
    sim = simulate_registrations(gt, RegistrationErrorModel(), np.random.default_rng(0))
    measured = {i: (sim.poses[i], sim.covariances[i]) for i in range(len(gt))}
    config = GraphConfig(robust_kernel="cauchy", correlated_errors="none")
    times = (
        np.loadtxt(args.kitti_00 / "KITTI_00_gt_times.txt")
        if (args.kitti_00 / "KITTI_00_gt_times.txt").is_file()
        else 0.1 * np.arange(len(gt))
    )
    gps = GpsTrack.from_priors(gps_prior(gt, times, GpsNoiseModel(), np.random.default_rng(0)), times)
    rows = [
        ("LM + all marginals (cauchy, independent factors)", lambda: fuse(relative, measured, config)),
        (
            "GNC step 1.4 + all marginals (independent factors)",
            lambda: fuse(relative, measured, GraphConfig(correlated_errors="none", gnc_step=1.4)),
        ),
        ("GNC step 3 + all marginals (independent factors)", lambda: fuse(relative, measured, GraphConfig(correlated_errors="none"))),
        ("cauchy, then shared errors + map offset + marginals", lambda: fuse(relative, measured, GraphConfig(robust_kernel="cauchy"))),
        ("GNC, then shared errors + map offset (g2s fuse default)", lambda: fuse(relative, measured, GraphConfig())),
        ("the same + GPS track, bias states (g2s refine default)", lambda: fuse(relative, measured, GraphConfig(), gps=gps)),
    ]
    print(f"{len(gt)} poses, a measurement on every pose (KITTI 00, ORB odometry)")
    print(f"{'what':56} {'seconds':>9} {'x row 1':>8}")
    first = None
    for name, run in rows:
        t = best_of(run, args.repeats)
        first = first or t
        print(f"{name:56} {t:9.3f} {t / first:8.1f}")
    lat = isam2_latencies(relative, measured, config)
    print(f"{'iSAM2, whole sequence':52} {lat.sum():9.3f}")
    print(f"{'iSAM2 per update, median':52} {np.median(lat):9.5f}")
    print(f"{'iSAM2 per update, 95th percentile':52} {np.quantile(lat, 0.95):9.5f}")
    if args.lidar is not None and args.calib is not None:
        from sequences.kitti_calib import load_kitti_calibration
        from sequences.lidar_io import read_velodyne_bin

        scans = [read_velodyne_bin(p) for p in sorted(args.lidar.rglob("*.bin"))]
        calib = load_kitti_calibration(args.calib, 2)
        t = best_of(lambda: kiss_icp_poses(scans, calib.T_velo_body), args.repeats)
        print(f"{f'KISS-ICP, {len(scans)} real scans (frames per second)':52} {len(scans) / t:9.1f}")


if __name__ == "__main__":
    main()
