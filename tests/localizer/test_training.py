"""Training mechanics on tiny synthetic towns: losses fall, runs resume exactly, no ground truth is read."""

import dataclasses
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from localizer.checkpoint import load_checkpoint
from localizer.config import cpu_config
from localizer.train import train
from sequences.synthetic.synth import synthesize

pytestmark = pytest.mark.slow  # trains networks on synthetic towns


@pytest.fixture(scope="module")
def towns(tmp_path_factory):
    root = tmp_path_factory.mktemp("towns")
    # Two towns (areas) of three short drives each: a batch takes one frame of each drive of one town.
    return [synthesize(root / f"t{s}", seed=s, frames=8, drives=3, town_size_m=400).out for s in (21, 22)]


@pytest.fixture(scope="module")
def towns_without_ground_truth(towns, tmp_path_factory):
    """The same towns with every drive's ground truth (oxts/) deleted: only the noisy prior is left."""
    root = tmp_path_factory.mktemp("no_gt")
    out = []
    for town in towns:
        copy = root / town.name
        shutil.copytree(town, copy)
        for oxts in copy.glob("raw/*/*/oxts"):
            shutil.rmtree(oxts)
        out.append(copy)
    return out


def _config(steps: int, batch: int = 3, every: int = 2, lr: float = 1e-3):
    cfg = cpu_config()
    # A smaller geometry keeps each step well under a second on two cores.
    geometry = dataclasses.replace(cfg.geometry, ground_size_wh=(256, 64), satellite_px=128, satellite_mpp=0.6)
    training = dataclasses.replace(
        cfg.training,
        steps=steps,
        batch_size=batch,
        checkpoint_every=every,
        learning_rate=lr,
        min_negative_distance_m=20.0,  # small towns: 20 m stands in for the paper's 60 m
    )
    prior = dataclasses.replace(cfg.prior, max_shift_m=10.0)
    # The paper's heading (the rotation stage's): the aligned heading would sweep every sample, slow here.
    return dataclasses.replace(cfg, geometry=geometry, training=training, prior=prior, heading="regressor")


@pytest.fixture(scope="module")
def rotation_run(towns_without_ground_truth, tmp_path_factory):
    out = tmp_path_factory.mktemp("rot") / "run"
    return train("rotation", towns_without_ground_truth, out, _config(6)).run_dir


def test_rotation_stage_trains_without_ground_truth_and_writes_its_config(rotation_run):
    ckpt = load_checkpoint(rotation_run)
    assert ckpt["step"] == 6 and len(ckpt["losses"]) == 6 and np.all(np.isfinite(ckpt["losses"]))
    assert (rotation_run / "config.json").is_file()


def test_translation_loss_falls_on_logs_without_ground_truth(towns_without_ground_truth, rotation_run, tmp_path):
    result = train("translation", towns_without_ground_truth, tmp_path / "tr", _config(24, lr=3e-3), rotation_run)
    losses = np.array(result.losses)
    assert losses[-6:].mean() < 0.8 * losses[:6].mean(), losses.round(3)


def test_resumed_run_ends_with_the_same_weights(towns, rotation_run, tmp_path):
    straight = train("translation", towns, tmp_path / "a", _config(4), rotation_run)
    interrupted = tmp_path / "b"

    def kill_after_step_3(step_name, done, total):
        if done == 3:  # step 3 done, last checkpoint at step 2
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train("translation", towns, interrupted, _config(4), rotation_run, progress=kill_after_step_3)
    assert load_checkpoint(interrupted)["step"] == 2
    resumed = train("translation", towns, interrupted, _config(4), rotation_run)
    assert resumed.losses == pytest.approx(straight.losses, abs=1e-6)
    a, b = load_checkpoint(straight.run_dir)["translation"], load_checkpoint(interrupted)["translation"]
    for name in a:
        torch.testing.assert_close(a[name], b[name], atol=1e-6, rtol=0)


def test_a_run_refuses_to_resume_under_another_config(towns, rotation_run, tmp_path):
    train("translation", towns, tmp_path / "run", _config(2), rotation_run)
    with pytest.raises(ValueError, match="different config"):
        train("translation", towns, tmp_path / "run", _config(2, lr=5e-4), rotation_run)


