"""Fixtures shared by the localizer's tests."""

import pytest


@pytest.fixture(scope="session")
def tiny_town(tmp_path_factory):
    """A small synthetic town with one 24-frame drive (what ``g2s synth`` writes)."""
    from sequences.synthetic.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("tiny") / "town", seed=77, frames=24, drives=1, town_size_m=400)


@pytest.fixture(scope="session")
def town_frames(tiny_town):
    """(frame, satellite map) of every 3rd frame of the tiny town's drive, at the CPU preset's image size."""
    from fusion.refine import open_map
    from localizer.config import cpu_config
    from sequences.kitti_raw import KittiRawLog, KittiRawOptions

    g = cpu_config().geometry
    log = KittiRawLog(tiny_town.drives[0], KittiRawOptions(image_size_wh=tuple(g.ground_size_wh)))
    satellite = open_map(tiny_town.out / "map" / "orthophoto.tif", log)
    return [log[i] for i in range(0, len(log), 3)], satellite
