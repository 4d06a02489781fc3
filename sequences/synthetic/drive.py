"""Drives through a town: right-hand lanes, smooth turns, a speed profile, frames at a fixed rate.

A route is a random walk over the town's lane graph (straight on more often than
turning; never a U-turn). Its path (lanes + intersection connectors) is resampled
every 0.25 m; the speed is limited by a slowly varying cruise speed and by the
curvature (lateral acceleration), then smoothed with acceleration/deceleration
limits. Frame k is at time k / frame_rate_hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .shapes import path_yaw, polyline_cumlength, polyline_sample
from .town import Town

_STEP_M = 0.25
_LATERAL_ACCEL_MPS2 = 2.0
_ACCEL_MPS2 = 1.2
_DECEL_MPS2 = 2.0
_MIN_SPEED_MPS = 2.0


@dataclass(frozen=True, eq=False)
class DriveTrajectory:
    """Body poses on the ground plane at the frame times.

    ``poses`` (N, 3) holds x_m, y_m (town frame) and yaw_rad (counter-clockwise
    from east, unwrapped) of the body origin; the body height is the caller's.
    """

    times_s: np.ndarray  # (N,)
    poses: np.ndarray  # (N, 3)
    speeds_mps: np.ndarray  # (N,)
    path_xy: np.ndarray  # (M, 2) the driven path, every 0.25 m
    path_s_m: np.ndarray  # (M,) arc length along path_xy
    lane_ids: tuple[int, ...]  # the route through the town's road graph
    seed: int

    @property
    def n_frames(self) -> int:
        return int(self.times_s.shape[0])


def _curvature(yaw: np.ndarray, step_m: float) -> np.ndarray:
    k = np.gradient(yaw, step_m)
    # smooth over ~2 m so that Bezier joints do not spike
    w = max(1, int(round(2.0 / step_m)))
    kernel = np.ones(2 * w + 1) / (2 * w + 1)
    return np.convolve(np.pad(k, w, mode="edge"), kernel, mode="valid")


def speed_profile(curvature_per_m: np.ndarray, cruise_mps: np.ndarray, step_m: float, v0_mps: float | None = None) -> np.ndarray:
    """(M,) speeds along a path: curvature limit, then forward (accel) and backward (decel) passes."""
    v = np.minimum(cruise_mps, np.sqrt(_LATERAL_ACCEL_MPS2 / np.maximum(np.abs(curvature_per_m), 1e-6)))
    v = np.maximum(v, _MIN_SPEED_MPS)
    if v0_mps is not None:
        v[0] = min(v[0], v0_mps)
    v2 = v * v
    for i in range(1, v2.size):
        v2[i] = min(v2[i], v2[i - 1] + 2 * _ACCEL_MPS2 * step_m)
    for i in range(v2.size - 2, -1, -1):
        v2[i] = min(v2[i], v2[i + 1] + 2 * _DECEL_MPS2 * step_m)
    return np.sqrt(v2)


def plan_drive(town: Town, n_frames: int, frame_rate_hz: float, seed: int, speed_mps: float = 9.0) -> DriveTrajectory:
    """A deterministic drive of ``n_frames`` frames at ``frame_rate_hz`` through ``town``."""
    graph = town.road_graph
    if not graph.lanes:
        raise ValueError("the town has no drivable lanes (too small a town?)")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD21E]))
    duration = max(n_frames - 1, 1) / frame_rate_hz
    need_m = duration * speed_mps * 1.3 + 60.0
    start_lane = int(rng.integers(len(graph.lanes)))
    lane0_len = float(polyline_cumlength(graph.lanes[start_lane].centreline_xy)[-1])
    start_frac = float(rng.uniform(0.0, 0.6))
    phases = rng.uniform(0.0, 2 * np.pi, 2)
    waves = rng.uniform(150.0, 400.0, 2)
    amp = float(rng.uniform(0.08, 0.18))
    route_seed = int(rng.integers(0, 2**63))
    min_len = need_m + lane0_len
    while True:
        # the same route seed with a longer length extends the same route
        route = graph.random_route(np.random.default_rng(route_seed), min_len, start_lane=start_lane)
        path = graph.route_path(route, step_m=_STEP_M)
        s = polyline_cumlength(path)
        s0 = start_frac * lane0_len
        keep = s >= s0
        path, s = path[keep], s[keep] - s0
        yaw = path_yaw(path)
        cruise = speed_mps * (
            1.0 + amp * (0.6 * np.sin(2 * np.pi * s / waves[0] + phases[0]) + 0.4 * np.sin(2 * np.pi * s / waves[1] + phases[1]))
        )
        v = speed_profile(_curvature(yaw, _STEP_M), cruise, _STEP_M)
        dt = 2.0 * np.diff(s) / (v[1:] + v[:-1])
        t = np.concatenate([[0.0], np.cumsum(dt)])
        if t[-1] >= duration:
            break
        min_len *= 1.6
    times = np.arange(n_frames, dtype=np.float64) / frame_rate_hz
    s_f = np.interp(times, t, s)
    xy, _ = polyline_sample(path, s, s_f)
    yaw_f = np.interp(s_f, s, yaw)
    v_f = np.interp(s_f, s, v)
    return DriveTrajectory(times, np.column_stack([xy, yaw_f]), v_f, path, s, tuple(route), int(seed))


def plan_drives(town: Town, n_drives: int, n_frames: int, frame_rate_hz: float, seed: int, speed_mps: float = 9.0) -> list[DriveTrajectory]:
    """``n_drives`` independent drives through one town (seeds derived from ``seed``)."""
    seeds = np.random.SeedSequence([int(seed), 0xD21F]).generate_state(n_drives, dtype=np.uint32)
    return [plan_drive(town, n_frames, frame_rate_hz, int(s), speed_mps) for s in seeds]


def path_heading_error_rad(trajectory: DriveTrajectory) -> np.ndarray:
    """(N-1,) difference between the mean yaw of consecutive poses and the chord between them (for checks)."""
    d = np.diff(trajectory.poses[:, :2], axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    mid_yaw = 0.5 * (trajectory.poses[:-1, 2] + trajectory.poses[1:, 2])
    return (mid_yaw - heading + math.pi) % (2 * math.pi) - math.pi
