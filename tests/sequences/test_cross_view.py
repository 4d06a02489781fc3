import numpy as np
import pytest

from localizer.metrics import heading_frame_errors, point_on_body
from sequences.cross_view import (
    SplitEntry,
    protocol_prior,
    read_split_file,
    resolve_split,
    web_mercator_metres_per_pixel,
    write_split_file,
)
from sequences.errors import DataError
from sequences.geometry import wrap_angle_rad


def test_kitti_tile_resolution():
    assert web_mercator_metres_per_pixel(49.015) == pytest.approx(0.1958, abs=5e-5)
    assert 512 * web_mercator_metres_per_pixel(49.015) == pytest.approx(100.3, abs=0.05)


def test_split_files_round_trip(tmp_path):
    entries = [
        SplitEntry("2011_09_26", "2011_09_26_drive_0001_sync", "0000000000"),
        SplitEntry("2011_09_26", "2011_09_26_drive_0001_sync", "0000000001", (0.25, -1.0, 0.5)),
    ]
    path = write_split_file(tmp_path / "test.txt", entries)
    assert path.read_text().splitlines()[1] == "2011_09_26/2011_09_26_drive_0001_sync/0000000001.png 0.250000 -1.000000 0.500000"
    assert read_split_file(path) == entries


def test_bad_split_line_names_file_and_line(tmp_path):
    path = tmp_path / "s.txt"
    path.write_text("2011_09_26/2011_09_26_drive_0001_sync/0000000000.png\nnot-a-path 1 2\n")
    with pytest.raises(DataError, match=r"s\.txt, line 2"):
        read_split_file(path)


# -- the test offsets' convention, derived from the loaders' image transforms ------------------------------------
def _rotation_ccw_on_screen(angle_deg: float) -> np.ndarray:
    """(3, 3) PIL's ``Image.rotate(angle)``, about the origin, as a point map in (x right, y down) pixels: it turns
    the picture counter-clockwise as seen on the screen."""
    a = np.deg2rad(angle_deg)
    return np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _pil_affine_point_map(c: float, f: float) -> np.ndarray:
    """PIL's ``transform(AFFINE, (1, 0, c, 0, 1, f))`` gives output pixel (x, y) the input's (x + c, y + f): a point
    of the input moves to (x - c, y - f)."""
    return np.array([[1.0, 0.0, -c], [0.0, 1.0, -f], [0.0, 0.0, 1.0]])


def _loaders_point_map(
    heading_rad: float, mpp: float, offsets: tuple[float, float, float], camera_fwd_right_m: tuple[float, float]
) -> np.ndarray:
    """(3, 3) where a point of the north-up tile (pixels relative to its centre) lands in the loaders' test crop
    (relative to the crop's centre), step by step as ``SatGrdDatasetTest.__getitem__`` transforms the image."""
    dx, dy, dtheta = offsets
    gt_shift_x, gt_shift_y = -dx, -dy  # the loader negates the line's values
    rng = 20.0 / mpp
    steps = [
        _rotation_ccw_on_screen(-np.rad2deg(heading_rad)),  # sat_map.rotate(-heading): the heading points right
        _pil_affine_point_map(camera_fwd_right_m[0] / mpp, camera_fwd_right_m[1] / mpp),  # the camera to the centre
        _pil_affine_point_map(gt_shift_x * rng, -gt_shift_y * rng),  # the shift
        _rotation_ccw_on_screen(dtheta * 10.0),  # the rotation
    ]
    M = np.eye(3)
    for step in steps:
        M = step @ M
    return M


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, 145.0, -100.0])
@pytest.mark.parametrize(
    "offsets", [(0.5, 0.0, 0.0), (0.0, -0.75, 0.0), (0.0, 0.0, 0.6), (-0.3455326, -0.9653194, -0.0077375486), (0.93, 0.42, 0.96)]
)
def test_protocol_prior_is_the_pose_the_loaders_crop_centre_stands_for(heading_deg, offsets):
    mpp = 0.1958
    truth = np.array([12.0, -7.0, np.deg2rad(heading_deg)])  # the IMU (body) pose; the tile is centred on it
    camera_fwd_right = (1.08, 0.26)  # the loaders' CameraGPS_shift_left
    camera_body = np.array([camera_fwd_right[0], -camera_fwd_right[1]])  # x forward, y left

    def world_to_tile(e: float, n: float) -> np.ndarray:
        return np.array([(e - truth[0]) / mpp, -(n - truth[1]) / mpp, 1.0])

    M = _loaders_point_map(truth[2], mpp, offsets, camera_fwd_right)
    # The model reads the crop as: the camera at the centre, heading to the right. Which world pose is that?
    centre = np.linalg.solve(M, np.array([0.0, 0.0, 1.0]))
    ahead = np.linalg.solve(M, np.array([1.0, 0.0, 1.0]))
    prior_cam = np.array([truth[0] + centre[0] * mpp, truth[1] - centre[1] * mpp])
    prior_yaw = np.arctan2(-(ahead[1] - centre[1]), ahead[0] - centre[0])
    # And the true camera lands where the loaders' label says: (dx, dy) * 20 m from the centre, in the crop's frame.
    true_cam = point_on_body(truth, camera_body)[0]
    landed = M @ world_to_tile(*true_cam)
    rot = np.deg2rad(offsets[2] * 10.0)
    expected = _rotation_ccw_on_screen(offsets[2] * 10.0) @ np.array([offsets[0] * 20 / mpp, -offsets[1] * 20 / mpp, 1.0])
    assert landed[:2] == pytest.approx(expected[:2], abs=1e-6)
    assert rot == pytest.approx(np.deg2rad(offsets[2] * 10.0))

    ours = protocol_prior(truth, offsets, camera_body)
    assert point_on_body(ours, camera_body)[0] == pytest.approx(prior_cam, abs=1e-6)
    assert np.rad2deg(wrap_angle_rad(ours[2] - prior_yaw)) == pytest.approx(0.0, abs=1e-6)
    # In the paper's metrics the prior's errors at the camera are minus the offsets, times 20 m, 20 m and 10 deg.
    errors = heading_frame_errors(ours[None], truth[None], camera_body)
    assert errors["longitudinal_m"][0] == pytest.approx(-20.0 * offsets[0], abs=1e-9)
    assert errors["lateral_m"][0] == pytest.approx(-20.0 * offsets[1], abs=1e-9)
    assert errors["yaw_deg"][0] == pytest.approx(-10.0 * offsets[2], abs=1e-9)


