"""Tests of the procedural town: raster convention, determinism, layout and the ground raster."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.labels import DRIVABLE_LABELS, Label
from sequences.synthetic.objects import CarVisibility
from sequences.synthetic.rasters import town_grid
from sequences.synthetic.shapes import polyline_cumlength
from sequences.synthetic.town import TownConfig, generate_town

SMALL = TownConfig(
    size_m=200.0,
    ground_metres_per_pixel=0.1,
    block_length_range_m=(45.0, 70.0),
    block_width_range_m=(40.0, 60.0),
    drive_margin_m=10.0,
    moving_car_count=4,
)


@pytest.fixture(scope="module")
def town():
    return generate_town(0, SMALL)


def test_town_grid_convention():
    g = town_grid(100.0, 0.5)
    assert g.size_hw == (200, 200)
    assert g.centre_en == (0.0, 0.0)
    x, y = g.pixel_to_en(np.array([0.0]), np.array([0.0]))
    assert x[0] == pytest.approx(-49.75) and y[0] == pytest.approx(49.75)
    c, r = g.en_to_index(np.array([-49.9]), np.array([-49.9]))
    assert (r[0], c[0]) == (199, 0)
    # rounding the size up extends the raster east and south; the north-west corner stays put
    g32 = town_grid(100.0, 0.5, multiple_of=32)
    assert g32.size_hw == (224, 224)
    np.testing.assert_allclose(g32.corners_en()[0], [-50.0, 50.0])
    np.testing.assert_allclose(g32.corners_en()[2], [62.0, -62.0])


@pytest.mark.slow
def test_same_seed_identical_different_seed_different(town):
    again = generate_town(0, SMALL)
    np.testing.assert_array_equal(town.ground_albedo, again.ground_albedo)
    np.testing.assert_array_equal(town.ground_labels, again.ground_labels)
    assert len(town.buildings) == len(again.buildings)
    for a, b in zip(town.buildings, again.buildings):
        np.testing.assert_array_equal(a.footprint_xy, b.footprint_xy)
    other = generate_town(1, SMALL)
    assert other.grid_rotation_rad != town.grid_rotation_rad
    assert np.mean(other.ground_labels != town.ground_labels) > 0.2
    assert other.palette.asphalt != town.palette.asphalt or other.palette.roofs != town.palette.roofs


@pytest.mark.slow
def test_grid_is_rotated_and_has_t_junctions():
    for seed in range(3):
        t = generate_town(seed, SMALL)
        for seg in t.segments:
            d = seg.centreline_xy[-1] - seg.centreline_xy[0]
            ang = math.degrees(math.atan2(d[1], d[0])) % 90.0
            assert 5.0 < ang < 85.0, "roads must not be axis-aligned"
        degrees = [len(x.segment_ids) for x in t.intersections]
        assert 3 in degrees and 4 in degrees


def test_ground_raster_has_all_road_features(town):
    present = set(np.unique(town.ground_labels).tolist())
    for lab in (Label.ROAD, Label.LANE_MARKING, Label.CROSSWALK, Label.CURB, Label.SIDEWALK, Label.GRASS):
        assert int(lab) in present, lab.name
    assert town.ground_albedo.shape == town.ground_labels.shape + (3,)
    assert town.ground_albedo.dtype == np.uint8 and town.ground_labels.dtype == np.uint8
    # the pyramid halves each level
    for k, lv in enumerate(town.ground_albedo_pyramid):
        assert lv.shape[0] == town.ground_albedo.shape[0] >> k


def test_lanes_lie_on_drivable_ground(town):
    g = town.ground_grid
    drivable = list(DRIVABLE_LABELS)
    assert len(town.road_graph.lanes) > 0
    for lane in town.road_graph.lanes:
        c, r = g.en_to_index(lane.centreline_xy[:, 0], lane.centreline_xy[:, 1])
        assert np.isin(town.ground_labels[r, c], drivable).all()
    for conn in town.road_graph.connectors:
        c, r = g.en_to_index(conn.path_xy[:, 0], conn.path_xy[:, 1])
        assert np.isin(town.ground_labels[r, c], drivable).all(), conn.turn
        assert town.road_graph.lanes[conn.from_lane].segment_id != town.road_graph.lanes[conn.to_lane].segment_id


def test_buildings_are_off_the_road(town):
    g = town.ground_grid
    assert len(town.buildings) > 10
    heights = [b.height_m for b in town.buildings]
    assert min(heights) >= SMALL.building_height_range_m[0] and max(heights) <= SMALL.building_height_range_m[1]
    for b in town.buildings:
        centre = b.footprint_xy.mean(axis=0)
        pts = centre + 0.8 * (b.footprint_xy - centre)
        c, r = g.en_to_index(pts[:, 0], pts[:, 1])
        inside = (r > 0) & (r < g.size_hw[0] - 1) & (c > 0) & (c < g.size_hw[1] - 1)
        labels = town.ground_labels[r[inside], c[inside]]
        assert not np.isin(labels, [Label.ROAD, Label.LANE_MARKING, Label.CROSSWALK, Label.SIDEWALK]).any()


def test_cars_and_trees(town):
    vis = {c.visibility for c in town.parked_cars}
    assert CarVisibility.BOTH in vis
    assert len(town.trees) > 20
    assert all(t.canopies[0].radius_xy_m > 1.0 for t in town.trees)
    # moving cars follow their lane paths; pose is a continuous function of time
    m = town.moving_cars[0]
    x0, y0, _ = m.pose_at(10.0)
    x1, y1, _ = m.pose_at(10.1)
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(0.1 * m.speed_mps, rel=0.2)
    assert float(polyline_cumlength(m.path_xy)[-1]) > 500.0
    gv = town.ground_view_cars(3.0)
    assert len(gv) == sum(c.visibility != CarVisibility.SATELLITE_ONLY for c in town.parked_cars) + len(town.moving_cars)
