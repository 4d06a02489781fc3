"""Where training priors come from: the logs' noisy GPS, or the papers' uniform offsets drawn anew for every sample."""

import dataclasses
import json

import numpy as np
import pytest

from localizer.config import cpu_config
from localizer.data import open_split
from localizer.metrics import heading_frame_errors
from localizer.train import _training_index, sample_prior_offsets, train, training_prior
from sequences.cross_view import camera_offset_body_m, read_split_file, resolve_split


def test_training_draws_its_priors_per_sample_by_default_on_the_real_layout(real_kitti_layout, tiny_town):
    config = cpu_config()
    assert config.training.prior_source == "auto"
    assert training_prior(config, [real_kitti_layout]) == "uniform-per-sample"  # KITTI: RTK poses only
    assert training_prior(config, [tiny_town.out]) == "file"  # a town's drives carry their noisy GPS
    shipped_like = dataclasses.replace(config, training=dataclasses.replace(config.training, tile_offset_m=20.0))
    with pytest.raises(ValueError, match="uniform-per-sample.*tile_offset_m.*or train with --prior file"):
        training_prior(shipped_like, [real_kitti_layout])
    fixed = dataclasses.replace(config, training=dataclasses.replace(config.training, prior_source="uniform-fixed"))
    assert training_prior(fixed, [real_kitti_layout]) == "uniform-fixed"


def test_per_sample_offsets_follow_the_seed_and_the_slot_and_fill_their_range():
    a, b = sample_prior_offsets(8, 2022, 5), sample_prior_offsets(8, 2022, 5)
    assert np.array_equal(a, b)  # a resumed run draws the same
    assert not np.allclose(a, sample_prior_offsets(8, 2022, 6)) and not np.allclose(a, sample_prior_offsets(8, 7, 5))
    many = np.concatenate([sample_prior_offsets(8, 2022, s) for s in range(200)])
    assert np.abs(many).max() <= 1.0 and np.abs(many).mean(axis=0) == pytest.approx([0.5] * 3, abs=0.03)


def test_a_frame_gets_a_new_prior_for_every_sample_within_the_range_of_its_truth(real_kitti_layout):
    config = cpu_config()
    g = config.geometry
    root = real_kitti_layout
    index = _training_index(config, [root], resolve_split("train", root), "uniform-per-sample", g.satellite_px)
    train_lines = [e for e in read_split_file(resolve_split("train", root)) if e.drive == "2011_09_26_drive_0001_sync"]
    assert [index.logs[k].log.image_path(i).stem for k, i in index.entries] == [e.frame for e in train_lines]  # in order
    item = index.logs[index.entries[3][0]]
    truth = item.log.ground_truth_poses()[index.entries[3][1]]
    camera = camera_offset_body_m(item.log.calibration.T_cam_body)
    priors = []
    for slot in range(4):
        u = sample_prior_offsets(1, config.training.seed, slot)[0]
        s = index.sample(3, g, protocol_offsets=tuple(u), prior_range=(20.0, 10.0))
        priors.append(s.prior.numpy().astype(float))
        errors = heading_frame_errors(priors[-1][None], truth[None], camera)
        expected = -np.array([20.0 * u[0], 20.0 * u[1], 10.0 * u[2]])
        got = [errors["longitudinal_m"][0], errors["lateral_m"][0], errors["yaw_deg"][0]]
        assert got == pytest.approx(expected, abs=2e-3)  # float32 samples
    assert len({tuple(np.round(p, 3)) for p in priors}) == 4
    # The batch-separating positions are the frames' GPS-like priors, metres from the truth, not +-20 m ones.
    k, i = index.entries[3]
    assert np.hypot(*(index.positions[3] - truth[:2])) < 12.0
    assert open_split(root, resolve_split("train", root), g, prior="gps").entries[3][:2] == (k, i)


@pytest.mark.slow
def test_a_run_on_a_split_records_its_split_and_prior_mode(tiny_kitti_root, tmp_path):
    cfg = cpu_config()
    geometry = dataclasses.replace(cfg.geometry, ground_size_wh=(256, 64), satellite_px=128, satellite_mpp=0.6)
    training = dataclasses.replace(cfg.training, steps=2, batch_size=2, checkpoint_every=2, min_negative_distance_m=5.0)
    cfg = dataclasses.replace(cfg, geometry=geometry, training=training, heading="regressor")
    split = resolve_split("train", tiny_kitti_root.out)
    result = train("rotation", [tiny_kitti_root.out], tmp_path / "rot", cfg, split=split)
    written = json.loads((result.run_dir / "config.json").read_text())
    assert written["prior"] == "uniform-per-sample" and written["split"] == str(split)
    assert len(result.losses) == 2
    with pytest.raises(ValueError, match="different config"):
        train("rotation", [tiny_kitti_root.out], tmp_path / "rot", cfg, split=resolve_split("test2", tiny_kitti_root.out))
