"""The vehicle ahead: in the ego's lane, a few metres ahead, for stretches of the drive; the camera sees it."""

import numpy as np

from sequences.synthetic.camera_view import render_camera
from sequences.synthetic.labels import Label
from sequences.synthetic.objects import CarVisibility, make_car
from sequences.synthetic.occluders import GAP_RANGE_M, SHARE_OF_FRAMES, VEHICLES, lead_vehicles
from sequences.synthetic.raycast import build_scene
from sequences.synthetic.town import flat_town


def _straight_drive(n: int, step_m: float = 1.0) -> np.ndarray:
    x = np.arange(n) * step_m
    return np.stack([x, np.zeros(n), np.zeros(n)], axis=1)


def test_the_vehicle_ahead_stays_in_the_lane_a_few_metres_ahead_for_stretches():
    poses = _straight_drive(3000)
    leads = lead_vehicles(poses, np.random.default_rng(5))
    ahead = [(i, c) for i, c in enumerate(leads) if c is not None]
    share = len(ahead) / len(poses)
    assert 0.5 * SHARE_OF_FRAMES < share < 1.6 * SHARE_OF_FRAMES
    longest = max(c.body.length_m for _, c in ahead)
    for i, c in ahead:
        gap = c.body.centre_xy[0] - poses[i, 0] - c.body.length_m / 2
        assert GAP_RANGE_M[0] - 1e-6 <= gap <= GAP_RANGE_M[1] + 1e-6
        assert abs(c.body.centre_xy[1]) < 1e-9 and abs(c.yaw_rad) < 1e-9
    assert longest <= max(v[0] for v in VEHICLES)
    stretches = np.diff(np.concatenate([[0], [c is not None for c in leads], [0]]).astype(int))
    assert 3 <= int((stretches == 1).sum()) <= 60  # stretches, not single frames
    assert lead_vehicles(poses, np.random.default_rng(5))[ahead[0][0]].body.centre_xy == ahead[0][1].body.centre_xy


def test_a_vehicle_close_ahead_hides_the_road_in_the_camera():
    albedo = np.full((400, 400, 3), 90, dtype=np.uint8)
    labels = np.full((400, 400), int(Label.ROAD), dtype=np.uint8)
    town = flat_town(albedo, labels, 0.25)
    K = np.array([[200.0, 0.0, 128.0], [0.0, 200.0, 32.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looking east (+x)
    T[:3, 3] = [0.0, 0.0, 1.65]
    car = make_car(1, 8.0 + 2.75, 0.0, 0.0, (200, 30, 30), CarVisibility.GROUND_ONLY, *VEHICLES[1])  # a van 8 m ahead
    plain = render_camera(town, T, K, 256, 64, scene=build_scene(town, 0.0))
    ahead = render_camera(town, T, K, 256, 64, scene=build_scene(town, 0.0, extra_cars=[car]))
    centre = (slice(20, 64), slice(110, 146))
    assert (plain.labels[centre] == Label.CAR).mean() == 0.0
    assert (ahead.labels[centre] == Label.CAR).mean() > 0.5
