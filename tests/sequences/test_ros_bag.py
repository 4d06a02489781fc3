"""ROS bags: written by the tests with rosbags' writers (``sequences.ros_bag_writer``), read back by ``RosBagLog``."""

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from sequences.errors import DataError
from sequences.geometry import make_transform
from sequences.kitti_raw import KittiRawLog
from sequences.logs import open_log
from sequences.ros_bag import RosBagLog, RosBagOptions, TransformTree, yaw_from_quaternion_xyzw
from sequences.ros_bag_writer import MessageFactory, write_drive_bag


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_yaw_of_quaternions_by_hand():
    assert yaw_from_quaternion_xyzw(np.array([0.0, 0.0, 0.0, 1.0])) == pytest.approx(0.0)
    # 90 deg about z: (0, 0, sin 45, cos 45); counter-clockwise from east is north.
    assert yaw_from_quaternion_xyzw(np.array([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)])) == pytest.approx(math.pi / 2)
    assert yaw_from_quaternion_xyzw(np.array([0.0, 0.0, 1.0, 0.0])) == pytest.approx(math.pi)


def test_transform_tree_composes_chains_both_ways():
    T_a_b = make_transform(_rot_z(math.pi / 2), np.array([1.0, 0.0, 0.0]))
    T_b_c = make_transform(np.eye(3), np.array([0.0, 2.0, 0.5]))
    tree = TransformTree({("a", "b"): T_a_b, ("b", "c"): T_b_c})
    T_a_c = tree.lookup("a", "c")
    # c's origin is 2 m along b's y, which is a's -x after the quarter turn, then shifted 1 m along a's x.
    np.testing.assert_allclose(T_a_c[:3, 3], [1.0 - 2.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(tree.lookup("c", "a") @ T_a_c, np.eye(4), atol=1e-12)
    assert tree.lookup("a", "nowhere") is None


@pytest.fixture(scope="module")
def town_log(tiny_town) -> KittiRawLog:
    return KittiRawLog(tiny_town.drives[0])


@pytest.mark.parametrize(
    "name, storage, compressed",
    [
        ("drive.mcap", "mcap", False),
        pytest.param("ros2_sqlite", "sqlite3", True, marks=pytest.mark.slow),
        pytest.param("drive.bag", "mcap", False, marks=pytest.mark.slow),
    ],
)
def test_bag_reads_back_the_drive_it_was_written_from(town_log, tmp_path, name, storage, compressed):
    path = write_drive_bag(town_log, tmp_path / name, storage=storage, compressed=compressed, frames=6)
    bag = open_log(path)
    assert isinstance(bag, RosBagLog) and len(bag) == 6
    assert bag.has_lidar and bag.has_ground_truth and bag.prior_source.startswith("file")
    assert bag.local_frame.origin_lat_deg == pytest.approx(town_log.local_frame.origin_lat_deg, abs=1e-12)
    np.testing.assert_allclose(bag.timestamps_s, town_log.timestamps_s[:6], atol=1e-6)
    np.testing.assert_allclose(bag.prior_poses(), town_log.prior_poses()[:6], atol=1e-6)
    np.testing.assert_allclose(bag.ground_truth_poses(), town_log.ground_truth_poses()[:6], atol=1e-6)
    for i in (0, 5):
        a, b = bag[i], town_log[i]
        np.testing.assert_array_equal(a.image, b.image)  # rgb8 and PNG are lossless
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.T_cam_body, b.T_cam_body, atol=1e-12)
        np.testing.assert_allclose(a.T_lidar_body, b.T_lidar_body, atol=1e-12)
        assert a.camera_height_m == pytest.approx(b.camera_height_m)
        np.testing.assert_array_equal(a.lidar, b.lidar)


def test_real_kitti_drive_through_a_bag(kitti_raw_0001, tmp_path):
    """The real drive 0001 (grey camera, GPS-model prior), five frames through an MCAP file: the same frames."""
    kitti = KittiRawLog(kitti_raw_0001)
    bag = RosBagLog(write_drive_bag(kitti, tmp_path / "0001.mcap", frames=5))
    assert bag.describe_camera().endswith("1242x375 px, fx 721.54 px")
    np.testing.assert_array_equal(bag[4].image, kitti[4].image)
    np.testing.assert_allclose(bag.prior_poses(), kitti.prior_poses()[:5], atol=1e-6)
    assert not bag.has_lidar and bag.lidar(0) is None


def _write_custom_bag(
    path: Path,
    camera_stamps,
    gnss_stamps,
    with_info=True,
    with_tf=True,
    yaw_of_stamp=lambda t: 0.3,
    second_camera=False,
    header_of=lambda t: t,
):
    """A minimal ROS 2 MCAP bag: 4x2 images at ``camera_stamps``, fixes and IMU at ``gnss_stamps`` whose east
    position (1e-5 deg of longitude per second) encodes the stamp, so a pairing can be read off the prior.
    ``header_of`` maps a camera message's bag time to its header stamp."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    m = MessageFactory(ros1=False)
    K = np.array([[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]])
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns: dict[str, object] = {}

        def put(topic, msg, t):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=m.store)
            w.write(conns[topic], int(round(t * 1e9)), m.serialize(msg))

        if with_tf:
            T = make_transform(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]).T, np.array([1.0, 0.0, 1.5]))
            foot = make_transform(np.eye(3), np.array([0.0, 0.0, 0.2]))
            tf = m.make(
                "tf2_msgs/msg/TFMessage",
                transforms=[m.transform(0.0, "base_footprint", "base_link", foot), m.transform(0.0, "base_link", "camera_optical", T)],
            )
            put("/tf_static", tf, 1.0)
        events = [(t, "cam") for t in camera_stamps] + [(t, "gnss") for t in gnss_stamps]
        for t, kind in sorted(events, key=lambda e: e[0]):
            if kind == "cam":
                put("/cam/image_raw", m.image(header_of(t), np.full((2, 4, 3), 7, np.uint8), compressed=False), t)
                if second_camera:
                    put("/cam2/image_raw", m.image(t, np.zeros((2, 4, 3), np.uint8), compressed=False), t)
                if with_info:
                    put("/cam/camera_info", m.camera_info(t, K, (4, 2)), t)
            else:
                put("/gps/fix", m.fix(t, 48.0, 16.0 + 1e-5 * (t - 100.0)), t)
                put("/imu/data", m.imu(t, yaw_of_stamp(t)), t)
    return path


def test_streams_pair_by_stamp_not_by_index(tmp_path):
    cams = 100.0 + 0.1 * np.arange(5)
    gnss = 100.0 + 0.013 + 0.04 * np.arange(-3, 14)  # 25 Hz, offset by 13 ms, starting before the camera
    bag = RosBagLog(_write_custom_bag(tmp_path / "b", cams, gnss, yaw_of_stamp=lambda t: 0.1 * (t - 100.0)))
    nearest = np.array([gnss[np.argmin(np.abs(gnss - t))] for t in cams])
    lat, lon = np.full(5, 48.0), 16.0 + 1e-5 * (nearest - 100.0)
    east, north = bag.local_frame.to_local(lat, lon)
    np.testing.assert_allclose(bag.prior_poses()[:, 0], east, atol=1e-6)
    np.testing.assert_allclose(bag.prior_poses()[:, 2], 0.1 * (nearest - 100.0), atol=1e-9)
    assert bag.camera_height_m == pytest.approx(1.7)  # 1.5 m above base_link, which is 0.2 m above the road
    assert not bag.has_ground_truth and bag.prior_position_covariances().shape == (5, 2, 2)


def test_bad_bags_get_clear_errors(tmp_path):
    cams = 100.0 + 0.1 * np.arange(4)
    gnss = cams.copy()
    cases = {
        "no camera info": (_write_custom_bag(tmp_path / "a", cams, gnss, with_info=False), "no camera info topic"),
        "no tf": (_write_custom_bag(tmp_path / "b", cams, gnss, with_tf=False), "no /tf_static transform from base_link to camera_optical"),
        "duplicated": (_write_custom_bag(tmp_path / "c", np.array([100.0, 100.1, 100.1, 100.2]), gnss), "is duplicated"),
        "gap": (
            _write_custom_bag(tmp_path / "d", cams, gnss[:2]),
            "frame 2 (camera stamp 100.200000 s) has no /gps/fix message within 0.05 s",
        ),
        "out of order": (
            _write_custom_bag(tmp_path / "f", cams, gnss, header_of=lambda t: t - 0.15 if abs(t - 100.2) < 1e-9 else t),
            "message 2's header stamp 100.050000000 s is out of order",
        ),
        "two cameras": (_write_custom_bag(tmp_path / "e", cams, gnss, second_camera=True), "choose one with --camera-topic"),
    }
    for path, message in cases.values():
        with pytest.raises(DataError, match=message.replace("(", r"\(").replace(")", r"\)")):
            RosBagLog(path)
    assert RosBagLog(cases["two cameras"][0], RosBagOptions(camera_topic="/cam/image_raw")).topics["camera"] == "/cam/image_raw"


def test_truncated_and_non_bags(town_log, tmp_path):
    path = write_drive_bag(town_log, tmp_path / "drive.mcap", frames=3)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="cut.mcap: not a readable ROS bag .* truncated"):
        RosBagLog(cut)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    with pytest.raises(DataError, match="junk.bag: not a readable ROS bag"):
        RosBagLog(junk)
    result = CliRunner().invoke(app, ["info", str(cut)])
    assert result.exit_code == 2 and "cut.mcap" in result.output and "Traceback" not in result.output


def test_info_describes_a_bag(town_log, tmp_path):
    path = write_drive_bag(town_log, tmp_path / "drive.mcap", frames=4)
    result = CliRunner().invoke(app, ["info", str(path)])
    assert result.exit_code == 0, result.output
    assert "frames         4" in result.output and "/camera/image_raw (Image), 512x128 px" in result.output
    assert "prior          file (/gps/fix + /imu/data)" in result.output
