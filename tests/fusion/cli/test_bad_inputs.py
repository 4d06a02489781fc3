"""The bad inputs a new user meets: each is one line naming the file, frame or field, a non-zero exit, no traceback,
and nothing half-written; each is caught before any long work starts."""

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

import fusion.cli.commands as cli_app
from fusion.cli import app
from fusion.measurement_io import MeasurementRecord, write_measurements
from sequences.local_frame import LocalFrame, write_local_frame
from sequences.trajectory_io import planar_to_poses, write_tum_trajectory


def _run(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def _refused(result, *fragments: str, code: int = 2) -> None:
    """Exit ``code``, every fragment in the output, no traceback."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.output, (fragment, result.output)


def _ortho(tiny_town):
    return tiny_town.out / "map" / "orthophoto.tif"


def test_version_names_the_package():
    from fusion import __version__

    result = _run("--version")
    assert result.exit_code == 0 and result.output.strip() == f"g2s-refine {__version__}"


def test_a_missing_image_in_the_middle_of_a_drive_is_named(drive_copy):
    (drive_copy / "image_02" / "data" / "0000000005.png").unlink()
    _refused(_run("info", drive_copy), "0000000005.png", "missing: frame 5")


def test_image_and_oxts_counts_that_differ_are_refused(drive_copy):
    extra = drive_copy / "oxts" / "data" / "0000000024.txt"
    shutil.copy(drive_copy / "oxts" / "data" / "0000000023.txt", extra)
    _refused(_run("info", drive_copy), "oxts/data", "25 OXTS records for 24 camera images")
    extra.unlink()
    (drive_copy / "image_02" / "data" / "0000000023.png").unlink()  # the last image: no gap, one image fewer
    _refused(_run("info", drive_copy), "24 OXTS records for 23 camera images")


def test_timestamps_that_do_not_match_the_frames_are_refused(drive_copy):
    stamps = drive_copy / "image_02" / "timestamps.txt"
    stamps.write_text("\n".join(stamps.read_text().splitlines()[:-1]) + "\n")
    _refused(_run("info", drive_copy), "timestamps.txt", "23 timestamps for 24 frames")


def test_a_truncated_geotiff_fails_before_anything_is_written(tiny_town, tmp_path):
    truncated = tmp_path / "map.tif"
    truncated.write_bytes(_ortho(tiny_town).read_bytes()[:300_000])
    rrd = tmp_path / "rec" / "r.rrd"
    args = ["refine", tiny_town.drives[0], "--map", truncated, "--out", tmp_path / "out", "--odometry", "oxts", "--rrd", rrd]
    _refused(_run(*args), "map.tif", "truncated")
    assert not (tmp_path / "out").exists() and not (tmp_path / "rec").exists()  # no recording was started either


def test_options_out_of_range_are_named_before_any_work(tiny_town, tmp_path):
    drive, ortho = tiny_town.drives[0], _ortho(tiny_town)
    _refused(_run("refine", drive, "--map", ortho, "--out", tmp_path / "o", "--max-frames", "0"), "--max-frames")
    _refused(_run("refine", drive, "--map", ortho, "--out", tmp_path / "o", "--prior", "bogus"), "--prior", "bogus")
    _refused(_run("refine", drive, "--map", ortho, "--out", tmp_path / "o", "--robust", "cauchi"), "--robust", "cauchi")
    _refused(_run("refine", drive, "--map", ortho, "--out", tmp_path / "o", "--odometry", tmp_path / "none.txt"), "--odometry", "none.txt")
    _refused(_run("fuse", "--odometry", "a.txt", "--measurements", "m.jsonl", "--out", tmp_path / "f", "--solver", "isam3"), "--solver")
    gt = tmp_path / "gt.txt"
    for rate in ("1.5", "-0.1"):
        _refused(_run("simulate-registrations", "--gt", gt, "--out", tmp_path / "m.jsonl", "--outlier-rate", rate), "--outlier-rate")
    assert not (tmp_path / "o").exists() and not (tmp_path / "m.jsonl").exists()


def test_a_bad_odometry_file_fails_before_any_frame_is_registered(tiny_town, tmp_path):
    short = tmp_path / "odometry.tum"
    write_tum_trajectory(short, planar_to_poses(np.zeros((5, 3))), np.arange(5) * 0.1)
    _refused(
        _run("refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "out", "--odometry", short),
        "odometry.tum",
        "5 poses for the log's 24 refined frames",
    )
    garbled = tmp_path / "garbled.tum"
    garbled.write_text("0.0 1 2 3\n")
    _refused(
        _run("refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "out", "--odometry", garbled),
        "garbled.tum, line 1",
    )
    assert not (tmp_path / "out").exists()


def test_simulate_registrations_names_a_missing_or_malformed_ground_truth(tmp_path):
    _refused(_run("simulate-registrations", "--gt", tmp_path / "none.txt", "--out", tmp_path / "m.jsonl"), "none.txt")
    bad = tmp_path / "gt.txt"
    bad.write_text("1 2 3\n")
    _refused(_run("simulate-registrations", "--gt", bad, "--out", tmp_path / "m.jsonl"), "gt.txt, line 1", "expected 12 numbers")
    assert not (tmp_path / "m.jsonl").exists()


def _fuse_inputs(tmp_path, n: int = 20):
    """A straight 20-pose odometry (TUM) and a measurement per pose, both in the local frame at (48.2, 16.37)."""
    poses = np.stack([np.arange(n) * 1.0, np.zeros(n), np.zeros(n)], axis=1)
    times = np.arange(n) * 0.1
    odometry = write_tum_trajectory(tmp_path / "odometry.tum", planar_to_poses(poses), times)
    cov = np.diag([1.0, 1.0, 0.01])
    records = [MeasurementRecord(i, float(times[i]), poses[i], cov) for i in range(n)]
    return odometry, records


def test_measurement_files_with_duplicate_or_non_integer_frames_are_refused(tmp_path):
    odometry, records = _fuse_inputs(tmp_path)
    m = tmp_path / "m.jsonl"
    write_measurements(m, records + [records[3]])
    _refused(
        _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out"),
        "m.jsonl, line 21",
        "frame 3 appears twice (first on line 4)",
    )
    lines = m.read_text().splitlines()[:20]
    obj = json.loads(lines[2])
    for bad in (2.5, "2", -1, True):
        obj["frame"] = bad
        m.write_text("\n".join(lines[:2] + [json.dumps(obj)] + lines[3:]) + "\n")
        _refused(
            _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out"),
            "m.jsonl, line 3",
            "'frame' must be a non-negative integer",
        )
    assert not (tmp_path / "out").exists()


def test_measurements_in_another_local_frame_than_the_odometry_are_refused(tmp_path):
    odometry, records = _fuse_inputs(tmp_path)
    m = tmp_path / "m.jsonl"
    write_measurements(m, records, (48.2, 16.37))
    write_local_frame(tmp_path / "odometry.local_frame.json", LocalFrame(48.3, 16.37))
    _refused(
        _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out"), "m.jsonl", "odometry.tum", "same local frame"
    )
    assert not (tmp_path / "out").exists()
    write_local_frame(tmp_path / "odometry.local_frame.json", LocalFrame(48.2, 16.37))
    result = _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "out" / "local_frame.json").read_text())
    assert (written["origin_lat_deg"], written["origin_lon_deg"]) == (48.2, 16.37)
    config = json.loads((tmp_path / "out" / "config.json").read_text())  # the run folder holds its effective config
    assert (config["graph"]["robust_kernel"], config["solver"]) == ("gnc", "lm")


def test_isam2_with_gnc_is_refused_before_anything_is_read(tmp_path):
    _refused(
        _run(
            "fuse",
            "--odometry",
            tmp_path / "a.tum",
            "--measurements",
            tmp_path / "m.jsonl",
            "--out",
            tmp_path / "out",
            "--solver",
            "isam2",
            "--robust",
            "gnc",
        ),
        "GNC is a batch method",
    )


def test_view_names_an_out_of_range_frame_and_a_truncated_recording(tmp_path):
    import rerun as rr

    rrd = tmp_path / "r.rrd"
    stream = rr.RecordingStream("test")
    stream.save(str(rrd))
    for i in range(3):
        stream.set_time("frame", sequence=i)
        stream.log("log/camera/image", rr.Image(np.zeros((4, 4, 3), np.uint8)))
    stream.flush()
    del stream
    _refused(_run("view", rrd, "--png", tmp_path / "f.png", "--frame", "7"), "frame 7 is not in the recording (its frames: 0 to 2)")
    truncated = tmp_path / "t.rrd"
    truncated.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    _refused(_run("view", truncated, "--png", tmp_path / "f.png", "--frame", "1"), "t.rrd", "not a readable rerun recording")
    assert not (tmp_path / "f.png").exists()
    assert _run("view", rrd, "--png", tmp_path / "f.png", "--frame", "2").exit_code == 0 and (tmp_path / "f.png").is_file()


def test_calibrate_never_overwrites_a_calibration_without_force(tmp_path, monkeypatch):
    import fusion.calibration as calibration
    from localizer.checkpoint import SHIPPED_WEIGHTS

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(SHIPPED_WEIGHTS / "checkpoint.pt", run)
    shutil.copy(SHIPPED_WEIGHTS / "calibration.json", run)
    before = (run / "calibration.json").read_bytes()
    fitted = calibration.load_calibration(run)
    calls = []
    monkeypatch.setattr(calibration, "calibrate_checkpoint", lambda *a, **k: calls.append(a) or fitted)
    _refused(_run("calibrate", "--data", tmp_path, "--checkpoint", run), "calibration.json", "--force")
    assert not calls and (run / "calibration.json").read_bytes() == before  # refused before any frame was registered
    for n in (1, 2):
        result = _run("calibrate", "--data", tmp_path, "--checkpoint", run, "--force")
        assert result.exit_code == 0, result.output
        assert (run / f"calibration.previous.{n}.json").read_bytes() == before
    assert len(calls) == 2


@pytest.mark.slow
def test_ctrl_c_during_refine_says_what_is_cached_and_a_rerun_resumes(tiny_town, tmp_path, monkeypatch):
    def interrupt_after_3(step, done, total):
        if step == "register" and done == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli_app, "progress_reporter", lambda: interrupt_after_3)
    out = tmp_path / "out"
    args = ["refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", out, "--odometry", "oxts", "--max-frames", "6"]
    _refused(_run(*args), "interrupted: 3 registrations are cached", "run the same command again", code=130)
    monkeypatch.setattr(cli_app, "progress_reporter", lambda: None)
    # The corrected rerun (another robust kernel) into the same folder keeps the three registrations.
    result = _run(*args, "--robust", "cauchy")
    assert result.exit_code == 0, result.output
    assert "registered 3 frames now, 3 from the cache" in result.output


@pytest.mark.slow
def test_a_refused_out_names_the_key_that_differs_and_config_files_are_read(tiny_town, tmp_path):
    out = tmp_path / "out"
    base = ["refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", out, "--odometry", "oxts", "--max-frames", "4"]
    assert _run(*base).exit_code == 0
    stored = json.loads((out / "config.json").read_text())
    assert {"refine", "graph", "measurement", "localizer", "g2s_version"} <= set(stored)
    _refused(_run(*base, "--robust", "huber"), "refine.robust_kernel: 'gnc' in the folder, 'huber' now")
    # The same run from its own config file; an option given on the command line overrides the file.
    config = tmp_path / "refine.json"
    config.write_text(json.dumps({"odometry": "oxts", "max_frames": 4, "robust_kernel": "cauchy"}))
    result = _run(
        "refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "b", "--config", config, "--robust", "huber"
    )
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "b" / "config.json").read_text())["refine"]
    assert (written["odometry"], written["max_frames"], written["robust_kernel"]) == ("oxts", 4, "huber")
    result = _run("refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "c", "--config", out / "config.json")
    assert result.exit_code == 0 and "registered 0 frames now" not in result.output
    assert json.loads((tmp_path / "c" / "config.json").read_text())["refine"] == stored["refine"]
    config.write_text(json.dumps({"robust_kernal": "cauchy"}))
    _refused(
        _run("refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "d", "--config", config),
        "refine.json",
        "robust_kernal",
    )


def test_fuse_never_overwrites_another_runs_results_and_isam2_takes_its_own_default_kernel(tmp_path):
    odometry, records = _fuse_inputs(tmp_path)
    m = write_measurements(tmp_path / "m.jsonl", records)
    assert _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out").exit_code == 0
    before = (tmp_path / "out" / "fused.tum").read_bytes()
    _refused(
        _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out", "--robust", "huber"),
        "graph.robust_kernel: 'gnc' in the folder, 'huber' now",
    )
    assert (tmp_path / "out" / "fused.tum").read_bytes() == before
    assert _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "out").exit_code == 0  # the same run again
    result = _run("fuse", "--odometry", odometry, "--measurements", m, "--out", tmp_path / "inc", "--solver", "isam2")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "inc" / "config.json").read_text())["graph"]["robust_kernel"] == "cauchy"


def test_config_files_of_the_wrong_types_are_named(tiny_town, tmp_path):
    config = tmp_path / "refine.json"
    for bad, fragment in (
        ({"use_gps": "no"}, "RefineConfig.use_gps: 'no'; expected true or false"),
        ({"keyframe_every": 1.5}, "keyframe_every: 1.5; expected an integer"),
        ({"odometry_noise": 5}, "RefineConfig.odometry_noise: expected a JSON object"),
    ):
        config.write_text(json.dumps(bad))
        _refused(
            _run("refine", tiny_town.drives[0], "--map", _ortho(tiny_town), "--out", tmp_path / "o", "--config", config),
            "refine.json",
            fragment,
        )
    config.write_text("[1, 2]")
    _refused(
        _run("train", "translation", "--data", tmp_path, "--out", tmp_path / "run", "--config", config),
        "refine.json",
        "expected a JSON object",
    )
    config.write_text(json.dumps({"geometry": {"satellite_px": "big"}}))
    _refused(
        _run("train", "rotation", "--data", tmp_path, "--out", tmp_path / "run", "--config", config),
        "LocalizerConfig.geometry.satellite_px: 'big'; expected an integer",
    )
    _refused(
        _run("train", "rotation", "--data", tmp_path, "--out", tmp_path / "run", "--config", config, "--preset", "paper"),
        "--preset and --config",
    )
    assert not (tmp_path / "o").exists() and not (tmp_path / "run").exists()


def test_kitti_protocol_inputs_are_named_before_any_registration(real_kitti_layout, tmp_path):
    out = tmp_path / "m.json"
    _refused(
        _run("evaluate", "--data", real_kitti_layout, "--split", "test3_files.txt", "--out", out), "test3_files.txt", "split file not found"
    )
    (real_kitti_layout / "test2_files.txt").unlink()
    _refused(_run("evaluate", "--data", real_kitti_layout, "--split", "test2", "--out", out), "no 'test2' split file: looked for")
    _refused(
        _run("evaluate", "--data", real_kitti_layout, "--data", real_kitti_layout, "--split", "test1", "--out", out),
        "--split names the frames of one KITTI root; 2 --data folders given",
    )
    # The real train file lists only frames whose drives are not here but 2011_09_26_drive_0001_sync, whose tiles are gone.
    shutil.rmtree(real_kitti_layout / "satmap" / "2011_09_26")
    _refused(_run("evaluate", "--data", real_kitti_layout, "--split", "train", "--out", out), "train_files.txt", "none of its 19655 lines")
    _refused(_run("train", "rotation", "--data", real_kitti_layout, "--split", "train", "--out", tmp_path / "run"), "no frame of")
    assert not out.exists() and not (tmp_path / "run").exists()
