"""``g2s refine`` / ``g2s demo`` end to end on tiny synthetic towns with the shipped weights."""

import csv
import errno
import hashlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from fusion.cli import app
from fusion.pipeline.demo import DEMO_TOWN_SIZE_M
from fusion.pipeline.refine import FRAME_COLUMNS, RefineConfig, refine
from fusion.viz import RerunRecorder, entity_paths
from fusion.viz.plots import cumulative_share
from localizer.checkpoint import SHIPPED_WEIGHTS
from localizer.registration import Localizer
from sequences.errors import DataError
from sequences.synthetic.synth import synthesize

FRAMES = 24


@pytest.fixture(scope="module")
def town(tiny_town):
    assert tiny_town.frames_per_drive == FRAMES
    return tiny_town


def _drive(summary):
    return summary.drives[0], summary.out / "map" / "orthophoto.tif"


@pytest.fixture(scope="module")
def refined(town, tmp_path_factory):
    drive, ortho = _drive(town)
    out = tmp_path_factory.mktemp("refined") / "out"
    rrd = out.parent / "run.rrd"
    result = refine(drive, ortho, out, None, RefineConfig(keyframe_every=2), recorder=RerunRecorder(save=rrd))
    return result, drive, ortho, rrd


@pytest.mark.slow
def test_refine_writes_the_trajectory_table_csv_plots_and_maps(refined):
    result, _, _, _ = refined
    out = result.out
    for name in (
        "fused.tum",
        "fused.kitti",
        "covariances.npy",
        "frames.csv",
        "measurements.jsonl",
        "similarity_maps.npz",
        "metrics.json",
        "table.txt",
        "config.json",
        "trajectories.png",
        "errors.png",
        "consistency.png",
        "nees.png",
        "similarity.png",
        "fused_wgs84.csv",
        "fused.geojson",
    ):
        assert (out / name).is_file(), name
    assert np.load(out / "covariances.npy").shape == (FRAMES, 3, 3)
    rows = list(csv.DictReader((out / "frames.csv").open()))
    assert len(rows) == FRAMES and tuple(rows[0]) == FRAME_COLUMNS
    keyframes = [int(r["frame"]) for r in rows if r["per_frame_x"]]
    assert keyframes == list(range(0, FRAMES, 2))  # every 2nd frame registered, odometry carries the rest
    maps = np.load(out / "similarity_maps.npz")
    assert maps["maps"].shape[0] == len(keyframes) and list(maps["frames"]) == keyframes
    assert set(result.metrics) == {"odometry", "gps_odometry", "per_frame", "fused"}
    assert result.metrics["per_frame"]["frames"] == len(keyframes) and result.metrics["fused"]["frames"] == FRAMES
    plot = cv2.imread(str(out / "trajectories.png"))
    assert plot is not None and plot.shape[0] > 100 and plot.std() > 5
    assert result.table.splitlines()[0].startswith("row")


@pytest.mark.slow
def test_the_recording_holds_every_entity_and_a_blueprint(refined):
    import rerun.chunk as rc

    result, drive, _, rrd = refined
    paths = set(entity_paths(rrd))
    root = f"/{drive.name}"
    for entity in (
        "camera/image",
        "camera/confidence",
        "satellite/tile",
        "satellite/similarity",
        "satellite/positions",
        "overhead/features",
        "world/trajectory/ground_truth",
        "world/trajectory/gps_prior",
        "world/trajectory/per_frame",
        "world/trajectory/fused",
        "world/covariance/measurement",
        "world/covariance/measurement_core",
        "world/covariance/fused",
        "map/fused",
        "map/trajectory/fused",
        "errors/lateral_m/fused",
        "errors/longitudinal_m/per_frame",
        "errors/yaw_deg/fused",
    ):
        assert f"{root}/{entity}" in paths, entity
    assert rc.RrdReader(str(rrd)).blueprints()  # a method: the bare attribute is always truthy
    assert not rrd.with_name(rrd.name + ".partial").exists()


