"""Tests of a drive's ground appearance: drawn from its seed within range, applied per class, the sheen's law."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.camera_view import render_camera
from sequences.synthetic.ground_appearance import (
    GroundAppearance,
    GroundAppearanceConfig,
    apply_ground_appearance,
    draw_ground_appearance,
    sheen_weight,
)
from sequences.synthetic.labels import Label
from sequences.synthetic.rasters import town_grid
from sequences.synthetic.town import flat_town

R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def test_the_draw_follows_the_seed_and_stays_within_its_ranges():
    config = GroundAppearanceConfig()
    a = draw_ground_appearance(np.random.default_rng(3), config)
    b = draw_ground_appearance(np.random.default_rng(3), config)
    c = draw_ground_appearance(np.random.default_rng(4), config)
    np.testing.assert_array_equal(a.gains_rgb, b.gains_rgb)
    assert a.sheen == b.sheen and not np.array_equal(a.gains_rgb, c.gains_rgb)
    for seed in range(50):
        d = draw_ground_appearance(np.random.default_rng(seed), config)
        road = d.gains_rgb[int(Label.ROAD)]
        lo, hi = config.road_gain
        assert (road >= lo * (1 - config.tint) - 1e-6).all() and (road <= hi * (1 + config.tint) + 1e-6).all()
        assert config.sheen_range[0] <= d.sheen <= config.sheen_range[1]
        np.testing.assert_array_equal(d.gains_rgb[int(Label.LANE_MARKING)], d.gains_rgb[int(Label.CROSSWALK)])
        for untouched in (Label.SKY, Label.FACADE, Label.ROOF, Label.TREE, Label.CAR):
            np.testing.assert_array_equal(d.gains_rgb[int(untouched)], 1.0)
    # the seasons: dry grass is redder than green grass, its green channel never gains on its red one
    grass = np.stack([draw_ground_appearance(np.random.default_rng(s), config).gains_rgb[int(Label.GRASS)] for s in range(50)])
    assert (grass[:, 0] >= grass[:, 1] * (1 - 1e-6)).all() and np.ptp(grass[:, 0] / grass[:, 1]) > 0.3
    assert GroundAppearance.identity().as_dict() == {"gains_rgb": {}, "sheen": 0.0}


def test_bad_ranges_are_refused_by_name():
    with pytest.raises(ValueError, match="road_gain"):
        GroundAppearanceConfig(road_gain=(1.2, 0.8))
    with pytest.raises(ValueError, match="sheen_range"):
        GroundAppearanceConfig(sheen_range=(-0.1, 0.2))


def test_sheen_weight_by_hand():
    sun = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    down = [0.0, 0.0, -1.0]
    into_sun = [1.0, 0.0, 0.0]
    away = [-1.0, 0.0, 0.0]
    side_45 = [0.0, math.cos(math.radians(60)), -math.sin(math.radians(60))]  # sideways, 60 deg below horizon
    w = sheen_weight(np.array([down, into_sun, away, side_45]), sun)
    np.testing.assert_allclose(w, [0.0, 1.0, 0.35**2, (1 - math.sin(math.radians(60))) ** 5 * 0.35**2], atol=1e-6)


def test_gains_change_each_class_and_the_sheen_only_the_asphalt():
    colour = np.full((4, 3), 0.4, np.float32)
    labels = np.array([int(Label.ROAD), int(Label.SIDEWALK), int(Label.FACADE), int(Label.ROAD)], np.uint8)
    on_ground = np.array([True, True, False, False])  # the last: a road-labelled hit off the ground plane
    gains = np.ones((len(Label), 3), np.float32)
    gains[int(Label.ROAD)] = [1.5, 1.5, 1.5]
    gains[int(Label.SIDEWALK)] = [0.5, 0.6, 0.7]
    rays = np.tile(np.array([[1.0, 0.0, 0.0]]), (4, 1))  # horizontal, into the sun: sheen weight 1
    sun = np.array([1.0, 0.0, 0.5]) / math.sqrt(1.25)
    out = apply_ground_appearance(colour, labels, on_ground, rays, sun, GroundAppearance(gains, 0.1))
    np.testing.assert_allclose(out[0], 0.4 * 1.5 + 0.1, atol=1e-6)
    np.testing.assert_allclose(out[1], [0.2, 0.24, 0.28], atol=1e-6)
    np.testing.assert_array_equal(out[2:], colour[2:])
    np.testing.assert_array_equal(colour, np.float32(0.4))  # the input is left as it was


def test_the_camera_sees_the_road_brighter_than_the_sidewalk_where_the_orthophoto_has_it_darker():
    mpp, size = 0.1, 80.0
    grid = town_grid(size, mpp)
    albedo = np.full(grid.size_hw + (3,), 150, np.uint8)  # sidewalk
    labels = np.full(grid.size_hw, int(Label.SIDEWALK), np.uint8)
    _, rows = grid.en_to_pixel(np.zeros(2), np.array([2.0, -2.0]))
    road = slice(int(math.ceil(rows.min())), int(math.floor(rows.max())) + 1)  # a 4-m band along the east axis
    albedo[road], labels[road] = 90, int(Label.ROAD)
    town = flat_town(albedo, labels, mpp)
    W, H, f = 160, 120, 100.0
    K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_BODY_CAM
    T[:3, 3] = [-20.0, 0.0, 1.65]
    gains = np.ones((len(Label), 3), np.float32)
    gains[int(Label.ROAD)] = 1.6
    gains[int(Label.SIDEWALK)] = 0.8

    def class_means(appearance: GroundAppearance | None) -> tuple[float, float]:
        view = render_camera(
            town, T, K, W, H, 0.0, 1.0, np.random.default_rng(0), noise_sigma=0.0, vignetting=0.0, ground_appearance=appearance
        )
        lower = view.rgb[H // 2 + 5 :].astype(np.float64).mean(axis=2)
        lab = view.labels[H // 2 + 5 :]
        return float(lower[lab == Label.ROAD].mean()), float(lower[lab == Label.SIDEWALK].mean())

    road_plain, walk_plain = class_means(None)
    road_seen, walk_seen = class_means(GroundAppearance(gains, 0.0))
    assert road_plain < walk_plain  # as in the orthophoto's albedo
    assert road_seen > walk_seen  # the order of brightness flips, the edges stay
    assert road_seen / road_plain == pytest.approx(1.6, rel=0.03)
    assert walk_seen / walk_plain == pytest.approx(0.8, rel=0.03)
