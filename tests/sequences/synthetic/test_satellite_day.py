"""The satellite's other day: a stretch resurfaced since it flew shows the old asphalt, and nothing else moves."""

import numpy as np
import pytest

from sequences.satellite_map import TileGrid
from sequences.synthetic.labels import Label
from sequences.synthetic.satellite_day import apply_satellite_day

GRID = TileGrid.from_north_west((-40.0, 40.0), (400, 400), 0.2)
STRETCH = np.array([[-30.0, -3.0], [30.0, -3.0], [30.0, 3.0], [-30.0, 3.0]])


def _day(seed: int, resurfaced: tuple[np.ndarray, ...]):
    rgb = np.full((400, 400, 3), 90.0, dtype=np.float32)
    labels = np.full((400, 400), int(Label.ROAD), dtype=np.uint8)
    labels[:, :60] = int(Label.SIDEWALK)
    day = apply_satellite_day(rgb, labels, GRID, 0.0, np.random.default_rng(seed), resurfaced, np.array([1.25, 1.25, 1.25]))
    return rgb, day


def test_a_stretch_resurfaced_since_the_satellite_flew_shows_the_old_asphalt():
    seed = next(s for s in range(50) if _day(s, (STRETCH,))[1].resurfaced_since == 1)
    before, day0 = _day(seed, ())
    after, day1 = _day(seed, (STRETCH,))
    assert day0.resurfaced_since == 0 and day1.resurfaced_since == 1
    rows = slice(190, 210)  # inside the stretch (north 2 m to south 2 m), on the road
    assert np.array_equal(before[:150], after[:150]) and np.array_equal(before[250:], after[250:])  # elsewhere: the same
    inside = after[rows, 100:380] / before[rows, 100:380]
    unclipped = after[rows, 100:380] < 254.0
    assert np.median(inside[unclipped]) == pytest.approx(1.25, abs=0.01)
    assert day1.gains == day0.gains and day1.patches == day0.patches
