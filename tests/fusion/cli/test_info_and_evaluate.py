import numpy as np
from typer.testing import CliRunner

from fusion.cli import app
from sequences.kitti_raw import KittiRawLog
from sequences.trajectory_io import poses_to_planar, read_tum_trajectory


def test_info_prints_what_the_log_holds_and_writes_its_trajectory(kitti_raw_0001, tmp_path):
    out = tmp_path / "gt.tum"
    result = CliRunner().invoke(app, ["info", str(kitti_raw_0001), "--trajectory", str(out), "--source", "gt"])
    assert result.exit_code == 0, result.output
    assert "frames         108" in result.output
    assert "lat 49.015003823" in result.output and "image_00, oxts" in result.output
    traj = read_tum_trajectory(out)
    log = KittiRawLog(kitti_raw_0001)
    np.testing.assert_allclose(poses_to_planar(traj.poses)[:, :2], log.ground_truth_poses()[:, :2], atol=1e-6)
    np.testing.assert_allclose(traj.timestamps_s, log.timestamps_s, atol=1e-6)


def test_info_on_a_folder_without_drives_fails_clearly(tmp_path):
    result = CliRunner().invoke(app, ["info", str(tmp_path)])
    assert result.exit_code == 2
    assert "no drive log found" in result.output


def test_evaluate_uses_the_shipped_weights_and_without_them_says_what_to_pass(tmp_path, monkeypatch):
    import localizer.checkpoint

    result = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path), "--out", str(tmp_path / "m.json")])
    assert result.exit_code == 2 and "expected a g2s synth town" in result.output  # the weights loaded; the data is wrong
    monkeypatch.setattr(localizer.checkpoint, "SHIPPED_WEIGHTS", tmp_path / "none")
    result = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path), "--out", str(tmp_path / "m.json")])
    assert result.exit_code == 2 and "--checkpoint" in result.output
    assert not (tmp_path / "m.json").exists()
