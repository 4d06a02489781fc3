"""Close occluders: a car, van or truck driving just ahead of the camera for stretches of the drive.

On real drives a vehicle a few metres ahead hides much of the road the registration would use. Here a lead vehicle
appears for stretches (:data:`SHARE_OF_FRAMES` of a drive on average), in the ego's lane, a gap of 6-18 m ahead
along the ego's own path that wanders within the stretch. The ground camera and the lidar see it; the satellite
never does.
"""

from __future__ import annotations

import numpy as np

from .objects import Car, CarVisibility, make_car

SHARE_OF_FRAMES = 0.25
STRETCH_FRAMES: tuple[int, int] = (15, 60)
GAP_RANGE_M: tuple[float, float] = (6.0, 18.0)
#: (length, width, height) in metres: a car, a van, a box truck.
VEHICLES: tuple[tuple[float, float, float], ...] = ((4.4, 1.8, 1.5), (5.5, 2.0, 2.4), (8.0, 2.5, 3.4))
_COLOURS = ((235, 235, 235), (30, 30, 34), (150, 150, 156), (170, 30, 30), (40, 70, 140), (200, 190, 160))


def lead_vehicles(poses_xy_yaw: np.ndarray, rng: np.random.Generator, first_id: int = 4_000_000) -> list[Car | None]:
    """Per frame of a drive with ``poses_xy_yaw`` (N, 3), the vehicle ahead of the ego or ``None``."""
    poses = np.asarray(poses_xy_yaw, dtype=np.float64)
    n = len(poses)
    out: list[Car | None] = [None] * n
    if n < 2:
        return out
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])
    mean_stretch = 0.5 * (STRETCH_FRAMES[0] + STRETCH_FRAMES[1])
    mean_gap = mean_stretch * (1.0 - SHARE_OF_FRAMES) / SHARE_OF_FRAMES
    i = int(rng.exponential(mean_gap))
    k = 0
    while i < n:
        length = int(rng.integers(STRETCH_FRAMES[0], STRETCH_FRAMES[1] + 1))
        dims = VEHICLES[int(rng.integers(len(VEHICLES)))]
        colour = _COLOURS[int(rng.integers(len(_COLOURS)))]
        gap = float(rng.uniform(*GAP_RANGE_M))
        for j in range(i, min(n, i + length)):
            gap = float(np.clip(gap + rng.normal(0.0, 0.3), *GAP_RANGE_M))
            target = s[j] + gap + dims[0] / 2
            if target > s[-1]:
                break
            x = float(np.interp(target, s, poses[:, 0]))
            y = float(np.interp(target, s, poses[:, 1]))
            yaw = float(np.interp(target, s, np.unwrap(poses[:, 2])))
            out[j] = make_car(first_id + k, x, y, yaw, colour, CarVisibility.GROUND_ONLY, *dims)
        k += 1
        i += length + int(rng.exponential(mean_gap)) + 1
    return out
