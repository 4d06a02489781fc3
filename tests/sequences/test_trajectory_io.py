import numpy as np
import pytest

from sequences.errors import DataError
from sequences.geometry import planar_to_matrix
from sequences.trajectory_io import (
    kitti_camera_poses_to_planar,
    planar_to_kitti_camera_poses,
    planar_to_poses,
    poses_to_planar,
    read_kitti_trajectory,
    read_tum_trajectory,
    write_kitti_trajectory,
    write_tum_trajectory,
)


def test_kitti_odometry_00_round_trips(kitti_odometry_00, tmp_path):
    for name in ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"):
        traj = read_kitti_trajectory(kitti_odometry_00 / name, kitti_odometry_00 / "KITTI_00_gt_times.txt")
        assert traj.poses.shape == (4541, 4, 4)
        write_kitti_trajectory(tmp_path / name, traj.poses)
        again = read_kitti_trajectory(tmp_path / name)
        np.testing.assert_allclose(again.poses, traj.poses, rtol=1e-8, atol=1e-9)
        # Through TUM (quaternions) too.
        write_tum_trajectory(tmp_path / "t.tum", traj.poses, traj.timestamps_s)
        tum = read_tum_trajectory(tmp_path / "t.tum")
        np.testing.assert_allclose(tum.timestamps_s, traj.timestamps_s, atol=1e-9)
        np.testing.assert_allclose(tum.poses, traj.poses, atol=2e-6)


def test_kitti_camera_planar_convention(kitti_odometry_00):
    traj = read_kitti_trajectory(kitti_odometry_00 / "KITTI_00_gt.txt")
    planar = kitti_camera_poses_to_planar(traj.poses)
    # The car drives forward along the camera's z at the start: planar x grows, y stays near zero.
    assert planar[10, 0] > 5 and abs(planar[10, 1]) < 1
    # Heading agrees with the direction of travel (finite differences) where the car moves.
    step = np.diff(planar[:, :2], axis=0)
    moving = np.hypot(*step.T) > 0.3
    travel = np.arctan2(step[:, 1], step[:, 0])
    diff = np.angle(np.exp(1j * (travel - planar[:-1, 2])))
    assert np.median(np.abs(diff[moving])) < np.deg2rad(2)
    np.testing.assert_allclose(kitti_camera_poses_to_planar(planar_to_kitti_camera_poses(planar)), planar, atol=1e-12)


def test_planar_round_trip_and_hand_pose():
    xyyaw = np.array([[1.0, 2.0, np.pi / 2], [-3.0, 0.5, -0.3]])
    poses = planar_to_poses(xyyaw)
    np.testing.assert_allclose(poses[0] @ [1, 0, 0, 1], [1.0, 3.0, 0, 1], atol=1e-12)  # forward is north
    np.testing.assert_allclose(poses_to_planar(poses), xyyaw, atol=1e-12)
    np.testing.assert_allclose(planar_to_matrix(xyyaw[1]), poses[1])


def test_tum_file_layout(tmp_path):
    path = write_tum_trajectory(tmp_path / "a.tum", planar_to_poses([[1, 2, np.pi]]), np.array([5.0]))
    values = [float(v) for v in path.read_text().split()]
    np.testing.assert_allclose(values, [5, 1, 2, 0, 0, 0, 1, 0], atol=1e-9)  # yaw pi -> qz 1, qw 0


@pytest.mark.parametrize(
    "content, match",
    [
        ("1 2 3\n", "expected 12 numbers"),
        ("1 2 3 4 5 6 7 8 9 10 11 x\n", "non-numeric"),
        ("", "no poses"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0\n", "NaN"),
    ],
)
def test_bad_kitti_files_name_file_and_line(tmp_path, content, match):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(DataError, match=match) as info:
        read_kitti_trajectory(path)
    assert "bad.txt" in str(info.value)
