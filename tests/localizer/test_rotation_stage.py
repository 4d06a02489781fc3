"""The rotation stage's layouts, residuals and outputs (RotationStageConfig) against hand-computed answers."""

import dataclasses
import math

import pytest
import torch

from localizer.config import cpu_config
from localizer.model import RotationEstimator, rotation_residual, unit_rms
from localizer.rotation_pairs import RotationStageConfig


def _config(**stage):
    cfg = cpu_config()
    geometry = dataclasses.replace(cfg.geometry, satellite_px=64, satellite_mpp=0.5)
    rotation = RotationStageConfig(**stage)
    channels = cfg.rotation_features.out_channels * (2 if rotation.residual == "concat" else 1)
    return dataclasses.replace(
        cfg, geometry=geometry, rotation=rotation, regressor=dataclasses.replace(cfg.regressor, in_channels=channels)
    )


def test_unit_rms_by_hand():
    x = torch.zeros(1, 2, 2, 2)
    x[0, :, 0, 0] = torch.tensor([3.0, 4.0])  # inside the mask: two values, mean square 12.5
    x[0, :, 1, 1] = 100.0  # outside: dropped
    mask = torch.zeros(1, 1, 2, 2)
    mask[0, 0, 0, 0] = 1.0
    out = unit_rms(x, mask)
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor([3.0, 4.0]) / math.sqrt(12.5))
    assert float(out[0, :, 1, 1].abs().max()) == 0.0


def test_an_aligned_pair_gives_a_zero_masked_residual_and_the_papers_does_not():
    g = torch.Generator().manual_seed(0)
    reference = torch.randn(2, 4, 8, 8, generator=g)
    mask = torch.zeros(2, 1, 8, 8)
    mask[:, :, :4] = 1.0
    query = 3.0 * reference * mask  # the same content within the view, at another scale
    assert float(rotation_residual(query, mask, reference, "masked").abs().max()) < 1e-6
    assert float(rotation_residual(query, mask, reference, "paper").abs().max()) > 1e-2  # the unmasked reference's rest
    stacked = rotation_residual(query, mask, reference, "concat")
    assert stacked.shape == (2, 8, 8, 8)
    torch.testing.assert_close(stacked[:, :4], stacked[:, 4:])


def test_yaw_only_stage_outputs_zero_shift_and_its_yaw():
    model = RotationEstimator(_config(layout="aligned", residual="masked", outputs="yaw")).eval()
    assert model.regressor.head[-1].out_features == 1
    q = torch.rand(2, 3, 64, 64)
    mask = torch.ones(2, 1, 64, 64)
    with torch.no_grad():
        units = model(q, mask, q)
    assert units.shape == (2, 3) and float(units[:, :2].abs().max()) == 0.0


def test_the_aligned_layouts_shift_turns_back_into_east_north():
    model = RotationEstimator(_config(layout="aligned", residual="masked"))
    units = torch.tensor([[0.5, 0.0, 0.1]])  # 10 m up the grid's east (across the heading), 1 deg
    # Prior heading 90 deg (north): the aligned grid is north up, so east stays east.
    shift, dyaw = model.to_metric(units, torch.tensor([math.pi / 2]))
    torch.testing.assert_close(shift, torch.tensor([[10.0, 0.0]]), atol=1e-5, rtol=0)
    # Prior heading 0 (east): the grid is turned by -90 deg, its east is the world's south.
    shift, _ = model.to_metric(units, torch.tensor([0.0]))
    torch.testing.assert_close(shift, torch.tensor([[0.0, -10.0]]), atol=1e-5, rtol=0)
    assert float(dyaw[0]) == pytest.approx(math.radians(1.0))
    with pytest.raises(ValueError, match="prior headings"):
        model.to_metric(units)


def test_query_and_reference_share_one_batch_of_batchnorm_statistics():
    """In training the extractor sees query and reference as one batch: its first BatchNorm's running mean moves
    to the mean over both, not to a mix of two separately normalised batches' updates."""
    model = RotationEstimator(_config(layout="north", residual="masked"))
    bn = model.extractor.encoder.stem[0][1]
    bn.momentum = 1.0  # the running mean becomes the last batch's mean
    query, reference = torch.zeros(2, 3, 64, 64), torch.ones(2, 3, 64, 64)
    model.train()(query, torch.ones(2, 1, 64, 64), reference)
    with torch.no_grad():
        conv = model.extractor.encoder.stem[0][0]
        both = conv((torch.cat([query, reference]) - model.extractor.mean) / model.extractor.std)
    torch.testing.assert_close(bn.running_mean, both.mean(dim=(0, 2, 3)), atol=1e-5, rtol=1e-4)


def test_bad_rotation_settings_are_named():
    with pytest.raises(ValueError, match="RotationStageConfig.layout"):
        RotationStageConfig(layout="east")
    with pytest.raises(ValueError, match="RotationStageConfig.residual"):
        RotationStageConfig(residual="sum")
    with pytest.raises(ValueError, match="pair_shift_m"):
        RotationStageConfig(pair_shift_m=-1.0)
    cfg = _config(residual="concat")
    with pytest.raises(ValueError, match="in_channels"):
        RotationEstimator(dataclasses.replace(cfg, regressor=dataclasses.replace(cfg.regressor, in_channels=16)))


@pytest.mark.parametrize(
    ("heading", "layout", "reads_pixels", "rotation_features"),
    [
        ("regressor", "north", False, True),
        ("regressor", "aligned", True, False),
        ("edges", "north", True, False),
        ("structure", "aligned", True, False),
    ],
)
def test_which_headings_need_the_tiles_pixels(heading, layout, reads_pixels, rotation_features):
    """The per-area refine cuts a tile only where the heading reads its pixels; the aligned layout turns the tile, so
    its north-up per-area rotation features are of no use to it."""
    from localizer.model import TranslationEstimator
    from localizer.registration import Localizer

    cfg = dataclasses.replace(_config(layout=layout, residual="masked"), heading=heading)
    localizer = Localizer(cfg, RotationEstimator(cfg), TranslationEstimator(cfg))
    assert localizer.reads_tile_pixels is reads_pixels
    assert localizer.uses_rotation_features is rotation_features
