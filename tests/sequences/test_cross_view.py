import pytest

from sequences.cross_view import SplitEntry, read_split_file, web_mercator_metres_per_pixel, write_split_file
from sequences.errors import DataError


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
