"""``g2s evaluate --split`` on a cross-view KITTI root written by ``g2s synth --tiles``: the papers' protocol."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from localizer.data import SKIP_NO_TILE, SKIP_NO_TILES
from sequences.cross_view import SplitEntry, read_split_file, write_split_file

pytestmark = pytest.mark.slow  # registers frames with the shipped weights


def _prior_means_expected(entries: list[SplitEntry]) -> tuple[float, float, float]:
    offsets = np.abs(np.array([e.offsets for e in entries]))
    return 20.0 * offsets[:, 0].mean(), 20.0 * offsets[:, 1].mean(), 10.0 * offsets[:, 2].mean()


def test_evaluate_on_the_split_files_gives_the_papers_columns_with_their_offsets(tiny_kitti_root, tmp_path):
    root = tiny_kitti_root.out
    out = tmp_path / "metrics.json"
    result = CliRunner().invoke(app, ["evaluate", "--data", str(root), "--split", "test1", "--split", "test2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "Test1 (same-area)" in result.output and "Test2 (cross-area)" in result.output
    splits = json.loads(out.read_text())["splits"]
    for name in ("test1", "test2"):
        lines = read_split_file(root / "splits" / f"{name}_files.txt")
        figures = splits[name]
        assert figures["lines"] == figures["frames"] == figures["rows"]["method"]["frames"] == len(lines)
        prior = figures["rows"]["prior"]
        lon, lat, yaw = _prior_means_expected(lines)
        assert prior["longitudinal_mean_m"] == pytest.approx(lon, abs=1e-4)
        assert prior["lateral_mean_m"] == pytest.approx(lat, abs=1e-4)
        assert prior["yaw_mean_deg"] == pytest.approx(yaw, abs=1e-4)
    # The method does better than the prior it refines on the cross-area drive.
    assert splits["test2"]["rows"]["method"]["lateral_median_m"] < splits["test2"]["rows"]["prior"]["lateral_median_m"]


def test_drives_and_frames_without_tiles_are_skipped_counted_and_never_served_by_a_neighbour(tiny_kitti_root, tmp_path):
    source = tiny_kitti_root.out
    root = tmp_path / "KITTI"
    root.mkdir()
    (root / "raw_data").symlink_to(source / "raw_data")
    drive1 = "2030_06_01_drive_0001_sync"
    tiles = root / "satmap" / "2030_06_01" / drive1
    tiles.mkdir(parents=True)
    for tile in (source / "satmap" / "2030_06_01" / drive1).iterdir():
        if tile.stem != "0000000003":
            (tiles / tile.name).symlink_to(tile)
    rng = np.random.default_rng(3)
    lines = [SplitEntry("2030_06_01", drive1, f"{i:010d}", tuple(rng.uniform(-1, 1, 3))) for i in range(6)]
    lines += [SplitEntry("2030_06_01", "2030_06_01_drive_0002_sync", f"{i:010d}", tuple(rng.uniform(-1, 1, 3))) for i in range(3)]
    split = write_split_file(tmp_path / "mine.txt", lines)
    out = tmp_path / "m.json"
    result = CliRunner().invoke(app, ["evaluate", "--data", str(root), "--split", str(split), "--out", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())["splits"]["mine"]
    assert figures["frames"] == 5 and figures["rows"]["prior"]["frames"] == 5
    assert figures["skipped"][SKIP_NO_TILE] == 1 and figures["skipped"][SKIP_NO_TILES] == 3
    assert figures["drives_skipped"] == {"2030_06_01_drive_0002_sync": "no tiles"}
    kept = [e for e in lines if e.drive == drive1 and e.frame != "0000000003"]
    lon, lat, yaw = _prior_means_expected(kept)
    assert figures["rows"]["prior"]["longitudinal_mean_m"] == pytest.approx(lon, abs=1e-4)
    assert "skipped 3 lines whose drive has no tiles, 1 line whose frame has no tile" in result.output