def test_evaluate_produces_the_papers_rows(towns, rotation_run, tmp_path):
    from localizer.evaluate import ROWS, evaluate, format_table

    run = train("translation", towns, tmp_path / "tr", _config(2), rotation_run).run_dir
    rows = evaluate(towns[:1], run, max_frames=3)
    assert tuple(rows) == ROWS
    for m in rows.values():
        assert m["frames"] == 3 and 0.0 <= m["lateral_within_5m"] <= 1.0
    # The prior row is the prior's own error: its heading error is what the noisy compass gave.
    assert rows["prior"]["yaw_mean_deg"] > 0
    assert "baseline_raw_ncc" in format_table(rows)


def test_translation_refuses_a_rotation_stage_of_another_geometry(towns, rotation_run, tmp_path):
    cfg = _config(2)
    other = dataclasses.replace(cfg, geometry=dataclasses.replace(cfg.geometry, satellite_mpp=0.5))
    with pytest.raises(ValueError, match="another 'geometry'"):
        train("translation", towns, tmp_path / "tr", other, rotation_run)


def test_a_finished_run_goes_on_when_given_more_steps(towns, rotation_run, tmp_path):
    first = train("translation", towns, tmp_path / "run", _config(2), rotation_run)
    longer = train("translation", towns, tmp_path / "run", _config(4), rotation_run)
    assert len(longer.losses) == 4 and longer.losses[:2] == first.losses
    assert load_checkpoint(tmp_path / "run")["step"] == 4


@pytest.mark.parametrize("stage", ["rotation", "translation"])
def test_two_processes_under_torchrun_train_what_one_process_averaging_two_batches_trains(stage, towns, rotation_run, tmp_path):
    """DDP (gloo, two CPU processes, each its own shard of the schedule) against one process taking the same two
    batches per step (``accumulate_batches = 2``): the same losses and the same final weights and statistics."""
    cfg = _config(3, batch=3)
    one = dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, accumulate_batches=2))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as each torchrun process below: the same order of every float reduction
    try:
        single = train(stage, towns, tmp_path / "one", one, rotation_run if stage == "translation" else None)
    finally:
        torch.set_num_threads(threads)
    cfg.save(tmp_path / "config.json")
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "fusion.cli",
        "train",
        stage,
        "--data",
        str(towns[0]),
        "--data",
        str(towns[1]),
        "--out",
        str(tmp_path / "two"),
        "--config",
        str(tmp_path / "config.json"),
    ]
    if stage == "translation":
        command += ["--rotation", str(rotation_run)]
    done = subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    two = load_checkpoint(tmp_path / "two")
    assert two["step"] == 3
    assert two["losses"] == pytest.approx(single.losses, abs=1e-5)
    a, b = load_checkpoint(single.run_dir)[stage], two[stage]
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(b[name], a[name], atol=1e-5, rtol=1e-4, msg=lambda m, name=name: f"{name}: {m}")
    # The schedule really was split: one process taking one batch per step trains something else.
    alone = train(stage, towns, tmp_path / "alone", cfg, rotation_run if stage == "translation" else None)
    assert alone.losses[1:] != pytest.approx(single.losses[1:], abs=1e-5)


def test_translation_trains_at_the_structure_heading_without_the_rotation_stage(
    towns_without_ground_truth, rotation_run, tmp_path, monkeypatch
):
    """With ``heading = "structure"`` each translation step takes its headings from the edge orientations of its
    own ground images and tiles (no ground truth: the logs have none), and never runs the rotation regressor."""
    import localizer.train as train_module
    from localizer.model import RotationEstimator

    calls = []
    real = train_module.structure_heading_batch

    def counting(ground, K, T_cam_body, body_height_m, prior_yaw_rad, satellite, *rest):
        yaw = real(ground, K, T_cam_body, body_height_m, prior_yaw_rad, satellite, *rest)
        calls.append((ground.shape[0], float((yaw - prior_yaw_rad).abs().max())))
        return yaw

    def no_regressor(*_args, **_kwargs):
        raise AssertionError("the rotation stage ran")

    monkeypatch.setattr(train_module, "structure_heading_batch", counting)
    monkeypatch.setattr(RotationEstimator, "forward_ground", no_regressor)
    config = dataclasses.replace(_config(4), heading="structure")
    result = train("translation", towns_without_ground_truth, tmp_path / "tr", config, rotation_run)
    assert len(calls) == 4 and all(b == 3 for b, _ in calls)
    assert all(turn <= np.radians(config.prior.max_yaw_deg) + 1e-6 for _, turn in calls)
    assert any(turn > 0 for _, turn in calls)  # the headings are the estimate's, not the prior's
    assert load_checkpoint(result.run_dir)["config"]["heading"] == "structure" and np.all(np.isfinite(result.losses))


