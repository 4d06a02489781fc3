import shutil

import numpy as np
import pytest

from localizer.config import cpu_config
from localizer.data import (
    SKIP_NO_DRIVE,
    SKIP_NO_FRAME,
    SKIP_NO_TILE,
    SKIP_NO_TILES,
    FrameIndex,
    draw_separated_batches,
    open_datasets,
    open_split,
)
from sequences.cross_view import read_split_file
from sequences.errors import DataError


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


@pytest.mark.slow
def test_synthetic_town_and_cross_view_layout_both_open(town, tiny_kitti_root):
    g = cpu_config().geometry
    synth_items = open_datasets([town.out], g)
    assert len(synth_items) == 1 and not synth_items[0].tiles_may_reach_outside
    # The cross-view root (raw_data/, satmap/): per-frame tiles, priors by the paper's protocol (no oxts_noisy/).
    items = open_datasets([tiny_kitti_root.out], g, prior_seed=1)
    assert len(items) == 2 and all(item.tiles_may_reach_outside for item in items)
    index = FrameIndex(items, g, g.satellite_px)
    assert len(index) == 16
    sample = index.sample(2, g, with_ground_truth=True)
    assert sample.satellite.shape == (3, g.satellite_px, g.satellite_px)
    shift = np.hypot(*(sample.prior[:2] - sample.ground_truth[:2]).numpy())
    assert 0.0 < shift <= 20.0 * np.sqrt(2)
    with pytest.raises(FileNotFoundError, match="expected a g2s synth town"):
        open_datasets([town.out.parent / "nothing"], g)


def test_a_real_split_file_gives_exactly_its_frames_with_tiles_in_order(real_kitti_layout):
    root = real_kitti_layout
    split = root / "test1_files.txt"
    lines = [e for e in read_split_file(split) if e.drive == "2011_09_26_drive_0001_sync"]
    g = cpu_config().geometry
    selection = open_split(root, split, g)
    assert selection.lines == 3773 and len(lines) == 12
    assert selection.skipped == {SKIP_NO_DRIVE: 3773 - 12, SKIP_NO_TILES: 0, SKIP_NO_FRAME: 0, SKIP_NO_TILE: 2}
    assert len(selection.drives_skipped) == 15 and all(r == "not on disk" for r in selection.drives_skipped.values())
    log = selection.items[0].log
    assert [(log.image_path(i).stem, o) for _, i, o in selection.entries] == [(e.frame, e.offsets) for e in lines[2:]]
    # A frame without its own tile is never served by its neighbour's.
    without = log.frame_index(lines[0].frame)
    assert selection.items[0].map_for(without) is None
    index = FrameIndex(selection.items, g, g.satellite_px, frames=[(0, without), (0, selection.entries[0][1])])
    assert len(index) == 1
    with pytest.raises(DataError, match="has no satellite tile"):
        selection.items[0].tile((0.0, 0.0), 64, 0.4, without)


def test_a_drive_without_tiles_is_skipped_and_counted(real_kitti_layout):
    root = real_kitti_layout
    split = root / "test1_files.txt"
    shutil.rmtree(root / "satmap" / "2011_09_26")
    (root / "satmap").mkdir(exist_ok=True)
    selection = open_split(root, split, cpu_config().geometry)
    assert selection.entries == [] and selection.skipped[SKIP_NO_TILES] == 12
    assert selection.drives_skipped["2011_09_26_drive_0001_sync"] == "no tiles"
