import shutil
from pathlib import Path

import numpy as np
import pytest

from sequences.errors import DataError
from sequences.kitti_calib import load_kitti_calibration, read_calib_file, scale_intrinsics
from sequences.kitti_raw import KittiRawLog, KittiRawOptions
from sequences.oxts import OXTS_FIELDS, format_oxts_line, parse_oxts_line


def test_drive_0001_loads_all_108_frames(kitti_raw_0001):
    log = KittiRawLog(kitti_raw_0001)
    assert len(log) == 108
    assert log.camera == "image_00" and "oxts" in log.sensors and not log.has_lidar
    assert log.oxts_values.shape == (108, 30)
    frames = list(log)
    assert [f.index for f in frames] == list(range(108))
    f = frames[0]
    assert f.image.shape == (375, 1242, 3) and f.image.dtype == np.uint8
    np.testing.assert_array_equal(f.image[..., 0], f.image[..., 2])  # grey given as three channels
    assert f.lidar is None and f.ground_truth is not None and f.prior is not None
    # 107 m of straight road at about 9.7 m/s over 11 s.
    gt = log.ground_truth_poses()
    assert 100 < np.sum(np.hypot(*np.diff(gt[:, :2], axis=0).T)) < 115
    assert 10.5 < log.timestamps_s[-1] - log.timestamps_s[0] < 11.5
    np.testing.assert_allclose(gt[:, 2], log.oxts_values[:, 5])


def test_all_30_oxts_fields_parse(kitti_raw_0001):
    text = (kitti_raw_0001 / "oxts" / "data" / "0000000000.txt").read_text()
    values = parse_oxts_line(text, "x")
    assert len(OXTS_FIELDS) == 30 and values.shape == (30,)
    assert values[0] == pytest.approx(49.015003823272) and values[26] == 11  # numsats
    np.testing.assert_allclose(parse_oxts_line(format_oxts_line(values), "y"), values)


def test_calibration_shapes_and_composition(kitti_raw_0001):
    date_dir = kitti_raw_0001.parent
    c2c = read_calib_file(date_dir / "calib_cam_to_cam.txt")
    for i in range(4):
        assert c2c[f"P_rect_0{i}"].reshape(3, 4).shape == (3, 4)
        assert c2c[f"K_0{i}"].size == 9 and c2c[f"D_0{i}"].size == 5 and c2c[f"R_rect_0{i}"].size == 9
    assert read_calib_file(date_dir / "calib_velo_to_cam.txt")["R"].size == 9
    assert read_calib_file(date_dir / "calib_imu_to_velo.txt")["T"].size == 3

    cal = load_kitti_calibration(date_dir, 0)
    assert cal.K.shape == (3, 3) and cal.T_cam_body.shape == (4, 4) and cal.image_size_wh == (1242, 375)
    assert cal.K[0, 0] == pytest.approx(721.5377)
    # Hand composition: R_rect_00 [R|T]_velo_to_cam [R|T]_imu_to_velo.
    v2c = read_calib_file(date_dir / "calib_velo_to_cam.txt")
    i2v = read_calib_file(date_dir / "calib_imu_to_velo.txt")
    T1 = np.eye(4)
    T1[:3, :3] = v2c["R"].reshape(3, 3)
    T1[:3, 3] = v2c["T"]  # noqa: E702
    T2 = np.eye(4)
    T2[:3, :3] = i2v["R"].reshape(3, 3)
    T2[:3, 3] = i2v["T"]  # noqa: E702
    R0 = np.eye(4)
    R0[:3, :3] = c2c["R_rect_00"].reshape(3, 3)  # noqa: E702
    np.testing.assert_allclose(cal.T_cam_body, R0 @ T1 @ T2, atol=1e-12)
    # The camera sits about 1.08 m ahead of the IMU and 0.73 m above it; it looks forward.
    T_body_cam = np.linalg.inv(cal.T_cam_body)
    assert T_body_cam[0, 3] == pytest.approx(1.08, abs=0.02) and T_body_cam[2, 3] == pytest.approx(0.73, abs=0.02)
    assert T_body_cam[:3, 2] @ [1, 0, 0] > 0.99  # camera z is body x
    # Colour camera 2: P_rect_02 holds a 6 cm baseline offset.
    cal2 = load_kitti_calibration(date_dir, 2)
    offset = np.linalg.inv(cal2.T_cam_body)[:3, 3] - T_body_cam[:3, 3]
    assert np.linalg.norm(offset) == pytest.approx(0.06, abs=0.01)


def test_intrinsics_rescale_with_the_image(kitti_raw_0001):
    log = KittiRawLog(kitti_raw_0001, KittiRawOptions(image_size_wh=(1024, 256)))
    f = log[3]
    assert f.image.shape == (256, 1024, 3)
    sx, sy = 1024 / 1242, 256 / 375
    assert f.K[0, 0] == pytest.approx(721.5377 * sx) and f.K[1, 1] == pytest.approx(721.5377 * sy)
    assert f.K[0, 2] == pytest.approx((609.5593 + 0.5) * sx - 0.5)
    # A point seen at a native pixel lands at the scaled pixel (pixel centres aligned).
    K0 = log.calibration.K
    p = np.array([3.0, 1.0, 20.0])
    u0, v0 = (K0 @ p)[:2] / p[2]
    u1, v1 = (f.K @ p)[:2] / p[2]
    assert u1 == pytest.approx((u0 + 0.5) * sx - 0.5) and v1 == pytest.approx((v0 + 0.5) * sy - 0.5)
    np.testing.assert_allclose(scale_intrinsics(f.K, (1024, 256), (1242, 375)), K0, atol=1e-9)


