"""Terrain: kerbs and crowns of the drawn height, gentle hills, rays that find it, a body resting on it."""

import math

import numpy as np
import pytest

from sequences.satellite_map import TileGrid
from sequences.synthetic.labels import Label
from sequences.synthetic.raycast import HIT_GROUND, build_scene, cast_rays
from sequences.synthetic.terrain import TERRAIN_MPP, Terrain, TerrainConfig, make_terrain
from sequences.synthetic.town import flat_town

SIZE_M = 60.0
FLAT = TerrainConfig(town_grade_range=(0.0, 0.0), undulation_grade_range=(0.0, 0.0))


def _street(mpp: float = 0.1) -> tuple[np.ndarray, TileGrid]:
    """A 14-m carriageway running north through the middle of a square of sidewalk."""
    n = int(SIZE_M / mpp)
    labels = np.full((n, n), int(Label.SIDEWALK), dtype=np.uint8)
    x = (np.arange(n) - n / 2 + 0.5) * mpp
    labels[:, np.abs(x) < 7.0] = int(Label.ROAD)
    return labels, TileGrid.from_north_west((-SIZE_M / 2, SIZE_M / 2), (n, n), mpp)


def _plane(rise_east: float) -> Terrain:
    grid = TileGrid.from_north_west((-50.0, 50.0), (400, 400), TERRAIN_MPP)
    cols, rows = np.meshgrid(np.arange(400.0), np.arange(400.0))
    x, _ = grid.pixel_to_en(cols, rows)
    raster = np.stack([rise_east * x, np.full_like(x, rise_east), np.zeros_like(x)], axis=2).astype(np.float32)
    return Terrain(grid, raster, 0.0)


def test_the_kerb_has_its_height_and_the_road_its_crown():
    labels, grid = _street()
    terrain = make_terrain(np.random.default_rng(2), SIZE_M, labels, grid, FLAT)
    h = terrain.height_at(np.array([0.0, -6.5, -9.0, 6.5, 9.0]), np.zeros(5))
    centre, edge_w, walk_w, edge_e, walk_e = h
    assert FLAT.kerb_height_range_m[0] <= terrain.kerb_height_m <= FLAT.kerb_height_range_m[1]
    assert centre == pytest.approx(FLAT.camber * FLAT.crown_width_m, abs=0.005)  # the crown
    assert walk_w - edge_w == pytest.approx(terrain.kerb_height_m - FLAT.camber * 0.5, abs=0.01)
    assert walk_e == pytest.approx(terrain.kerb_height_m, abs=0.005) and edge_e == pytest.approx(edge_w, abs=0.005)


def test_the_hills_are_gentle_but_there():
    labels = np.full((600, 600), int(Label.GRASS), dtype=np.uint8)
    grid = TileGrid.from_north_west((-300.0, 300.0), (600, 600), 1.0)
    terrain = make_terrain(np.random.default_rng(4), 600.0, labels, grid)
    grade = np.hypot(terrain.height_and_gradient[..., 1], terrain.height_and_gradient[..., 2])
    assert float(grade.max()) < 0.08  # a few percent at most
    assert float(np.median(grade)) > 0.004
    assert float(np.ptp(terrain.height_and_gradient[..., 0])) > 1.0


def test_a_ray_meets_a_sloping_ground_where_the_algebra_says():
    a = 0.05
    terrain = _plane(a)
    d = np.array([[1.0, 0.0, -1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.2]]) / np.array([[math.sqrt(2)], [1.0], [math.hypot(1, 0.2)]])
    o = np.array([[0.0, 0.0, 10.0], [4.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    t = terrain.intersect(o, d)
    assert t[0] == pytest.approx(10 * math.sqrt(2) / (1 + a), rel=1e-4)
    assert t[1] == pytest.approx(10.0 - a * 4.0, rel=1e-5)
    assert np.isinf(t[2])  # heading up: the sky


def test_the_renderer_hits_the_terrain_and_shades_its_slope():
    labels = np.full((400, 400), int(Label.ROAD), dtype=np.uint8)
    town = flat_town(np.full((400, 400, 3), 100, dtype=np.uint8), labels, TERRAIN_MPP)
    scene = build_scene(town)
    sloped = type(scene)(scene.boxes, scene.ellipsoids, scene.ground, scene.sun_dir, terrain=_plane(0.05))
    hits = cast_rays(sloped, np.array([10.0, 0.0, 5.0]), np.array([[0.0, 0.0, -1.0]]))
    assert hits.kind[0] == HIT_GROUND and hits.point[0, 2] == pytest.approx(0.5, abs=1e-4)
    assert hits.normal[0] == pytest.approx(np.array([-0.05, 0.0, 1.0]) / math.hypot(0.05, 1.0), abs=1e-5)


def test_a_body_on_a_slope_pitches_up_it_and_rolls_across_it():
    terrain = _plane(0.05)  # rising to the east
    pitch, roll = terrain.attitude(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2]])).T
    assert pitch[0] == pytest.approx(-math.atan(0.05)) and roll[0] == pytest.approx(0.0, abs=1e-9)  # facing east: nose up
    assert roll[1] == pytest.approx(-math.atan(0.05)) and pitch[1] == pytest.approx(0.0, abs=1e-9)  # facing north: left side down
