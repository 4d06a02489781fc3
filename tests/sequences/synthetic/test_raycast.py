"""Tests of the ray caster: intersections against hand computation and culling against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sequences.synthetic.labels import Label
from sequences.synthetic.rasters import town_grid
from sequences.synthetic.raycast import (
    HIT_BOX,
    HIT_ELLIPSOID,
    HIT_GROUND,
    HIT_SKY,
    BoxSet,
    EllipsoidSet,
    GroundTexture,
    Scene,
    cast_rays,
    intersect_boxes,
    intersect_ellipsoids,
)


def _boxes(spec: list[tuple[float, float, float, float, float, float, float]]) -> BoxSet:
    rows = [
        (
            cx,
            cy,
            cz,
            hx,
            hy,
            hz,
            yaw,
            0,
            int(Label.CAR),
            int(Label.ROOF),
            (1.0, 0.0, 0.0),
            (0.0, 1.0, 0.0),
            (0.0, 0.0, 1.0),
            (3.0, 3.0, 0.5, 0.5, 0.0, 0.5),
            k,
        )
        for k, (cx, cy, cz, hx, hy, hz, yaw) in enumerate(spec)
    ]
    return BoxSet.from_rows(rows)


def _ells(spec: list[tuple[float, float, float, float, float, float]]) -> EllipsoidSet:
    return EllipsoidSet.from_rows([(*s, int(Label.TREE), (0.0, 0.5, 0.0), k) for k, s in enumerate(spec)])


def _ground(size_m: float = 100.0, mpp: float = 0.5) -> GroundTexture:
    g = town_grid(size_m, mpp)
    albedo = np.full(g.size_hw + (3,), 128, np.uint8)
    return GroundTexture(g, (albedo,), np.full(g.size_hw, int(Label.ROAD), np.uint8))


def _scene(boxes=None, ells=None, ground=None) -> Scene:
    return Scene(boxes if boxes is not None else _boxes([]), ells if ells is not None else _ells([]), ground, np.array([0.0, 0.0, 1.0]))


def test_ray_box_against_hand_computation():
    s = _scene(_boxes([(10.0, 0.0, 1.0, 1.0, 2.0, 1.0, 0.0)]))
    h = cast_rays(s, np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 0.0], [1.0, 0.1, 0.0], [-1.0, 0.0, 0.0]]))
    assert h.t[0] == pytest.approx(9.0)
    assert h.t[1] == pytest.approx(9.0 * math.hypot(1.0, 0.1))
    assert np.isinf(h.t[2]) and h.kind[2] == HIT_SKY and h.label[2] == Label.SKY
    np.testing.assert_allclose(h.normal[0], [-1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(h.point[0], [9.0, 0.0, 1.0])
    assert h.kind[0] == HIT_BOX and h.label[0] == Label.CAR
    # rotated by 90 deg the half extents swap: the near face is at x = 10 - 2
    s = _scene(_boxes([(10.0, 0.0, 1.0, 1.0, 2.0, 1.0, math.pi / 2)]))
    h = cast_rays(s, np.array([0.0, 0.0, 1.0]), np.array([[1.0, 0.0, 0.0]]))
    assert h.t[0] == pytest.approx(8.0)
    # from above: the top face, its own label
    h = cast_rays(s, np.array([10.0, 0.0, 5.0]), np.array([[0.0, 0.0, -1.0]]))
    assert h.t[0] == pytest.approx(3.0)
    assert h.label[0] == Label.ROOF
    np.testing.assert_allclose(h.normal[0], [0.0, 0.0, 1.0], atol=1e-6)
    # a ray starting inside a box does not hit it
    t, _ = intersect_boxes(s.boxes, np.array([[10.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]), np.array([0]))
    assert np.isinf(t[0])


def test_ray_sphere_and_ellipsoid_against_hand_computation():
    s = _scene(ells=_ells([(0.0, 5.0, 2.0, 1.0, 1.0, 1.0)]))
    o = np.array([[0.0, 0.0, 2.0], [0.5, 0.0, 2.0]])
    h = cast_rays(s, o, np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]))
    assert h.t[0] == pytest.approx(4.0)
    assert h.t[1] == pytest.approx(5.0 - math.sqrt(1.0 - 0.25))
    assert h.kind[0] == HIT_ELLIPSOID and h.label[0] == Label.TREE
    np.testing.assert_allclose(h.normal[0], [0.0, -1.0, 0.0], atol=1e-6)
    e = _ells([(0.0, 0.0, 4.0, 2.0, 2.0, 1.0)])
    t = intersect_ellipsoids(e, np.array([[0.0, 0.0, 10.0], [1.0, 0.0, 10.0]]), np.array([[0.0, 0.0, -1.0]] * 2), np.array([0, 0]))
    assert t[0] == pytest.approx(5.0)
    assert t[1] == pytest.approx(10.0 - 4.0 - math.sqrt(1.0 - 0.25))


def test_ground_plane_and_nearest_hit():
    s = _scene(_boxes([(20.0, 0.0, 1.5, 1.0, 1.0, 1.5, 0.0), (12.0, 0.0, 1.5, 1.0, 1.0, 1.5, 0.0)]), ground=_ground())
    d = np.array([[1.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    h = cast_rays(s, np.array([0.0, 0.0, 2.0]), d)
    assert h.t[0] == pytest.approx(2.0 * math.sqrt(2.0))
    np.testing.assert_allclose(h.point[0], [2.0, 0.0, 0.0], atol=1e-9)
    assert h.kind[0] == HIT_GROUND and h.label[0] == Label.ROAD
    assert h.t[1] == pytest.approx(11.0) and h.primitive[1] == 1  # the nearer of the two boxes
    assert h.kind[2] == HIT_SKY and np.isnan(h.point[2]).all()


def _brute_force(scene: Scene, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    n = d.shape[0]
    best = np.full(n, np.inf)
    for k in range(scene.boxes.count):
        t, _ = intersect_boxes(scene.boxes, o, d, np.full(n, k))
        best = np.minimum(best, t)
    for k in range(scene.ellipsoids.count):
        best = np.minimum(best, intersect_ellipsoids(scene.ellipsoids, o, d, np.full(n, k)))
    return best


@pytest.mark.parametrize("spread_m", [0.0, 3.0])
def test_culling_matches_brute_force(spread_m):
    rng = np.random.default_rng(4)
    m = 60
    boxes = _boxes([(*rng.uniform(-40, 40, 2), rng.uniform(0.5, 8), *rng.uniform(0.3, 6, 3), rng.uniform(-3, 3)) for _ in range(m)])
    ells = _ells([(*rng.uniform(-40, 40, 2), rng.uniform(1, 8), r, r, rng.uniform(0.5, 3)) for r in rng.uniform(0.5, 4, 30)])
    scene = _scene(boxes, ells)
    n = 20000
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([1.0, -2.0, 1.7]) + rng.uniform(-spread_m, spread_m, (n, 3))
    h = cast_rays(scene, o, d)
    ref = _brute_force(scene, o, d)
    np.testing.assert_allclose(h.t, ref)
    assert np.isfinite(ref).mean() > 0.2
