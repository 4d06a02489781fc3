"""The right-hand-traffic lane graph of a road network: directed lanes, connectors through intersections, routes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .road_network import RoadSegment, RoadTopology
from .shapes import cubic_bezier, polyline_cumlength, polyline_offset, polyline_sample, polyline_slice, unit
from .town_config import TownConfig


@dataclass(frozen=True, eq=False)
class DirectedLane:
    """The rightmost travel lane of a segment in one direction, trimmed before the intersections."""

    lane_id: int
    segment_id: int
    from_node: int
    to_node: int
    centreline_xy: np.ndarray  # (K, 2) in travel direction


@dataclass(frozen=True, eq=False)
class LaneConnector:
    """A smooth path through an intersection from the end of one lane to the start of another."""

    from_lane: int
    to_lane: int
    turn: str  # "straight" | "left" | "right"
    turn_angle_rad: float  # counter-clockwise positive
    path_xy: np.ndarray  # (K, 2)


@dataclass(frozen=True, eq=False)
class RoadGraph:
    """Drivable right-hand lanes and the connectors between them (no U-turns, no dead ends)."""

    lanes: tuple[DirectedLane, ...]
    connectors: tuple[LaneConnector, ...]
    successors: dict[int, tuple[int, ...]]  # lane_id -> connector indices

    def random_route(
        self, rng: np.random.Generator, min_length_m: float, start_lane: int | None = None, turn_weights: dict[str, float] | None = None
    ) -> list[int]:
        """A random lane sequence of at least ``min_length_m`` lane length (lane ids)."""
        if not self.lanes:
            raise ValueError("the town has no drivable lanes")
        weights = turn_weights or {"straight": 0.6, "left": 0.2, "right": 0.2}
        lane = int(rng.integers(len(self.lanes))) if start_lane is None else start_lane
        route = [lane]
        total = float(polyline_cumlength(self.lanes[lane].centreline_xy)[-1])
        while total < min_length_m:
            options = self.successors[lane]
            w = np.array([weights.get(self.connectors[c].turn, 0.1) for c in options], dtype=np.float64)
            conn = self.connectors[options[int(rng.choice(len(options), p=w / w.sum()))]]
            lane = conn.to_lane
            route.append(lane)
            total += float(polyline_cumlength(self.lanes[lane].centreline_xy)[-1])
        return route

    def connector_between(self, from_lane: int, to_lane: int) -> LaneConnector:
        for c in self.successors[from_lane]:
            if self.connectors[c].to_lane == to_lane:
                return self.connectors[c]
        raise KeyError((from_lane, to_lane))

    def route_path(self, route: list[int], step_m: float = 0.5) -> np.ndarray:
        """Concatenate lanes and connectors of a route into a (K, 2) polyline resampled every step_m."""
        pieces: list[np.ndarray] = []
        for k, lane in enumerate(route):
            pieces.append(self.lanes[lane].centreline_xy)
            if k + 1 < len(route):
                pieces.append(self.connector_between(lane, route[k + 1]).path_xy)
        pts = np.concatenate(pieces, axis=0)
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
        pts = pts[keep]
        s = polyline_cumlength(pts)
        n = max(2, int(math.ceil(s[-1] / step_m)) + 1)
        out, _ = polyline_sample(pts, s, np.linspace(0.0, s[-1], n))
        return out


def _lane_clearance(topo: RoadTopology, node: int, seg: RoadSegment, cfg: TownConfig) -> float:
    """How far (m) a lane of ``seg`` stops short of ``node``: the crossing road's half width plus a turn radius."""
    return topo.cross_half_width(node, seg.segment_id) + max(cfg.corner_radius_m, 5.5)


def build_road_graph(topo: RoadTopology, cfg: TownConfig) -> RoadGraph:
    """Both directions' rightmost lanes of every drivable segment, joined by Bezier connectors (no U-turns)."""
    lanes: list[DirectedLane] = []
    for seg in topo.segments:
        if not seg.drivable:
            continue
        p = seg.centreline_xy
        for direction in (1, -1):
            q = p if direction == 1 else p[::-1]
            frm, to = (seg.node_a, seg.node_b) if direction == 1 else (seg.node_b, seg.node_a)
            s_cum = polyline_cumlength(q)
            s0 = _lane_clearance(topo, frm, seg, cfg)
            s1 = s_cum[-1] - _lane_clearance(topo, to, seg, cfg)
            part = polyline_slice(q, s_cum, s0, s1)
            ln = polyline_offset(part, -seg.right_lane_offset_m())
            lanes.append(DirectedLane(len(lanes), seg.segment_id, frm, to, ln))
    by_from: dict[int, list[DirectedLane]] = {}
    for ln in lanes:
        by_from.setdefault(ln.from_node, []).append(ln)
    connectors: list[LaneConnector] = []
    successors: dict[int, list[int]] = {ln.lane_id: [] for ln in lanes}
    for lin in lanes:
        A = lin.centreline_xy[-1]
        a = unit(lin.centreline_xy[-1] - lin.centreline_xy[-2])
        for lout in by_from.get(lin.to_node, []):
            if lout.segment_id == lin.segment_id:
                continue  # no U-turns
            B = lout.centreline_xy[0]
            b = unit(lout.centreline_xy[1] - lout.centreline_xy[0])
            phi = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
            dist = float(np.hypot(*(B - A)))
            la = lb = dist / 3.0
            if abs(phi) > np.deg2rad(20.0):
                m = np.array([[a[0], -b[0]], [a[1], -b[1]]])
                ta, tb = np.linalg.solve(m, B - A)
                if ta > 0 and tb > 0:
                    k = (4.0 / 3.0) * math.tan(abs(phi) / 4.0) / math.tan(abs(phi) / 2.0)
                    la, lb = k * ta, k * tb
            path = cubic_bezier(A, A + la * a, B - lb * b, B)
            turn = "straight" if abs(phi) < np.deg2rad(30.0) else ("left" if phi > 0 else "right")
            successors[lin.lane_id].append(len(connectors))
            connectors.append(LaneConnector(lin.lane_id, lout.lane_id, turn, phi, path))
    return RoadGraph(tuple(lanes), tuple(connectors), {k: tuple(v) for k, v in successors.items()})
