"""``Localizer``: loading checkpoints and refusing what does not fit, with errors naming the mismatch."""

import dataclasses

import numpy as np
import pytest

from localizer.checkpoint import save_checkpoint
from localizer.config import cpu_config
from localizer.feature_extractor import FeatureExtractorConfig
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.registration import Localizer
from sequences.drive_log import Frame
from sequences.geometry import PlanarPose
from sequences.satellite_map import SatelliteTile, TileGrid


def _config(width: int = 8):
    cfg = cpu_config()
    geometry = dataclasses.replace(cfg.geometry, ground_size_wh=(256, 64), satellite_px=128, satellite_mpp=0.6)
    feats = FeatureExtractorConfig(backbone="small", out_channels=16, small_width=width)
    return dataclasses.replace(cfg, geometry=geometry, rotation_features=feats, translation_features=feats)


def _save(path, config, weights_config=None, stage="translation"):
    wc = weights_config or config
    payload = {"stage": stage, "config": config.to_dict(), "step": 1, "rotation": RotationEstimator(wc).state_dict()}
    if stage == "translation":
        payload["translation"] = TranslationEstimator(wc).state_dict()
    return save_checkpoint(path / "checkpoint.pt", payload)


def _frame(prior: PlanarPose) -> Frame:
    K = np.array([[150.0, 0, 128], [0, 150.0, 32], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0.72], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    image = np.random.default_rng(0).integers(0, 255, (64, 256, 3), dtype=np.uint8)
    return Frame(0, 0.0, image, K, T, 1.65, prior, None)


def _tile(centre, px=128, mpp=0.6):
    return SatelliteTile(np.zeros((px, px, 3), np.uint8), TileGrid(centre, (px, px), mpp))


def test_a_matching_checkpoint_registers_a_frame_on_its_metric_grid(tmp_path):
    _save(tmp_path, _config())
    localizer = Localizer.from_checkpoint(tmp_path)
    prior = PlanarPose(10.0, 20.0, 0.5)
    reg = localizer.register(_frame(prior), _tile((10.0, 20.0)), keep_views=True)
    assert reg.similarity.shape == reg.grid.size_hw and reg.views is not None
    east, north = reg.cell_centres_en()
    assert abs(east[reg.grid.crop_row, reg.grid.crop_col] - 10.0) < 1e-9 and abs(north[reg.grid.crop_row, reg.grid.crop_col] - 20.0) < 1e-9


def test_a_checkpoint_of_another_architecture_is_refused_naming_the_mismatch(tmp_path):
    _save(tmp_path, _config(width=8), weights_config=_config(width=16))
    with pytest.raises(ValueError, match="do not fit the architecture"):
        Localizer.from_checkpoint(tmp_path)
    (tmp_path / "rot").mkdir()
    _save(tmp_path / "rot", _config(), stage="rotation")
    with pytest.raises(ValueError, match="needs a translation-stage run"):
        Localizer.from_checkpoint(tmp_path / "rot")


def test_a_tile_of_the_wrong_size_or_off_the_prior_is_refused(tmp_path):
    _save(tmp_path, _config())
    localizer = Localizer.from_checkpoint(tmp_path)
    prior = PlanarPose(10.0, 20.0, 0.5)
    with pytest.raises(ValueError, match=r"expects 128 px at 0.6 m/px"):
        localizer.register(_frame(prior), _tile((10.0, 20.0), px=256))
    with pytest.raises(ValueError, match="centred 25.0 m from the prior"):
        localizer.register(_frame(prior), _tile((10.0, 45.0)))


def test_a_checkpoint_of_another_version_is_refused(tmp_path):
    import io

    import torch

    buffer = io.BytesIO()
    torch.save({"version": 0, "stage": "translation"}, buffer)
    (tmp_path / "checkpoint.pt").write_bytes(buffer.getvalue())
    with pytest.raises(ValueError, match="checkpoint version 0, this code reads version 1"):
        Localizer.from_checkpoint(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        Localizer.from_checkpoint(tmp_path)


def test_registering_at_a_given_heading_and_the_peak_moving_across_the_road_with_it(tiny_town):
    """The shipped model on a synthetic drive: the map is computed at the heading asked for, and turning that
    heading moves the peak the other way across the road by about the distance of what the camera sees."""
    from fusion.refine import open_map
    from localizer.checkpoint import SHIPPED_WEIGHTS
    from sequences.kitti_raw import KittiRawLog, KittiRawOptions

    localizer = Localizer.from_checkpoint(SHIPPED_WEIGHTS)
    g = localizer.config.geometry
    log = KittiRawLog(tiny_town.drives[0], KittiRawOptions(image_size_wh=tuple(g.ground_size_wh)))
    satellite = open_map(tiny_town.out / "map" / "orthophoto.tif", log)
    levers = []
    for i in range(0, 24, 3):
        frame = log[i]
        truth = frame.ground_truth
        tile = satellite.cut_tile((truth.x_m, truth.y_m), g.satellite_px, g.satellite_mpp)
        own = localizer.register(frame, tile, prior=truth)
        asked = localizer.register(frame, tile, prior=truth, yaw_rad=truth.yaw_rad + 0.05, heading_step_deg=2.0)
        assert asked.yaw_rad == pytest.approx(truth.yaw_rad + 0.05, abs=1e-9)
        assert asked.regressor_pose == own.regressor_pose and own.heading_lever_m is None  # measured on request only
        levers.append(asked.heading_lever_m)
    # The camera sees the ground from about 6 m to the kernel's 20 m half-width ahead and beyond: a lever of
    # roughly 10-20 m (about 15 m on the validation towns), positive (the peak moves against the turn).
    assert 5.0 < float(np.median(levers)) < 30.0


def test_an_export_keeps_the_weights_and_may_change_only_the_heading_settings(tmp_path):
    from localizer.checkpoint import export_weights, load_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    _save(run, _config())
    out = tmp_path / "export"
    export_weights(run, out, half=False, inference={"edge_alignment": {"range_m": 35.0, "min_score": 0.14}})
    a, b = load_checkpoint(run), load_checkpoint(out)
    assert all(np.array_equal(a["translation"][k].numpy(), b["translation"][k].numpy()) for k in a["translation"])
    config = Localizer.from_checkpoint(out).config
    assert (config.edge_alignment.range_m, config.edge_alignment.min_score) == (35.0, 0.14)
    assert config.edge_alignment.step_deg == _config().edge_alignment.step_deg  # the keys not named are the run's
    assert dataclasses.replace(config, edge_alignment=_config().edge_alignment) == _config()
    with pytest.raises(ValueError, match="may change only .*not geometry"):
        export_weights(run, tmp_path / "bad", inference={"geometry": {"satellite_mpp": 0.3}})
    with pytest.raises(ValueError, match="do not make a valid config.*range_m"):
        export_weights(run, tmp_path / "bad", inference={"edge_alignment": {"range_m": -1.0}})
    assert not (tmp_path / "bad").exists()