def test_priors_are_seeded_and_selectable(kitti_raw_0001):
    a = KittiRawLog(kitti_raw_0001, KittiRawOptions(prior="uniform", prior_seed=3)).prior_poses()
    b = KittiRawLog(kitti_raw_0001, KittiRawOptions(prior="uniform", prior_seed=3)).prior_poses()
    c = KittiRawLog(kitti_raw_0001, KittiRawOptions(prior="uniform", prior_seed=4)).prior_poses()
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert KittiRawLog(kitti_raw_0001, KittiRawOptions(prior="none")).prior_poses() is None


def _small_copy(src: Path, dst_root: Path, frames: int = 3) -> Path:
    """A 3-frame copy of drive 0001 (calibration, images, oxts, timestamps) to break in tests."""
    date = dst_root / "2011_09_26"
    drive = date / src.name
    date.mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(src.parent / name, date / name)
    for sensor, suffix in (("image_00", ".png"), ("oxts", ".txt")):
        (drive / sensor / "data").mkdir(parents=True)
        for i in range(frames):
            shutil.copy(src / sensor / "data" / f"{i:010d}{suffix}", drive / sensor / "data")
        lines = (src / sensor / "timestamps.txt").read_text().splitlines()[:frames]
        (drive / sensor / "timestamps.txt").write_text("\n".join(lines) + "\n")
    return drive


def test_missing_oxts_file_names_it(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    (drive / "oxts" / "data" / "0000000001.txt").unlink()
    with pytest.raises(DataError, match=r"0000000001\.txt.*missing"):
        KittiRawLog(drive)


def test_truncated_oxts_file_names_it(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    path = drive / "oxts" / "data" / "0000000002.txt"
    path.write_text(" ".join(path.read_text().split()[:17]))
    with pytest.raises(DataError, match=r"0000000002\.txt: expected 30 OXTS fields.*found 17"):
        KittiRawLog(drive)


def test_non_numeric_oxts_field_names_it(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    path = drive / "oxts" / "data" / "0000000000.txt"
    tokens = path.read_text().split()
    tokens[5] = "north-ish"
    path.write_text(" ".join(tokens))
    with pytest.raises(DataError, match=r"field 5 \(yaw\)"):
        KittiRawLog(drive)


@pytest.mark.parametrize("field, value", [(8, "nan"), (0, "inf"), (14, "-inf")])
def test_oxts_field_that_is_not_finite_names_it(kitti_raw_0001, tmp_path, field, value):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    path = drive / "oxts" / "data" / "0000000002.txt"
    tokens = path.read_text().split()
    tokens[field] = value
    path.write_text(" ".join(tokens))
    with pytest.raises(DataError, match=rf"0000000002\.txt: OXTS field {field} \(\w+\) is not finite"):
        KittiRawLog(drive)


def test_image_that_does_not_decode_names_it(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    path = drive / "image_00" / "data" / "0000000001.png"
    path.write_bytes(path.read_bytes()[:200])  # truncated PNG
    log = KittiRawLog(drive)
    log[0]
    with pytest.raises(DataError, match=r"0000000001\.png: image does not decode"):
        log[1]


def test_calibration_without_expected_key_names_file_and_key(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    path = drive.parent / "calib_cam_to_cam.txt"
    path.write_text("\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("P_rect_00")))
    with pytest.raises(DataError, match=r"calib_cam_to_cam\.txt: missing calibration key 'P_rect_00'"):
        KittiRawLog(drive)


def test_missing_oxts_folder_and_timestamps(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    (drive / "image_00" / "timestamps.txt").unlink()
    assert len(KittiRawLog(drive)) == 3  # falls back to the OXTS timestamps
    shutil.rmtree(drive / "oxts")
    with pytest.raises(DataError, match="OXTS folder not found"):
        KittiRawLog(drive)


def test_log_is_lazy(kitti_raw_0001):
    log = KittiRawLog(kitti_raw_0001)
    assert not any(isinstance(v, np.ndarray) and v.ndim == 3 for v in vars(log).values())
    with pytest.raises(IndexError, match="out of range"):
        log[108]


def test_a_log_without_ground_truth_reads_from_its_prior(kitti_raw_0001, tmp_path):
    drive = _small_copy(kitti_raw_0001, tmp_path)
    shutil.copytree(drive / "oxts", drive / "oxts_noisy")
    shutil.rmtree(drive / "oxts")
    log = KittiRawLog(drive)
    assert log.ground_truth_poses() is None and log[0].ground_truth is None
    assert log.prior_source.startswith("file") and log.prior_poses().shape == (3, 3)
    assert "oxts" not in log.sensors
    with pytest.raises(DataError, match="simulated from ground truth"):
        KittiRawLog(drive, KittiRawOptions(prior="gps"))


def test_heights_are_the_oxts_altitude_above_frame_0(kitti_raw_0001):
    from sequences.trajectory_io import planar_to_poses

    log = KittiRawLog(kitti_raw_0001)
    alt = [float((kitti_raw_0001 / "oxts" / "data" / f"{i:010d}.txt").read_text().split()[2]) for i in (0, 50, 107)]
    h = log.heights_m()
    assert h.shape == (108,) and h[0] == 0.0
    np.testing.assert_allclose(h[[50, 107]], [alt[1] - alt[0], alt[2] - alt[0]])
    assert np.ptp(h) > 0.03  # 6 cm over the drive: the TUM output carries what the log has
    poses = planar_to_poses(log.ground_truth_poses(), h)
    np.testing.assert_allclose(poses[:, 2, 3], h)
