"""``g2s synth`` end to end, through the real readers: KITTI raw layout, GeoTIFF, calibration."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from sequences.cross_view import own_tile_maps, read_split_file, tile_path, web_mercator_metres_per_pixel
from sequences.images import read_rgb
from sequences.kitti_raw import KittiRawLog, find_drives
from sequences.satellite_map import GeoTiffMap
from sequences.synthetic import synth as synth_module
from sequences.synthetic.synth import synthesize
from sequences.synthetic.town import Label

GROUND = [Label.ROAD, Label.LANE_MARKING, Label.CROSSWALK, Label.CURB, Label.SIDEWALK, Label.GRASS]
ROADWAY = [Label.ROAD, Label.LANE_MARKING, Label.CROSSWALK]


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "town"
    return synthesize(out, seed=5, frames=15, preset="cpu", write_labels=True, town_size_m=300)


@pytest.fixture(scope="module")
def log(town):
    return KittiRawLog(town.drives[0])


def _labels(log_, i):
    return read_rgb(log_.drive_dir / "semantic_02" / "data" / f"{i:010d}.png")[:, :, 0]


@pytest.mark.slow
def test_the_readers_load_what_synth_wrote(town, log):
    assert find_drives(town.out) == town.drives
    assert len(log) == 15
    assert set(log.sensors) >= {"image_02", "oxts", "oxts_noisy", "velodyne_points"}
    assert log.prior_source.startswith("file")
    f = log[3]
    assert f.image.shape == (128, 512, 3) and f.lidar.dtype == np.float32 and f.lidar.shape[1] == 4
    assert f.camera_height_m == pytest.approx(1.65)
    assert np.linalg.inv(f.T_cam_body)[2, 3] + 0.93 == pytest.approx(1.65, abs=1e-6)  # camera 1.65 m above the road
    gt, t = log.ground_truth_poses(), log.timestamps_s
    speed = np.hypot(*np.diff(gt[:, :2], axis=0).T) / np.diff(t)
    assert 3.0 < np.median(speed) < 15.0
    prior_err = np.hypot(*(log.prior_poses()[:, :2] - gt[:, :2]).T)
    assert 0.05 < np.median(prior_err) < 30.0
    manifest = json.loads((town.out / "town.json").read_text())
    assert manifest["seed"] == 5 and manifest["label_names"][str(int(Label.ROAD))] == "ROAD"


def _ground_points_of_pixels(frame, cols, rows):
    """Back-project pixels onto the road plane with the reader's K, T_cam_body and camera height -> body x, y."""
    T_body_cam = np.linalg.inv(frame.T_cam_body)
    rays_cam = np.linalg.solve(frame.K, np.stack([cols, rows, np.ones_like(cols)]).astype(float))
    rays_body = T_body_cam[:3, :3] @ rays_cam
    centre = T_body_cam[:3, 3]
    ground_z = centre[2] - frame.camera_height_m  # the road plane in body coordinates
    s = (ground_z - centre[2]) / rays_body[2]
    return centre[:2, None] + s * rays_body[:2]


def _road_overlap(log_, labels_map, i, shift_lateral_m=0.0):
    frame = log_[i]
    labels = _labels(log_, i)
    rows, cols = np.nonzero(np.isin(labels, ROADWAY))
    keep = rows > frame.K[1, 2] + 12  # ground within about 25 m
    body_xy = _ground_points_of_pixels(frame, cols[keep], rows[keep])
    x, y, yaw = frame.ground_truth.as_array()
    yaw_c, yaw_s = np.cos(yaw), np.sin(yaw)
    east = x + yaw_c * body_xy[0] - yaw_s * (body_xy[1] + shift_lateral_m)
    north = y + yaw_s * body_xy[0] + yaw_c * (body_xy[1] + shift_lateral_m)
    tile = labels_map.cut_tile((x, y), 400, 0.2)
    col, row = tile.grid.en_to_pixel(east, north)
    sat = tile.image[np.clip(np.round(row).astype(int), 0, 399), np.clip(np.round(col).astype(int), 0, 399), 0]
    return np.mean(np.isin(sat, ROADWAY + [Label.TREE, Label.CAR]))  # canopies and cars may hide the road from above


@pytest.mark.slow
def test_camera_road_lands_on_satellite_road_under_the_true_pose(town, log):
    labels_map = GeoTiffMap(town.out / "map" / "labels.tif", log.local_frame)
    for i in (0, 7, 14):
        at_truth = _road_overlap(log, labels_map, i)
        shifted = _road_overlap(log, labels_map, i, shift_lateral_m=8.0)
        assert at_truth > 0.9, f"frame {i}: only {at_truth:.2f} of the camera's road lands on satellite road"
        assert shifted < at_truth - 0.15


