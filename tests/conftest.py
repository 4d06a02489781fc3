"""Shared fixtures: one tiny synthetic town for the whole suite, and the real data samples in ``../shared/data``
(skipped, saying why, when absent). Tests marked ``slow`` are left out of the fast loop: ``pytest -m "not slow"``."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("G2S_SHARED_DATA", PROJECT_ROOT.parent / "shared" / "data"))


def _sample(relative: str) -> Path:
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"real data sample {relative} not found under {SHARED_DATA} (set G2S_SHARED_DATA to its folder)")
    return path


@pytest.fixture(scope="session")
def kitti_raw_0001() -> Path:
    """The drive folder of KITTI raw 2011_09_26_drive_0001_sync (108 grey frames, oxts, calibration)."""
    return _sample("kitti_raw_0001/2011_09_26/2011_09_26_drive_0001_sync")


@pytest.fixture(scope="session")
def kitti_split_files() -> Path:
    """The folder of the real KITTI cross-view split files (train, test1, test2)."""
    return _sample("kitti_cross_view_splits")


@pytest.fixture(scope="session")
def kitti_lidar_sample() -> Path:
    return _sample("kitti_lidar_sample/2011_09_26_unknown_drive")


@pytest.fixture(scope="session")
def kitti_odometry_00() -> Path:
    return _sample("kitti_odometry_00")


@pytest.fixture(scope="session")
def vienna_geotiff() -> Path:
    return _sample("orthophoto_vienna/44_2_op_2023_30cm.tif")


TINY_TOWN_FRAMES = 24


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory):
    """The suite's one small synthetic town (what ``g2s synth`` writes): a 400-m town, one 24-frame drive.
    Read it; tests that damage a drive copy it first (``drive_copy``)."""
    from sequences.synthetic.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("tiny") / "town", seed=77, frames=TINY_TOWN_FRAMES, drives=1, town_size_m=400)


@pytest.fixture(scope="session")
def tiny_kitti_root(tmp_path_factory):
    """The tiny town (the same seed and size, so the same orthophoto) as a cross-view KITTI root (``g2s synth
    --tiles``): ``raw_data/`` with two 8-frame drives, 1280-px ``satmap/`` tiles, ``splits/``. Read it only."""
    from sequences.synthetic.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("tiny_kitti") / "KITTI", seed=77, frames=8, drives=2, town_size_m=400, cross_view_tiles=True)


@pytest.fixture(scope="session")
def town_frames(tiny_town):
    """(frame, satellite map) of every 3rd frame of the tiny town's drive, at the CPU preset's image size."""
    from localizer.config import cpu_config
    from sequences.kitti_raw import KittiRawLog, KittiRawOptions
    from sequences.maps import open_map

    g = cpu_config().geometry
    log = KittiRawLog(tiny_town.drives[0], KittiRawOptions(image_size_wh=tuple(g.ground_size_wh)))
    satellite = open_map(tiny_town.out / "map" / "orthophoto.tif", log)
    return [log[i] for i in range(0, len(log), 3)], satellite


@pytest.fixture
def drive_copy(tiny_town, tmp_path) -> Path:
    """A copy of the tiny town's drive (with its date folder's calibration files) that a test may damage."""
    import shutil

    drive = tiny_town.drives[0]
    date = tmp_path / "copy" / drive.parent.name
    date.mkdir(parents=True)
    for calib in drive.parent.glob("calib_*.txt"):
        shutil.copy(calib, date)
    shutil.copytree(drive, date / drive.name)
    return date / drive.name


@pytest.fixture
def real_kitti_layout(kitti_raw_0001, kitti_split_files, tmp_path) -> Path:
    """A KITTI root in the real cross-view layout holding the one real drive here (2011_09_26_drive_0001_sync,
    linked) and the real split files, with stand-in tiles (96-px noise) for the frames of that drive that the train
    and test1 files list, but for the first two test1 frames."""
    import shutil

    import numpy as np

    from sequences.cross_view import read_split_file, tile_path
    from sequences.images import write_png

    root = tmp_path / "KITTI"
    date = root / "raw_data" / "2011_09_26"
    date.mkdir(parents=True)
    for item in kitti_raw_0001.parent.iterdir():
        (date / item.name).symlink_to(item)
    for name in ("train", "test1", "test2"):
        shutil.copy(kitti_split_files / f"{name}_files.txt", root)
    lines = [
        e for name in ("train", "test1") for e in read_split_file(root / f"{name}_files.txt") if e.drive == "2011_09_26_drive_0001_sync"
    ]
    rng = np.random.default_rng(0)
    test1 = [e for e in lines if e.offsets is not None]
    skip = {e.frame for e in test1[:2]}
    for e in lines:
        if e.frame not in skip:
            write_png(tile_path(root / "satmap", e.date, e.drive, e.frame), rng.integers(0, 255, (96, 96, 3), dtype=np.uint8))
    return root
