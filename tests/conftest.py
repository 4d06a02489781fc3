"""Shared fixtures: the real data samples in ``../shared/data`` (skipped, saying why, when absent)."""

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
def kitti_lidar_sample() -> Path:
    return _sample("kitti_lidar_sample/2011_09_26_unknown_drive")


@pytest.fixture(scope="session")
def kitti_odometry_00() -> Path:
    return _sample("kitti_odometry_00")


@pytest.fixture(scope="session")
def vienna_geotiff() -> Path:
    return _sample("orthophoto_vienna/44_2_op_2023_30cm.tif")