# -- the real split files -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_splits(kitti_split_files):
    return {name: read_split_file(resolve_split(name, kitti_split_files)) for name in ("train", "test1", "test2")}


def test_the_real_split_files_read_as_the_protocol_describes_them(real_splits):
    train, test1, test2 = real_splits["train"], real_splits["test1"], real_splits["test2"]
    assert (len(train), len(test1), len(test2)) == (19655, 3773, 7542)
    assert all(e.offsets is None for e in train)
    offsets = np.array([e.offsets for e in test1 + test2])
    assert offsets.shape == (3773 + 7542, 3) and np.abs(offsets).max() <= 1.0
    assert np.abs(offsets).mean(axis=0) == pytest.approx([0.5, 0.5, 0.5], abs=0.02)  # uniform in [-1, 1]
    drives = {name: {e.drive for e in entries} for name, entries in real_splits.items()}
    assert (len(drives["train"]), len(drives["test1"]), len(drives["test2"])) == (35, 16, 8)
    assert len(drives["test1"] & drives["train"]) == 15 and not drives["test2"] & drives["train"]
    assert test1[0].relative_path == "2011_10_03/2011_10_03_drive_0042_sync/0000000939.png"
    assert test1[0].offsets == pytest.approx((-0.3455326, -0.9653194, -0.0077375486))


def test_split_names_resolve_under_the_root_or_a_splits_folder(tmp_path):
    root = tmp_path / "KITTI"
    (root / "splits").mkdir(parents=True)
    write_split_file(root / "splits" / "test2_files.txt", [SplitEntry("d", "d_drive_0001_sync", "0000000000", (0, 0, 0))])
    write_split_file(root / "train_files.txt", [SplitEntry("d", "d_drive_0001_sync", "0000000000")])
    assert resolve_split("test2", root) == root / "splits" / "test2_files.txt"
    assert resolve_split("train", root) == root / "train_files.txt"
    assert resolve_split(str(root / "train_files.txt"), tmp_path) == root / "train_files.txt"
    with pytest.raises(DataError, match=r"no 'test1' split file: looked for .*KITTI/test1_files\.txt, .*splits/test1_files\.txt"):
        resolve_split("test1", root)
    with pytest.raises(DataError, match="looked for .*elsewhere/train_files.txt"):
        resolve_split("train", root, splits_dir=tmp_path / "elsewhere")
    with pytest.raises(DataError, match="split file not found"):
        resolve_split(tmp_path / "nope.txt", root)
