"""Roads that vary along their length (generator version 3): stretches of marking layout and resurfacing."""

from dataclasses import replace

import numpy as np

from sequences.synthetic.ground_texture import _pieces
from sequences.synthetic.labels import DRIVABLE_LABELS, Label
from sequences.synthetic.town import TownConfig, generate_town

SMALL = TownConfig(size_m=300.0, ground_metres_per_pixel=0.1)


def test_a_road_is_cut_into_stretches_of_20_to_80_m_each_on_or_off():
    pieces = _pieces(10.0, 510.0, np.random.default_rng(3))
    assert pieces[0][0] == 10.0 and pieces[-1][1] == 510.0
    assert all(a[1] == b[0] for a, b in zip(pieces, pieces[1:]))  # contiguous
    assert all(20.0 - 1e-9 <= e - s <= 80.0 + 1e-9 for s, e, _ in pieces[:-1])
    assert {on for _, _, on in pieces} == {True, False}
    assert _pieces(10.0, 510.0, None) == [(10.0, 510.0, True)]  # version 2: one stretch, as before


def test_the_layout_changes_along_roads_and_only_on_the_carriageway():
    plain = generate_town(5, SMALL)
    varied = generate_town(5, replace(SMALL, road_variety=True))
    changed = plain.ground_labels != varied.ground_labels
    drivable = sorted(DRIVABLE_LABELS) + [int(Label.CURB)]  # a strip that stops leaves its edge pixel to the kerb
    assert changed.any()
    assert np.isin(plain.ground_labels[changed], drivable).all() and np.isin(varied.ground_labels[changed], drivable).all()
    marking = int(Label.LANE_MARKING)
    assert ((plain.ground_labels == marking) & (varied.ground_labels != marking)).any()  # lines and strips that stop
    assert ((plain.ground_labels != marking) & (varied.ground_labels == marking)).any()  # solid centre lines
    resurfaced = (np.abs(plain.ground_albedo.astype(int) - varied.ground_albedo.astype(int)).sum(axis=2) > 30) & (
        varied.ground_labels == Label.ROAD
    )
    assert resurfaced.mean() > 0.002
