import numpy as np
import pytest

from sequences.errors import DataError
from sequences.lidar_io import read_velodyne_bin, write_velodyne_bin


def test_real_scans_load_as_n_by_4_float32(kitti_lidar_sample):
    paths = sorted((kitti_lidar_sample / "velodyne_points" / "data").glob("*.bin"))
    assert len(paths) == 20
    for path in paths:
        points = read_velodyne_bin(path)
        assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
        assert 60_000 < len(points) < 130_000
        assert np.all((points[:, 3] >= 0) & (points[:, 3] <= 1))
        # The HDL-64 sits 1.73 m above the road: the road is a dense cluster near z = -1.73 m.
        near = np.hypot(points[:, 0], points[:, 1]) < 15
        assert abs(np.percentile(points[near, 2], 5) + 1.73) < 0.3


def test_round_trip_and_bad_sizes(tmp_path):
    pts = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    write_velodyne_bin(tmp_path / "a.bin", pts)
    np.testing.assert_array_equal(read_velodyne_bin(tmp_path / "a.bin"), pts)
    (tmp_path / "b.bin").write_bytes(pts.tobytes()[:-4])
    with pytest.raises(DataError, match=r"b\.bin.*not a multiple of 16"):
        read_velodyne_bin(tmp_path / "b.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    assert read_velodyne_bin(tmp_path / "empty.bin").shape == (0, 4)


def test_a_huge_scan_is_refused_before_it_is_read(tmp_path):
    path = tmp_path / "huge.bin"
    with open(path, "wb") as f:  # a sparse file: 80 million points' worth of bytes, none written
        f.truncate(80_000_000 * 16)
    with pytest.raises(DataError, match=r"huge\.bin: velodyne scan of 80,000,000 points"):
        read_velodyne_bin(path)