@pytest.mark.slow
def test_lidar_ground_returns_project_onto_ground_pixels(log):
    frame = log[5]
    labels = _labels(log, 5)
    pts = frame.lidar[:, :3].astype(float)
    ground = pts[np.abs(pts[:, 2] + 1.73) < 0.08]
    T_cam_lidar = frame.T_cam_body @ np.linalg.inv(frame.T_lidar_body)
    cam = (T_cam_lidar[:3, :3] @ ground.T).T + T_cam_lidar[:3, 3]
    cam = cam[cam[:, 2] > 1.0]
    uv = (frame.K @ cam.T).T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    inside = (u > 1) & (u < 510) & (v > 1) & (v < 126)
    assert inside.sum() > 50
    hit = labels[np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
    assert np.mean(np.isin(hit, GROUND + [Label.CAR])) > 0.9


@pytest.mark.slow
def test_tiles_write_the_real_cross_view_layout(tiny_kitti_root, tiny_town):
    root = tiny_kitti_root.out
    assert sorted(p.name for p in root.iterdir()) == ["raw_data", "satmap", "splits", "town.json"]  # no orthophoto
    drives = find_drives(root)
    assert [d.relative_to(root).parts[0] for d in drives] == ["raw_data", "raw_data"]
    assert not any((d / "oxts_noisy").exists() for d in drives)  # KITTI has its RTK poses only
    splits = {name: read_split_file(root / "splits" / f"{name}_files.txt") for name in ("train", "test1", "test2")}
    assert all(e.offsets is None for e in splits["train"])
    assert all(e.offsets is not None and max(map(abs, e.offsets)) <= 1 for e in splits["test1"] + splits["test2"])
    assert {e.drive for e in splits["test2"]} == {drives[1].name}  # cross-area: a drive no training line lists
    assert {e.drive for e in splits["train"]} == {e.drive for e in splits["test1"]} == {drives[0].name}
    assert len(splits["train"]) + len(splits["test1"]) + len(splits["test2"]) == tiny_kitti_root.tiles_written == 16
    # Each tile: 1280 px at its latitude's zoom-18 resolution, north up, centred on its frame, the orthophoto's ground.
    log = KittiRawLog(drives[0])
    i = 4
    path = tile_path(root / "satmap", "2030_06_01", log.name, f"{i:010d}")
    assert read_rgb(path).shape == (1280, 1280, 3)
    tile = own_tile_maps(root / "satmap", log)[i]
    assert tile.tiles[0][2] == pytest.approx(web_mercator_metres_per_pixel(log.oxts_values[i, 0]))
    ortho = GeoTiffMap(tiny_town.out / "map" / "orthophoto.tif", log.local_frame)
    x, y, _ = log.ground_truth_poses()[i]
    a = tile.cut_tile((x + 3.0, y - 2.0), 128, 0.4).image.astype(float)
    b = ortho.cut_tile((x + 3.0, y - 2.0), 128, 0.4).image.astype(float)
    assert np.abs(a - b).mean() < 6.0  # the same ground, through two resamplings
    c = ortho.cut_tile((x + 13.0, y - 2.0), 128, 0.4).image.astype(float)
    assert np.abs(a - c).mean() > 2 * np.abs(a - b).mean()


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_town(tmp_path):
    a = synthesize(tmp_path / "a", seed=11, frames=3, town_size_m=200)
    b = synthesize(tmp_path / "b", seed=11, frames=3, town_size_m=200)
    c = synthesize(tmp_path / "c", seed=12, frames=3, town_size_m=200)
    da, db, dc = _tree_digest(a.out), _tree_digest(b.out), _tree_digest(c.out)
    assert da == db and len(da) > 20
    assert da["map/orthophoto.tif"] != dc["map/orthophoto.tif"]


@pytest.mark.slow
def test_the_ground_appearance_changes_the_camera_images_and_nothing_else(tmp_path):
    """Each drive's ground appearance (recorded in town.json) is the camera's alone: the orthophoto, the labels,
    the poses, the GPS and the lidar are the same bytes without it, so the rotation stage (trained on the
    orthophoto and the GPS only) sees the same data either way."""
    seen = synthesize(tmp_path / "seen", seed=11, frames=3, drives=2, town_size_m=200)
    plain = synthesize(tmp_path / "plain", seed=11, frames=3, drives=2, town_size_m=200, ground_appearance=None)
    ds, dp = _tree_digest(seen.out), _tree_digest(plain.out)
    assert ds.keys() == dp.keys()
    differ = {k for k in ds if ds[k] != dp[k]}
    assert differ - {"town.json"} == {k for k in ds if "/image_02/data/" in k}
    assert len(differ) == 1 + 2 * 3
    looks = json.loads((seen.out / "town.json").read_text())["ground_appearance"]
    assert len(looks) == 2 and looks[0] != looks[1] and set(looks[0]["gains_rgb"]) >= {"ROAD", "SIDEWALK", "GRASS"}
    assert json.loads((plain.out / "town.json").read_text())["ground_appearance"] == [{"gains_rgb": {}, "sheen": 0.0}] * 2


def test_existing_output_is_never_overwritten(tmp_path):
    out = tmp_path / "town"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    result = CliRunner().invoke(app, ["synth", "--out", str(out), "--frames", "2"])
    assert result.exit_code == 2 and "not empty" in result.output
    assert (out / "keep.txt").read_text() == "precious" and len(list(out.iterdir())) == 1


@pytest.mark.slow
def test_interrupted_run_leaves_nothing_behind(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = synth_module.render_camera

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(synth_module, "render_camera", failing)
    with pytest.raises(KeyboardInterrupt):
        synthesize(tmp_path / "town", seed=1, frames=5, town_size_m=200)
    assert list(tmp_path.iterdir()) == []
