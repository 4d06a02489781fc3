"""Fusion on a real trajectory with real odometry: KITTI odometry 00, registrations simulated from its ground truth."""

import json

import gtsam
import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.graph import GraphConfig, _to_body, _to_world, fuse
from fusion.measurement_io import MeasurementRecord, read_measurements, write_measurements
from fusion.odometry import compose_relative, relative_poses
from fusion.pipeline.fuse_files import fuse_files
from fusion.simulate import RegistrationErrorModel, write_simulated_measurements
from sequences.errors import DataError


def test_relative_poses_chain_back():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(size=(20, 3)), axis=0)
    np.testing.assert_allclose(np.unwrap(compose_relative(poses[0], relative_poses(poses))[:, 2]), np.unwrap(poses[:, 2]), atol=1e-9)
    np.testing.assert_allclose(compose_relative(poses[0], relative_poses(poses))[:, :2], poses[:, :2], atol=1e-9)


def test_world_covariance_goes_into_the_body_frame_as_gtsam_expects():
    # A single pose with a prior of world covariance diag(4, 1) at heading 90 deg: GTSAM's marginal, in the
    # body frame, is diag(1, 4); rotated back it is the world covariance again.
    cov_world = np.diag([4.0, 1.0, 0.01])
    graph = gtsam.NonlinearFactorGraph()
    key = gtsam.symbol_shorthand.X(0)
    graph.add(
        gtsam.PriorFactorPose2(key, gtsam.Pose2(1, 2, np.pi / 2), gtsam.noiseModel.Gaussian.Covariance(_to_body(cov_world, np.pi / 2)))
    )
    values = gtsam.Values()
    values.insert(key, gtsam.Pose2(1, 2, np.pi / 2))
    body = gtsam.Marginals(graph, values).marginalCovariance(key)
    np.testing.assert_allclose(np.diag(body), [1.0, 4.0, 0.01], atol=1e-9)
    np.testing.assert_allclose(_to_world(body, np.pi / 2), cov_world, atol=1e-9)


