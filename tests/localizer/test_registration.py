"""``Localizer``: loading checkpoints and refusing what does not fit, with errors naming the mismatch."""

import dataclasses

import numpy as np
import pytest

from localizer.checkpoint import save_checkpoint
from localizer.config import LocalizerConfig, cpu_config
from localizer.edge_alignment import EdgeAlignmentConfig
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
    with pytest.raises(ValueError, match="checkpoint version 0, this code reads versions 1 and 2"):
        Localizer.from_checkpoint(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        Localizer.from_checkpoint(tmp_path)


@pytest.mark.slow
def test_registering_at_a_given_heading_and_the_peak_moving_across_the_road_with_it(tiny_town):
    """The shipped model on a synthetic drive: the map is computed at the heading asked for, and turning that
    heading moves the peak the other way across the road by about the distance of what the camera sees."""
    from localizer.checkpoint import SHIPPED_WEIGHTS
    from sequences.kitti_raw import KittiRawLog, KittiRawOptions
    from sequences.maps import open_map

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


def test_an_export_keeps_the_weights_and_sets_the_heading_sections_to_the_code_defaults(tmp_path):
    from localizer.checkpoint import INFERENCE_SECTIONS, export_weights, load_checkpoint

    run = tmp_path / "run"
    run.mkdir()
    trained = dataclasses.replace(
        _config(), heading="structure", edge_alignment=dataclasses.replace(_config().edge_alignment, range_m=30.0, sweep="start")
    )
    _save(run, trained)
    out = tmp_path / "export"
    export_weights(run, out, half=False)
    a, b = load_checkpoint(run), load_checkpoint(out)
    assert all(np.array_equal(a["translation"][k].numpy(), b["translation"][k].numpy()) for k in a["translation"])
    config = Localizer.from_checkpoint(out).config
    defaults = LocalizerConfig()
    assert all(getattr(config, name) == getattr(defaults, name) for name in INFERENCE_SECTIONS)
    assert dataclasses.replace(config, **{n: getattr(trained, n) for n in INFERENCE_SECTIONS}) == trained  # the rest: the run's
    export_weights(run, tmp_path / "kept", half=False, keep_run_heading=True)
    assert Localizer.from_checkpoint(tmp_path / "kept").config == trained
    export_weights(run, tmp_path / "tried", half=False, inference_overrides={"edge_alignment": {"min_score": 0.1}})
    tried = Localizer.from_checkpoint(tmp_path / "tried").config.edge_alignment
    assert tried == dataclasses.replace(defaults.edge_alignment, min_score=0.1)
    with pytest.raises(ValueError, match="may change only .*not geometry"):
        export_weights(run, tmp_path / "bad", inference_overrides={"geometry": {"satellite_mpp": 0.3}})
    with pytest.raises(ValueError, match="do not make a valid config.*range_m"):
        export_weights(run, tmp_path / "bad", inference_overrides={"edge_alignment": {"range_m": -1.0}})
    assert not (tmp_path / "bad").exists()


def test_the_shipped_weights_heading_sections_are_the_code_defaults():
    """The code's defaults are the shipped values: nothing but the checkpoint's config knows them otherwise."""
    from localizer.checkpoint import INFERENCE_SECTIONS, SHIPPED_WEIGHTS, load_checkpoint

    shipped = LocalizerConfig.from_dict(load_checkpoint(SHIPPED_WEIGHTS)["config"])
    defaults = LocalizerConfig()
    for name in INFERENCE_SECTIONS:
        assert getattr(shipped, name) == getattr(defaults, name), name


def test_a_format_1_checkpoint_migrates_with_the_defaults_it_was_written_under(tmp_path):
    """Format 1 predates the heading defaults of format 2: a key it lacks meant format 1's default."""
    import torch

    from localizer.checkpoint import CHECKPOINT_VERSION, FORMAT_1_DEFAULTS, load_checkpoint

    run = tmp_path / "old"
    run.mkdir()
    _save(run, _config())
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    config = ckpt["config"]
    del config["heading"]
    for key in FORMAT_1_DEFAULTS["edge_alignment"]:
        del config["edge_alignment"][key]
    ckpt["version"] = 1
    torch.save(ckpt, run / "checkpoint.pt")
    loaded = load_checkpoint(run)
    assert loaded["version"] == CHECKPOINT_VERSION == 2
    migrated = Localizer.from_checkpoint(run).config
    assert migrated.heading == "regressor" != LocalizerConfig().heading
    ea = migrated.edge_alignment
    assert (ea.sweep, ea.gradient_power, ea.fine_range_m, ea.fine_span_deg) == ("start", 1.0, None, None)
    assert {k: getattr(ea, k) for k in FORMAT_1_DEFAULTS["edge_alignment"]} == FORMAT_1_DEFAULTS["edge_alignment"]
    ckpt["version"] = 7
    torch.save(ckpt, run / "checkpoint.pt")
    with pytest.raises(ValueError, match="checkpoint version 7, this code reads versions 1 and 2"):
        load_checkpoint(run)


def test_a_config_written_before_a_key_was_added_keeps_what_its_absence_meant(tmp_path):
    """A format-2 checkpoint of g2s-refine 0.5.0 has no ``fine_search_m``, ``coarse_halvings`` or ``fine_peaks``: it
    loads with every translation searched, no halving and one peak (the alignment it was written with), not the new
    defaults; a config that names them keeps its values."""
    import torch

    from localizer.checkpoint import ADDED_KEYS_DEFAULTS

    run = tmp_path / "v060"
    run.mkdir()
    _save(run, _config())
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    for key in ADDED_KEYS_DEFAULTS["edge_alignment"]:
        del ckpt["config"]["edge_alignment"][key]
    torch.save(ckpt, run / "checkpoint.pt")
    ea = Localizer.from_checkpoint(run).config.edge_alignment
    shipped = EdgeAlignmentConfig()
    assert (
        (ea.fine_search_m, ea.coarse_halvings, ea.fine_peaks)
        == (None, 0, 1)
        != (shipped.fine_search_m, shipped.coarse_halvings, shipped.fine_peaks)
    )
    ckpt["config"]["edge_alignment"].update(fine_search_m=3.0, coarse_halvings=2, fine_peaks=4)
    torch.save(ckpt, run / "checkpoint.pt")
    ea = Localizer.from_checkpoint(run).config.edge_alignment
    assert (ea.fine_search_m, ea.coarse_halvings, ea.fine_peaks) == (3.0, 2, 4)
