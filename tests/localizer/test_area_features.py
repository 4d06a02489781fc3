"""Satellite features once per map area: the same features, cell for cell, as cutting each frame's tile."""

import dataclasses

import numpy as np
import pytest
import torch

from localizer.area_features import AreaFeatures
from localizer.checkpoint import save_checkpoint
from localizer.config import cpu_config
from localizer.feature_extractor import FeatureExtractorConfig
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.registration import Localizer
from sequences.drive_log import Frame
from sequences.geometry import PlanarPose
from sequences.local_frame import LocalFrame
from sequences.satellite_map import SatelliteMap, SatelliteTile, TileGrid

MPP = 0.6


class IndexedMap(SatelliteMap):
    """An endless map whose every pixel's colour is a function of its integer position: any misalignment shows."""

    name = "indexed"
    local_frame = LocalFrame(48.0, 16.0)

    def cut_tile(self, centre_en, size_px, metres_per_pixel, allow_outside=False):
        grid = TileGrid((float(centre_en[0]), float(centre_en[1])), (size_px, size_px), metres_per_pixel)
        cols, rows = np.meshgrid(np.arange(size_px), np.arange(size_px))
        east, north = grid.pixel_to_en(cols, rows)
        gx, gy = np.round(east / metres_per_pixel - 0.5).astype(int), np.round(-north / metres_per_pixel - 0.5).astype(int)
        image = np.stack([(gx * 7 + gy * 13) % 251, (gx * gx + 3 * gy) % 241, (gx * gy) % 239], axis=-1)
        return SatelliteTile(image.astype(np.uint8), grid)

    def covers(self, grid):
        return True


def _geometry():
    return dataclasses.replace(cpu_config().geometry, ground_size_wh=(256, 64), satellite_px=128, satellite_mpp=MPP)


def pooled(image: torch.Tensor) -> torch.Tensor:
    """A stride-4 'extractor' that sees only its own cell: any shift of the lattice changes its output."""
    return torch.nn.functional.avg_pool2d(image, 4)


@pytest.mark.parametrize("centre", [(0.0, 0.0), (13.7, -4.1), (-61.3, 88.8), (150.2, 149.9)])
def test_area_features_equal_the_features_of_the_tile_cut_at_the_snapped_centre(centre):
    g, m = _geometry(), IndexedMap()
    area = AreaFeatures(pooled, pooled, m, g, block_cells=40, margin_cells=2)
    features = area.tile(centre)
    snapped = area.snap(centre)
    assert max(abs(snapped[0] - centre[0]), abs(snapped[1] - centre[1])) <= g.feature_mpp / 2 + 1e-9
    tile = m.cut_tile(snapped, g.satellite_px, g.satellite_mpp)
    expected = pooled(torch.from_numpy(tile.image).permute(2, 0, 1)[None].float() / 255.0)
    assert features.centre_en == snapped
    assert features.translation.shape == expected.shape == (1, 3, g.feature_cells, g.feature_cells)
    assert torch.equal(features.translation, expected) and torch.equal(features.rotation, expected)


def test_a_drive_computes_each_block_once():
    g = _geometry()
    calls = []

    def counting(image):
        calls.append(image.shape[-1])
        return pooled(image)

    area = AreaFeatures(counting, counting, IndexedMap(), g, block_cells=64, margin_cells=4)
    for k in range(100):  # 100 frames, a metre apart, along a diagonal: a few blocks, not 100 tiles
        area.tile((k * 0.7, -k * 0.7))
    assert area.blocks_computed == len(calls) <= 2 * 6
    assert set(calls) == {(64 + 2 * 4) * 4}


def _localizer(tmp_path):
    cfg = cpu_config()
    feats = FeatureExtractorConfig(backbone="small", out_channels=16, small_width=8)
    # The rotation stage's heading: it reads the features alone, which is what per-area features serve.
    cfg = dataclasses.replace(cfg, geometry=_geometry(), rotation_features=feats, translation_features=feats, heading="regressor")
    torch.manual_seed(0)
    save_checkpoint(
        tmp_path / "checkpoint.pt",
        {
            "stage": "translation",
            "config": cfg.to_dict(),
            "step": 1,
            "rotation": RotationEstimator(cfg).state_dict(),
            "translation": TranslationEstimator(cfg).state_dict(),
        },
    )
    return Localizer.from_checkpoint(tmp_path)


def test_registering_with_area_features_gives_the_registration_against_the_snapped_tile(tmp_path):
    localizer = _localizer(tmp_path)
    sixteen = lambda image: pooled(image).repeat(1, 6, 1, 1)[:, :16]  # noqa: E731 - 16 channels, as the model's
    localizer.rotation.satellite_features = sixteen
    localizer.translation.satellite_features = sixteen
    m = IndexedMap()
    area = localizer.area_features(m)
    K = np.array([[150.0, 0, 128], [0, 150.0, 32], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0.72], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    image = np.random.default_rng(0).integers(0, 255, (64, 256, 3), dtype=np.uint8)
    prior = PlanarPose(31.3, -7.9, 0.4)
    frame = Frame(0, 0.0, image, K, T, 1.65, prior, None)
    g = localizer.config.geometry
    features = area.tile((prior.x_m, prior.y_m))
    with_area = localizer.register(frame, None, features=features)
    with_tile = localizer.register(frame, m.cut_tile(features.centre_en, g.satellite_px, g.satellite_mpp))
    assert with_area.tile_centre_en == features.centre_en != (prior.x_m, prior.y_m)
    np.testing.assert_allclose(with_area.similarity, with_tile.similarity, atol=1e-6)
    assert with_area.pose == with_tile.pose and with_area.regressor_pose == with_tile.regressor_pose


def test_a_tile_and_features_of_different_centres_are_refused(tmp_path):
    localizer = _localizer(tmp_path)
    m = IndexedMap()
    g = localizer.config.geometry
    features = localizer.area_features(m).tile((0.0, 0.0))
    frame = Frame(
        0,
        0.0,
        np.zeros((64, 256, 3), np.uint8),
        np.array([[150.0, 0, 128], [0, 150.0, 32], [0, 0, 1]]),
        np.eye(4),
        1.65,
        PlanarPose(0.0, 0.0, 0.0),
        None,
    )
    with pytest.raises(ValueError, match="not centred on the same point"):
        localizer.register(frame, m.cut_tile((2.4, 0.0), g.satellite_px, g.satellite_mpp), features=features)