def test_body_frame_covariance_at_a_heading_where_r_and_its_transpose_differ():
    """At 30 deg with a non-diagonal world covariance (R C R^T and R^T C R differ there): poses drawn from the
    factor's body-frame noise, moved into the world as GTSAM's Pose2.retract moves them, scatter with the world
    covariance the measurement stated. The check is independent of ``_to_body``'s formula."""
    yaw = np.radians(30.0)
    cov_world = np.array([[0.04, 0.015, 0.002], [0.015, 0.01, -0.001], [0.002, -0.001, 0.0004]])
    body = _to_body(cov_world, yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    assert not np.allclose(R @ cov_world @ R.T, R.T @ cov_world @ R, atol=1e-3)  # a mix-up would show
    rng = np.random.default_rng(0)
    mean = gtsam.Pose2(5.0, -3.0, yaw)
    xi = rng.multivariate_normal(np.zeros(3), body, size=20000)
    world = np.array([[p.x(), p.y(), p.theta()] for p in (mean.retract(v) for v in xi)])
    np.testing.assert_allclose(np.cov(world.T), cov_world, atol=1.5e-3)
    np.testing.assert_allclose(_to_world(body, yaw), cov_world, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("odometry, seed", [("KITTI_00_ORB.txt", 0), ("KITTI_00_SPTAM.txt", 1), ("KITTI_00_ORB.txt", 7)])
def test_kitti_00_targets(kitti_odometry_00, tmp_path, odometry, seed):
    gt = kitti_odometry_00 / "KITTI_00_gt.txt"
    times = kitti_odometry_00 / "KITTI_00_gt_times.txt"
    meas = write_simulated_measurements(gt, tmp_path / "m.jsonl", RegistrationErrorModel(), seed, times=times)
    out = fuse_files(kitti_odometry_00 / odometry, meas, tmp_path / "out", gt, times=times)
    rows = out.metrics
    fused = rows["fused"]
    assert fused["ate_rmse_m"] <= 0.7 and fused["lateral_within_1m"] >= 0.97 and fused["longitudinal_within_1m"] >= 0.90
    for other in ("odometry", "gps_odometry", "per_frame"):
        assert fused["ate_rmse_m"] < 0.5 * rows[other]["ate_rmse_m"]
        assert fused["longitudinal_within_1m"] > rows[other]["longitudinal_within_1m"] + 0.3
    assert (tmp_path / "out" / "fused.tum").is_file() and np.load(tmp_path / "out" / "covariances.npy").shape == (4541, 3, 3)


@pytest.mark.slow
def test_more_outliers_still_hold_with_the_robust_kernel_and_break_without(kitti_odometry_00, tmp_path):
    gt = kitti_odometry_00 / "KITTI_00_gt.txt"
    meas = write_simulated_measurements(gt, tmp_path / "m.jsonl", RegistrationErrorModel(outlier_rate=0.2), 3)
    odometry = kitti_odometry_00 / "KITTI_00_ORB.txt"
    # One solve of independent factors: the kernel alone stands between the outliers and the trajectory.
    independent = GraphConfig(correlated_errors="none")
    robust = fuse_files(odometry, meas, tmp_path / "a", gt, independent).metrics["fused"]
    plain = fuse_files(odometry, meas, tmp_path / "b", gt, GraphConfig(robust_kernel="none", correlated_errors="none")).metrics["fused"]
    assert robust["ate_rmse_m"] <= 0.7 and robust["ate_rmse_m"] < plain["ate_rmse_m"]
    # The default second solve keeps only the first solve's inliers, so even a plain first solve recovers.
    gated = fuse_files(odometry, meas, tmp_path / "c", gt, GraphConfig(robust_kernel="none")).metrics["fused"]
    assert gated["ate_rmse_m"] < plain["ate_rmse_m"] and gated["ate_rmse_m"] <= 1.1 * robust["ate_rmse_m"]
    # Outliers are uniform within 20 m, so the smallest cannot be told apart; most are rejected, few inliers lost.
    assert robust["outliers_rejected"] > 0.6 * robust["outliers"]
    assert robust["inliers_lost"] < 0.03 * (robust["measurements"] - robust["outliers"])


def test_bad_measurement_files_name_the_line(tmp_path, kitti_odometry_00):
    good = MeasurementRecord(0, 0.0, np.zeros(3), np.eye(3))
    path = write_measurements(tmp_path / "m.jsonl", [good])
    assert read_measurements(path)[0][0].frame == 0
    (tmp_path / "bad.jsonl").write_text('{"frame": 0, "t": 0, "x": 0, "y": 0, "yaw": 0, "cov": [[1,0,0],[0,-1,0],[0,0,1]]}\n')
    with pytest.raises(DataError, match=r"bad\.jsonl, line 1: 'cov' is not symmetric positive definite"):
        read_measurements(tmp_path / "bad.jsonl")
    far = write_measurements(tmp_path / "far.jsonl", [MeasurementRecord(99999, 0.0, np.zeros(3), np.eye(3))])
    result = CliRunner().invoke(
        app, ["fuse", "--odometry", str(kitti_odometry_00 / "KITTI_00_ORB.txt"), "--measurements", str(far), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2 and "not in the odometry's 4541 poses" in result.output
    assert not (tmp_path / "o").exists()


def test_fuse_needs_a_measurement():
    with pytest.raises(ValueError, match="no measurements"):
        fuse(np.zeros((3, 3)), {}, GraphConfig())


def test_isam2_ends_where_batch_levenberg_marquardt_does(kitti_odometry_00):
    from fusion.graph import fuse_incremental
    from fusion.odometry import read_odometry_file
    from fusion.simulate import simulate_registrations

    gt = read_odometry_file(kitti_odometry_00 / "KITTI_00_gt.txt").poses[:800]
    odo = read_odometry_file(kitti_odometry_00 / "KITTI_00_ORB.txt").poses[:800]
    sim = simulate_registrations(gt, RegistrationErrorModel(), np.random.default_rng(4))
    measured = {i: (sim.poses[i], sim.covariances[i]) for i in range(3, 800, 5)}  # every 5th frame, none at first
    cauchy = GraphConfig(robust_kernel="cauchy", correlated_errors="none")  # GNC is batch only; iSAM2 keeps factors independent
    batch = fuse(relative_poses(odo), measured, cauchy)
    incremental = fuse_incremental(relative_poses(odo), measured, cauchy)
    assert np.abs(batch.poses[:, :2] - incremental.poses[:, :2]).max() < 0.05
    np.testing.assert_allclose(incremental.covariances[400], batch.covariances[400], rtol=0.05, atol=1e-6)


@pytest.mark.slow
def test_gnc_holds_against_30_percent_confident_outliers(kitti_odometry_00, tmp_path):
    gt = kitti_odometry_00 / "KITTI_00_gt.txt"
    meas = write_simulated_measurements(gt, tmp_path / "m.jsonl", RegistrationErrorModel(outlier_rate=0.3, outlier_max_m=30.0), 5)
    gnc = fuse_files(kitti_odometry_00 / "KITTI_00_ORB.txt", meas, tmp_path / "g", gt, GraphConfig(robust_kernel="gnc")).metrics["fused"]
    assert gnc["ate_rmse_m"] <= 1.0 and gnc["outliers_rejected"] > 0.7 * gnc["outliers"]
    assert gnc["inliers_lost"] < 0.03 * (gnc["measurements"] - gnc["outliers"])
    from fusion.graph import fuse_incremental

    with pytest.raises(ValueError, match="GNC is a batch method"):
        fuse_incremental(np.zeros((3, 3)), {0: (np.zeros(3), np.eye(3))}, GraphConfig(robust_kernel="gnc"))


@pytest.mark.slow
def test_several_sequences_in_one_call_each_match_their_own_solution(kitti_odometry_00, tmp_path):
    from fusion.odometry import read_odometry_file
    from sequences.trajectory_io import planar_to_kitti_camera_poses, write_kitti_trajectory

    gt = read_odometry_file(kitti_odometry_00 / "KITTI_00_gt.txt").poses
    paths = []
    for k, (a, b) in enumerate([(0, 500), (1000, 1400)]):
        g = tmp_path / f"gt{k}.txt"
        o = tmp_path / f"odo{k}.txt"
        write_kitti_trajectory(g, planar_to_kitti_camera_poses(gt[a:b]))
        write_kitti_trajectory(o, planar_to_kitti_camera_poses(read_odometry_file(kitti_odometry_00 / "KITTI_00_ORB.txt").poses[a:b]))
        paths.append((o, write_simulated_measurements(g, tmp_path / f"m{k}.jsonl", RegistrationErrorModel(), k), g))
    # The default kernel (GNC, whose schedule would couple one graph's sequences, solves each on its own).
    args = ["fuse", "--out", str(tmp_path / "both")]
    for o, m, g in paths:
        args += ["--odometry", str(o), "--measurements", str(m), "--gt", str(g)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "== odo0" in result.output and "== odo1" in result.output
    for k, (o, m, g) in enumerate(paths):
        alone = fuse_files(o, m, tmp_path / f"alone{k}", g).metrics["fused"]
        together = np.load(tmp_path / "both" / f"odo{k}" / "covariances.npy")
        np.testing.assert_allclose(together, np.load(tmp_path / f"alone{k}" / "covariances.npy"), rtol=1e-6, atol=1e-9)
        assert (tmp_path / "both" / f"odo{k}" / "metrics.json").is_file() and alone["ate_rmse_m"] < 1.0
    # --joint: one graph, one map offset state for both (here only its prior constrains it: no GPS in the files).
    result = CliRunner().invoke(app, [*args[:2], str(tmp_path / "joint"), *args[3:], "--joint"])
    assert result.exit_code == 0, result.output
    joint = json.loads((tmp_path / "joint" / "joint.json").read_text())
    assert joint["drives_in_graph"] == 2 and set(joint["inputs"]) == {"odo0", "odo1"}
    for k in range(2):
        fused = json.loads((tmp_path / "joint" / f"odo{k}" / "metrics.json").read_text())["fused"]
        assert [fused["map_offset_east_m"], fused["map_offset_north_m"]] == pytest.approx(joint["map_offset_m"], abs=1e-12)
        assert fused["map_offset_sd_east_m"] == pytest.approx(GraphConfig().map_offset_sigma_m, rel=0.02)
    refused = CliRunner().invoke(app, [*args[:2], str(tmp_path / "j2"), *args[3:], "--joint", "--solver", "isam2", "--robust", "cauchy"])
    assert refused.exit_code != 0 and "--solver lm" in refused.output and not (tmp_path / "j2").exists()
    mismatch = CliRunner().invoke(
        app,
        [
            "fuse",
            "--out",
            str(tmp_path / "x"),
            "--odometry",
            str(paths[0][0]),
            "--odometry",
            str(paths[1][0]),
            "--measurements",
            str(paths[0][1]),
        ],
    )
    assert mismatch.exit_code == 2 and "1 --measurements for 2 --odometry" in mismatch.output


def test_measurements_whose_times_disagree_with_the_odometry_are_refused(kitti_odometry_00, tmp_path):
    gt = kitti_odometry_00 / "KITTI_00_gt.txt"
    times = kitti_odometry_00 / "KITTI_00_gt_times.txt"
    meas = write_simulated_measurements(gt, tmp_path / "m.jsonl", RegistrationErrorModel(), 0)  # 10 Hz, not the real times
    with pytest.raises(DataError, match="disagree with the odometry's timestamps"):
        fuse_files(kitti_odometry_00 / "KITTI_00_ORB.txt", meas, tmp_path / "out", gt, times=times)
    assert not (tmp_path / "out").exists()
    (tmp_path / "nan.jsonl").write_text('{"frame": 0, "t": NaN, "x": 0, "y": 0, "yaw": 0, "cov": [[1,0,0],[0,1,0],[0,0,1]]}\n')
    with pytest.raises(DataError, match="nan.jsonl, line 1: expected finite t"):
        read_measurements(tmp_path / "nan.jsonl")


def test_a_measurement_files_core_covariance_is_read_back_and_is_what_the_robust_factor_takes(tmp_path):
    # A short drive along x; noisy measurements, tight (core) and loose (cov): which one the factor takes decides
    # how far the fused poses follow them.
    n = 30
    truth = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    odo = tmp_path / "odo.tum"
    odo.write_text("".join(f"{0.1 * i:.1f} {x:.3f} 0 0 0 0 0 1\n" for i, x in enumerate(truth[:, 0])))
    tight, loose = np.diag([0.01, 0.01, 1e-4]), np.diag([25.0, 25.0, 1e-2])
    shifted = truth + np.random.default_rng(0).normal(0.0, 0.5, (n, 3)) * np.array([1.0, 1.0, 0.01])
    both = write_measurements(
        tmp_path / "both.jsonl", [MeasurementRecord(i, 0.1 * i, shifted[i], loose, {}, tight) for i in range(0, n, 3)]
    )
    back, _ = read_measurements(both)
    np.testing.assert_allclose(back[0].cov_core, tight) and np.testing.assert_allclose(back[0].cov, loose)
    only_tight = write_measurements(tmp_path / "tight.jsonl", [MeasurementRecord(i, 0.1 * i, shifted[i], tight) for i in range(0, n, 3)])
    only_loose = write_measurements(tmp_path / "loose.jsonl", [MeasurementRecord(i, 0.1 * i, shifted[i], loose) for i in range(0, n, 3)])
    config = GraphConfig(robust_kernel="none")
    core = np.loadtxt(fuse_files(odo, both, tmp_path / "a", config=config).out / "fused.tum")
    calibrated = np.loadtxt(
        fuse_files(odo, both, tmp_path / "b", config=GraphConfig(robust_kernel="none", factor_covariance="calibrated")).out / "fused.tum"
    )
    np.testing.assert_allclose(core, np.loadtxt(fuse_files(odo, only_tight, tmp_path / "c", config=config).out / "fused.tum"), atol=1e-9)
    np.testing.assert_allclose(
        calibrated, np.loadtxt(fuse_files(odo, only_loose, tmp_path / "d", config=config).out / "fused.tum"), atol=1e-9
    )
    assert np.abs(core[:, 1:3] - calibrated[:, 1:3]).max() > 0.1
    with pytest.raises(ValueError, match="factor_covariance"):
        fuse_files(odo, both, tmp_path / "e", config=GraphConfig(factor_covariance="tight"))
    bad = tmp_path / "bad_core.jsonl"
    bad.write_text('{"frame": 0, "t": 0, "x": 0, "y": 0, "yaw": 0, "cov": [[1,0,0],[0,1,0],[0,0,1]], "cov_core": [[1,0],[0,1]]}\n')
    with pytest.raises(DataError, match=r"bad_core\.jsonl, line 1: expected a finite 3x3 'cov_core'"):
        read_measurements(bad)
