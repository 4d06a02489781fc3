"""Tests of the procedural town: raster convention, determinism, layout and the ground raster."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.town import (DRIVABLE_LABELS, CarVisibility, Label, RasterGrid, TownConfig, generate_town,
                                      polyline_cumlength)

SMALL = TownConfig(size_m=200.0, ground_metres_per_pixel=0.1, block_length_range_m=(45.0, 70.0),
                   block_width_range_m=(40.0, 60.0), drive_margin_m=10.0, moving_car_count=4)


@pytest.fixture(scope="module")
def town():
    return generate_town(0, SMALL)


def test_raster_grid_convention():
    g = RasterGrid.covering_square(100.0, 0.5)
    assert g.shape == (200, 200)
    x, y = g.pixel_to_xy(np.array([0.0]), np.array([0.0]))
    assert x[0] == pytest.approx(-49.75) and y[0] == pytest.approx(49.75)
    rows, cols = g.xy_to_pixel(np.array([10.3, -20.0]), np.array([5.1, 33.0]))
    xb, yb = g.pixel_to_xy(rows, cols)
    np.testing.assert_allclose(xb, [10.3, -20.0])
    np.testing.assert_allclose(yb, [5.1, 33.0])
    r, c = g.xy_to_index(np.array([-49.9]), np.array([-49.9]))
    assert (r[0], c[0]) == (199, 0)
    # resampling matrix between two grids of the same extent maps pixel centres consistently
    g2 = g.coarser(4)
    M = g.affine_from(g2)
    src = M @ np.array([7.0, 3.0, 1.0])
    xs, ys = g2.pixel_to_xy(np.array([src[1]]), np.array([src[0]]))
    xd, yd = g.pixel_to_xy(np.array([3.0]), np.array([7.0]))
    assert xs[0] == pytest.approx(xd[0]) and ys[0] == pytest.approx(yd[0])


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
        r, c = g.xy_to_index(lane.centreline_xy[:, 0], lane.centreline_xy[:, 1])
        assert np.isin(town.ground_labels[r, c], drivable).all()
    for conn in town.road_graph.connectors:
        r, c = g.xy_to_index(conn.path_xy[:, 0], conn.path_xy[:, 1])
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
        r, c = g.xy_to_index(pts[:, 0], pts[:, 1])
        inside = (r > 0) & (r < g.height_px - 1) & (c > 0) & (c < g.width_px - 1)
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