def test_tile_offsets_stay_within_their_ranges_and_follow_the_seed():
    from localizer.train import tile_offsets

    cfg = _config(2)
    off = dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, tile_offset_m=4.0, tile_offset_yaw_deg=5.0))
    a = tile_offsets(500, off, torch.Generator().manual_seed(7))
    assert a.shape == (500, 3)
    assert np.abs(a[:, :2]).max() <= 4.0 and np.abs(a[:, :2]).max() > 3.9
    assert np.abs(a[:, 2]).max() <= np.radians(5.0) and np.abs(a[:, 2]).max() > np.radians(4.9)
    np.testing.assert_array_equal(a, tile_offsets(500, off, torch.Generator().manual_seed(7)))
    assert not np.array_equal(a, tile_offsets(500, off, torch.Generator().manual_seed(8)))
    assert not tile_offsets(5, cfg, torch.Generator().manual_seed(7)).any()
    with pytest.raises(ValueError, match="tile_offset_m"):
        dataclasses.replace(cfg.training, tile_offset_m=-1.0)


def test_label_cells_by_hand():
    from localizer.correlation import CorrelationGrid
    from localizer.train import label_cells

    grid = CorrelationGrid((41, 41), crop_row=20, crop_col=20, metres_per_cell=0.8)
    # Tile 3.2 m east and 1.6 m south of its label: the label is 3.2 m west and 1.6 m north of the tile's centre.
    cells = label_cells(grid, np.array([[3.2, -1.6, 0.1], [0.0, 0.0, 0.0]]))
    torch.testing.assert_close(cells, torch.tensor([[18.0, 16.0], [20.0, 20.0]]))


def test_offset_tiles_keep_the_lambda_window_on_the_label(towns_without_ground_truth, rotation_run, tmp_path, monkeypatch):
    """With ``tile_offset_m`` each training tile (and query heading) is off the frame's noisy label, and the
    lambda term's window is centred where that label lies in the similarity map, not on the tile's centre."""
    import localizer.data as data_module
    import localizer.train as train_module
    from localizer.model import correlation_grid

    samples, labels = [], []
    real_sample, real_loss = data_module.frame_to_sample, train_module.translation_loss

    def recording_sample(frame, *args, **kwargs):
        s = real_sample(frame, *args, **kwargs)
        samples.append((frame.prior.as_array(), s.prior.numpy().astype(np.float64)))
        return s

    def recording_loss(similarity, label_rc, *args, **kwargs):
        labels.append(label_rc.clone())
        return real_loss(similarity, label_rc, *args, **kwargs)

    monkeypatch.setattr(data_module, "frame_to_sample", recording_sample)
    monkeypatch.setattr(train_module, "translation_loss", recording_loss)
    cfg = _config(2)
    cfg = dataclasses.replace(
        cfg, training=dataclasses.replace(cfg.training, tile_offset_m=4.0, tile_offset_yaw_deg=5.0, lambda_weight=1.0)
    )
    result = train("translation", towns_without_ground_truth, tmp_path / "tr", cfg, rotation_run)
    assert np.all(np.isfinite(result.losses)) and len(labels) == 2 and len(samples) == 2 * 3
    grid = correlation_grid(cfg.geometry)
    rc = torch.cat(labels)
    east, north = grid.cell_to_offset_m(rc[:, 0], rc[:, 1])
    for (label, prior), e, n in zip(samples, east.tolist(), north.tolist()):
        offset = prior - label
        offset[2] = np.remainder(offset[2] + np.pi, 2 * np.pi) - np.pi
        assert np.all(np.abs(offset[:2]) <= 4.0 + 1e-4) and abs(offset[2]) <= np.radians(5.0) + 1e-6
        assert np.abs(offset).max() > 0.01
        # The label's place in the similarity map (float32 cells) is the label itself.
        np.testing.assert_allclose(prior[:2] + [e, n], label[:2], atol=1e-3)