@pytest.mark.slow
def test_a_frame_of_the_recording_renders_headless(refined, tmp_path):
    _, _, _, rrd = refined
    result = CliRunner().invoke(app, ["view", str(rrd), "--png", str(tmp_path / "frame.png"), "--frame", "4"])
    assert result.exit_code == 0, result.output
    image = cv2.imread(str(tmp_path / "frame.png"))
    assert image is not None and image.shape[1] > 1000 and image.std() > 20


@pytest.mark.slow
def test_a_second_run_registers_nothing_again_and_another_config_is_refused(refined):
    result, drive, ortho, _ = refined
    again = refine(drive, ortho, result.out, None, RefineConfig(keyframe_every=2))
    assert again.registered_now == 0
    np.testing.assert_allclose(again.poses, result.poses, atol=1e-9)
    with pytest.raises(ValueError, match="different refinement"):
        refine(drive, ortho, result.out, None, RefineConfig(keyframe_every=2, robust_kernel="huber"))


@pytest.mark.slow
def test_an_interrupted_run_resumes_without_registering_twice(town, tmp_path):
    drive, ortho = _drive(town)
    config = RefineConfig(odometry="oxts", keyframe_every=3)  # 8 keyframes

    def stop_after_3(step, done, total):
        if step == "register" and done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        refine(drive, ortho, tmp_path / "out", None, config, progress=stop_after_3)
    assert not (tmp_path / "out" / "fused.tum").exists()
    resumed = refine(drive, ortho, tmp_path / "out", None, config)
    assert resumed.registered_now == FRAMES // 3 - 3


@pytest.mark.slow
def test_bad_inputs_name_what_is_wrong(town, tmp_path):
    drive, ortho = _drive(town)
    no_lidar = tmp_path / "no_lidar" / drive.name
    shutil.copytree(drive.parent, no_lidar.parent)
    shutil.rmtree(no_lidar / "velodyne_points")
    with pytest.raises(DataError, match="needs lidar scans"):
        refine(no_lidar, ortho, tmp_path / "a", None, RefineConfig(odometry="kiss-icp"))
    other = synthesize(tmp_path / "other", seed=78, frames=2, drives=1, town_size_m=300)
    with pytest.raises(DataError, match="does not cover the drive"):
        refine(drive, other.out / "map" / "orthophoto.tif", tmp_path / "b", None, RefineConfig(odometry="oxts"))
    uncalibrated = tmp_path / "uncalibrated"
    uncalibrated.mkdir()
    shutil.copy(SHIPPED_WEIGHTS / "checkpoint.pt", uncalibrated / "checkpoint.pt")
    with pytest.raises(FileNotFoundError, match="calibration.json"):
        refine(drive, ortho, tmp_path / "c", uncalibrated, RefineConfig(odometry="oxts"))
    assert not any((tmp_path / name).exists() for name in ("a", "b", "c"))


@pytest.mark.slow
def test_demo_prints_the_table_and_where_it_wrote(town, tmp_path):
    # The demo reuses a town it finds in its folder: the suite's tiny town stands in for a generated one.
    shutil.copytree(town.out, tmp_path / "demo" / f"town_{town.seed}_{FRAMES}_{DEMO_TOWN_SIZE_M:.0f}m")
    args = ["demo", "--out", str(tmp_path / "demo"), "--seed", str(town.seed), "--frames", str(FRAMES)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "fused" in result.output and "gps_odometry" in result.output and "demo took" in result.output
    assert "demo took" in result.output and "(town 0 s" in result.output  # the town was found, not generated
    name = f"{town.seed}_{FRAMES}"
    assert (tmp_path / "demo" / f"demo_{name}.rrd").is_file() and (tmp_path / "demo" / f"refined_{name}" / "fused.tum").is_file()


def test_cumulative_share_counts_frames_within_each_threshold():
    np.testing.assert_allclose(cumulative_share(np.array([-0.5, 1.0, 2.5, 4.0]), np.array([0.0, 1.0, 3.0, 10.0])), [0, 0.5, 0.75, 1.0])


def test_refine_on_the_real_kitti_sample_gives_a_clear_answer(kitti_raw_0001, town, tmp_path):
    # The sample has no satellite imagery here; a map of another place must be named as not covering it.
    _, ortho = _drive(town)
    with pytest.raises(DataError, match="does not cover the drive"):
        refine(kitti_raw_0001, ortho, tmp_path / "out", None, RefineConfig(odometry="oxts"))
    assert not (tmp_path / "out").exists()


def _digests(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()}


def _limit_file_size(max_bytes):
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))

    return limit


