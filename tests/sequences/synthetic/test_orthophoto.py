"""Tests of the orthophoto: raster convention, roofs over footprints, cars per view, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sequences.synthetic.labels import Label
from sequences.synthetic.objects import CarVisibility
from sequences.synthetic.orthophoto import orthophoto_grid, render_orthophoto
from sequences.synthetic.rasters import fill_polygons
from sequences.synthetic.town import TownConfig, generate_town

SMALL = TownConfig(
    size_m=200.0,
    ground_metres_per_pixel=0.1,
    block_length_range_m=(45.0, 70.0),
    block_width_range_m=(40.0, 60.0),
    drive_margin_m=10.0,
    moving_car_count=2,
)
MPP = 0.25


@pytest.fixture(scope="module")
def town():
    return generate_town(4, SMALL)


@pytest.fixture(scope="module")
def ortho(town):
    return render_orthophoto(town, MPP, seed=9)


def test_shape_and_determinism(town, ortho):
    rgb, labels = ortho
    grid = orthophoto_grid(town, MPP)
    assert rgb.shape == grid.size_hw + (3,) and rgb.dtype == np.uint8
    assert labels.shape == grid.size_hw and labels.dtype == np.uint8
    assert grid.size_hw == (800, 800)
    rgb2, labels2 = render_orthophoto(town, MPP, seed=9)
    np.testing.assert_array_equal(rgb, rgb2)
    np.testing.assert_array_equal(labels, labels2)
    rgb3, _ = render_orthophoto(town, MPP, seed=10)
    assert np.abs(rgb3.astype(int) - rgb.astype(int)).mean() > 2.0


def test_roofs_cover_building_footprints(town, ortho):
    _, labels = ortho
    grid = orthophoto_grid(town, MPP)
    fractions = []
    for b in town.buildings:
        mask = np.zeros(grid.size_hw, np.uint8)
        fill_polygons(mask, grid, [b.footprint_xy], 1)
        mask = cv2.erode(mask, np.ones((3, 3), np.uint8))
        if mask.sum() < 20:
            continue
        lab = labels[mask > 0]
        assert np.isin(lab, [Label.ROOF, Label.TREE]).mean() > 0.97
        fractions.append((lab == Label.ROOF).mean())
    assert len(fractions) > 10
    assert np.median(fractions) > 0.95


def test_cars_per_view_and_ground_under_sky(town, ortho):
    _, labels = ortho
    grid = orthophoto_grid(town, MPP)
    seen = {v: [] for v in CarVisibility}
    for car in town.parked_cars:
        c, r = grid.en_to_index(np.array([car.body.centre_xy[0]]), np.array([car.body.centre_xy[1]]))
        inside = 0 < r[0] < grid.size_hw[0] - 1 and 0 < c[0] < grid.size_hw[1] - 1
        if inside:
            seen[car.visibility].append(int(labels[r[0], c[0]]))
    assert seen[CarVisibility.BOTH] and seen[CarVisibility.GROUND_ONLY] and seen[CarVisibility.SATELLITE_ONLY]
    for vis in (CarVisibility.BOTH, CarVisibility.SATELLITE_ONLY):
        lab = np.array(seen[vis])
        assert np.isin(lab, [Label.CAR, Label.TREE]).all()  # canopies may hide a car from above
        assert np.mean(lab == Label.CAR) > 0.4
    assert Label.CAR not in seen[CarVisibility.GROUND_ONLY]


def test_appearance_differs_from_the_ground_texture(town, ortho):
    rgb, labels = ortho
    level = town.ground_albedo_pyramid[1][:1000, :1000]  # 0.2 m over the 200 m town, resize to 0.25 m
    ground = cv2.resize(level, (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA)
    road = labels == Label.ROAD
    diff = np.abs(rgb.astype(float) - ground.astype(float))[road].mean()
    assert diff > 3.0
    # yet the two still correlate (same scene)
    ground_px = np.isin(labels, [Label.ROAD, Label.LANE_MARKING, Label.SIDEWALK, Label.GRASS, Label.CURB])
    a = rgb.astype(float).mean(axis=2)[ground_px]
    b = ground.astype(float).mean(axis=2)[ground_px]
    assert np.corrcoef(a, b)[0, 1] > 0.5
