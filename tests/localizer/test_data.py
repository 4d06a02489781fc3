import shutil

import numpy as np
import pytest

from localizer.config import cpu_config
from localizer.data import FrameIndex, draw_separated_batches, open_datasets


def test_batches_keep_their_members_apart():
    rng = np.random.default_rng(0)
    positions = rng.uniform(0, 500, (300, 2))
    groups = rng.integers(0, 2, 300)
    batches = draw_separated_batches(positions, 6, 60.0, rng, groups)
    assert len(batches) > 10
    for b in batches:
        assert len(b) == 6 and len(set(b)) == 6
        assert len(set(groups[b])) == 1  # negatives come from the same area
        for i in b:
            for j in b:
                if i != j:
                    assert np.hypot(*(positions[i] - positions[j])) >= 60.0


@pytest.fixture(scope="module")
def town(tiny_town):
    return tiny_town


def test_synthetic_town_and_cross_view_layout_both_open(town, tmp_path):
    g = cpu_config().geometry
    synth_items = open_datasets([town.out], g)
    assert len(synth_items) == 1 and not synth_items[0].tiles_may_reach_outside
    # The same drive as KITTI raw with per-frame tiles only (no orthophoto): priors by the paper's protocol.
    kitti_like = tmp_path / "kitti"
    shutil.copytree(town.out / "raw", kitti_like)
    shutil.copytree(town.out / "satmap", kitti_like / "satmap")
    items = open_datasets([kitti_like], g, prior_seed=1)
    assert len(items) == 1 and items[0].tiles_may_reach_outside
    index = FrameIndex(items, g, g.satellite_px)
    assert len(index) == 24
    sample = index.sample(2, g, with_ground_truth=True)
    assert sample.satellite.shape == (3, g.satellite_px, g.satellite_px)
    shift = np.hypot(*(sample.prior[:2] - sample.ground_truth[:2]).numpy())
    assert 0.0 < shift <= 20.0 * np.sqrt(2)
    with pytest.raises(FileNotFoundError, match="expected a g2s synth town"):
        open_datasets([tmp_path / "nothing"], g)