@pytest.mark.slow
def test_writes_the_kernel_refuses_leave_the_earlier_results_whole(refined, tmp_path):
    """A second `g2s refine` in a process that may write no file over 4 KB (the kernel refuses the writes, as a
    full disk does): it exits with an error naming the file, and every earlier output is byte for byte intact."""
    result, drive, ortho, _ = refined
    out = tmp_path / "out"
    shutil.copytree(result.out, out)
    before = _digests(out)
    command = [sys.executable, "-m", "fusion.cli", "refine", str(drive), "--map", str(ortho), "--out", str(out), "--every", "2"]
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=300, preexec_fn=_limit_file_size(4096), env={**os.environ, "OMP_NUM_THREADS": "1"}
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "could not write" in done.stderr and str(out) in done.stderr and "File too large" in done.stderr
    assert _digests(out) == before  # nothing lost, nothing half-written, no temporary left


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs (a real file system that fills up), or a skip where mounting is not allowed."""
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount_point)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root); the file-size-limit test stands in")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


@pytest.mark.slow
def test_a_full_disk_and_a_read_only_folder_leave_the_earlier_results_whole(refined, small_disk):
    result, drive, ortho, _ = refined
    out = small_disk / "out"
    shutil.copytree(result.out, out)
    before = _digests(out)
    # Fill the disk to the last byte, unbuffered: a buffered file would flush its unwritten rest on close and
    # raise there (how much is left over depends on how full the copy left the disk).
    with open(small_disk / "filler", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError as e:
            assert e.errno == errno.ENOSPC
    with pytest.raises(OSError, match="could not write") as full:
        refine(drive, ortho, out, None, RefineConfig(keyframe_every=2))
    assert full.value.errno == errno.ENOSPC
    assert _digests(out) == before
    (small_disk / "filler").unlink()
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    with pytest.raises(OSError, match="could not write") as read_only:
        refine(drive, ortho, out, None, RefineConfig(keyframe_every=2))
    assert read_only.value.errno == errno.EROFS
    assert _digests(out) == before


@pytest.mark.slow
def test_per_area_satellite_features_register_every_keyframe_at_a_lattice_point_near_its_prior(town, tmp_path):
    drive, ortho = _drive(town)
    result = refine(drive, ortho, tmp_path / "out", None, RefineConfig(keyframe_every=4, odometry="oxts", satellite_features="per-area"))
    assert len(result.measurements) == FRAMES // 4 and np.all(np.isfinite(result.poses))
    with np.load(tmp_path / "out" / "similarity_maps.npz") as maps:
        centres, frames = maps["tile_centre_en"], maps["frames"]
    cell = Localizer.from_checkpoint(SHIPPED_WEIGHTS).config.geometry.feature_mpp  # the shipped weights' feature cell, metres
    np.testing.assert_allclose(centres / cell, np.round(centres / cell), atol=1e-9)
    with open(tmp_path / "out" / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    priors = np.array([[float(rows[i]["prior_x"]), float(rows[i]["prior_y"])] for i in frames])
    assert np.all(np.abs(centres - priors) <= cell / 2 + 1e-3)
    with pytest.raises(ValueError, match="satellite_features"):
        refine(drive, ortho, tmp_path / "bad", None, RefineConfig(satellite_features="per-block"))


@pytest.mark.slow
def test_the_heading_floor_follows_the_heading_the_registrations_take(refined):
    """``min_heading_sigma_deg=None``: the shipped weights' aligned heading gets a 2-deg floor on the core
    covariance's heading sigma (its calibrated sigma is below a degree), the other headings 5 deg."""
    import json
    import math

    config = RefineConfig()
    assert config.heading_floor_deg("edges") == config.aligned_heading_floor_deg == 2.0
    assert config.heading_floor_deg("regressor") == config.heading_floor_deg("structure") == config.other_heading_floor_deg
    assert RefineConfig(min_heading_sigma_deg=1.5).heading_floor_deg("edges") == 1.5
    result, _, _, _ = refined
    lines = (result.out / "measurements.jsonl").read_text().splitlines()[1:]
    sigmas_deg = [math.degrees(math.sqrt(json.loads(line)["cov_core"][2][2])) for line in lines]
    assert len(sigmas_deg) > 0 and np.allclose(sigmas_deg, config.aligned_heading_floor_deg)


