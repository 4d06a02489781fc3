import numpy as np
import pytest

from fusion.odometry import kiss_icp_odometry, kiss_icp_poses, oxts_dead_reckoning, relative_poses
from sequences.errors import DataError
from sequences.kitti_calib import load_kitti_calibration
from sequences.kitti_raw import KittiRawLog
from sequences.lidar_io import read_velodyne_bin


def test_oxts_dead_reckoning_follows_drive_0001(kitti_raw_0001):
    log = KittiRawLog(kitti_raw_0001)
    odo = oxts_dead_reckoning(log)
    gt = log.ground_truth_poses()
    # Compare motion relative to the first pose: the path is 107 m long.
    rel_odo, rel_gt = relative_poses(odo.poses), relative_poses(gt)
    assert abs(rel_odo[:, 0].sum() - rel_gt[:, 0].sum()) < 0.01 * rel_gt[:, 0].sum()
    assert abs(odo.poses[-1, 2] - (gt[-1, 2] - gt[0, 2])) < np.deg2rad(0.5)


def test_kiss_icp_on_the_real_scans(kitti_lidar_sample, kitti_raw_0001):
    calib = load_kitti_calibration(kitti_raw_0001.parent, 2)  # the day's calibration applies to the sample
    scans = [read_velodyne_bin(p) for p in sorted((kitti_lidar_sample / "velodyne_points" / "data").glob("*.bin"))]
    poses = kiss_icp_poses(scans, calib.T_velo_body)
    assert poses.shape == (20, 3)
    steps = relative_poses(poses)
    # Slow city traffic at 10 Hz: smooth, forward, nearly straight.
    assert np.all(np.abs(steps[:, 0]) < 2.0) and np.all(np.abs(steps[:, 1]) < 0.3)
    assert np.all(np.abs(np.rad2deg(steps[:, 2])) < 3.0)


def test_kiss_icp_on_a_log_without_lidar_says_so(kitti_raw_0001):
    with pytest.raises(DataError, match="needs lidar scans"):
        kiss_icp_odometry(KittiRawLog(kitti_raw_0001))


@pytest.fixture(scope="module")
def synthetic_drive(tiny_town):
    return KittiRawLog(tiny_town.drives[0])


@pytest.mark.slow
def test_kiss_icp_tracks_a_synthetic_drive_with_the_ground_dropped(synthetic_drive):
    # On this town's perfectly flat road the raw scans hold KISS-ICP near zero motion (the rings of ground
    # returns look alike from every pose); without the ground band it tracks the drive.
    gt = relative_poses(synthetic_drive.ground_truth_poses())[5:, 0].sum()
    dropped = relative_poses(kiss_icp_odometry(synthetic_drive, ground_band_m=0.2).poses)[5:, 0].sum()
    assert abs(dropped / gt - 1) < 0.05


def test_an_empty_scan_in_the_middle_keeps_kiss_icp_going(kitti_lidar_sample, kitti_raw_0001):
    """Rule: an empty (or all-ground) scan registers nothing; KISS-ICP carries its motion model over it."""
    calib = load_kitti_calibration(kitti_raw_0001.parent, 2)
    scans = [read_velodyne_bin(p) for p in sorted(kitti_lidar_sample.rglob("*.bin"))][:6]
    scans.insert(3, np.zeros((0, 4), np.float32))
    poses = kiss_icp_poses(scans, calib.T_velo_body)
    assert poses.shape == (7, 3) and np.all(np.isfinite(poses))
    assert poses[-1, 0] > poses[2, 0]  # still moving forward after the gap