@pytest.mark.slow
def test_a_truncated_cache_entry_is_computed_again(town, tmp_path):
    drive, ortho = _drive(town)
    config = RefineConfig(odometry="oxts", max_frames=4)
    first = refine(drive, ortho, tmp_path / "out", None, config)
    entry = tmp_path / "out" / "registrations" / "frame_000002.npz"
    entry.write_bytes(entry.read_bytes()[:1000])
    odometry = tmp_path / "out" / "odometry.tum"
    odometry.write_bytes(odometry.read_bytes()[:200])
    (tmp_path / "out" / "config.json").unlink()
    again = refine(drive, ortho, tmp_path / "out", None, config)
    assert again.registered_now == 1
    np.testing.assert_allclose(again.poses, first.poses, atol=1e-6)


@pytest.mark.slow
def test_two_logs_refined_jointly_share_one_map_offset_and_know_it_better_than_one(town, drive_copy, tmp_path):
    drive, ortho = _drive(town)
    options = ["--map", str(ortho), "--odometry", "oxts", "--every", "2", "--max-frames", "8", "--map-offset-sigma-m", "2"]
    out = tmp_path / "joint"
    result = CliRunner().invoke(app, ["refine", str(drive), str(drive_copy), "--joint", "--out", str(out), *options])
    assert result.exit_code == 0, result.output
    joint = json.loads((out / "joint.json").read_text())
    assert joint["drives_in_graph"] == 2 and set(joint["inputs"]) == {f"00_{drive.name}", f"01_{drive.name}"}
    for name in joint["inputs"]:
        fused = json.loads((out / name / "metrics.json").read_text())["fused"]
        assert [fused["map_offset_east_m"], fused["map_offset_north_m"]] == pytest.approx(joint["map_offset_m"], abs=1e-9)
        assert (out / name / "fused.tum").is_file()
    config = json.loads((out / f"00_{drive.name}" / "config.json").read_text())
    assert config["joint_with"] == [str(drive_copy)]
    alone = CliRunner().invoke(app, ["refine", str(drive), "--out", str(tmp_path / "alone"), *options])
    assert alone.exit_code == 0, alone.output
    alone_fused = json.loads((tmp_path / "alone" / "metrics.json").read_text())["fused"]
    assert np.sqrt(joint["map_offset_covariance_m2"][0][0]) < 0.9 * alone_fused["map_offset_sd_east_m"]  # two GPS tracks
    one = CliRunner().invoke(app, ["refine", str(drive), "--joint", "--out", str(tmp_path / "one"), *options])
    assert one.exit_code != 0 and "two or more" in one.output and not (tmp_path / "one").exists()
