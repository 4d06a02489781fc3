"""The street network: a rotated, perturbed grid of roads, its drivable part and the road topology.

Town frame: x east, y north, metres, origin at the town centre. The grid's
roads run along two perpendicular directions rotated by the grid angle; one
central road may be a gently curved avenue; some interior segments are
removed to create T-junctions and merged blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sequences.geometry import wrap_angle_rad

from .shapes import polyline_cumlength, rot90, unit
from .town_config import TownConfig

# --------------------------------------------------------------------------- network elements


@dataclass(frozen=True, eq=False)
class RoadSegment:
    """A road between two intersections; lanes for both directions (right-hand traffic)."""

    segment_id: int
    node_a: int
    node_b: int
    centreline_xy: np.ndarray  # (K, 2) from node_a to node_b
    lanes_per_direction: int
    lane_width_m: float
    parking_width_m: float  # 0 when the road has no parking strips
    sidewalk_width_m: float
    drivable: bool

    @property
    def half_width_m(self) -> float:
        """Centre line to road edge (curb face): lanes plus parking strip."""
        return self.lanes_per_direction * self.lane_width_m + self.parking_width_m

    @property
    def length_m(self) -> float:
        return float(polyline_cumlength(self.centreline_xy)[-1])

    def right_lane_offset_m(self) -> float:
        """Lateral offset (positive = right of travel) of the rightmost travel lane's centre."""
        return self.half_width_m - self.parking_width_m - self.lane_width_m / 2.0


@dataclass(frozen=True, eq=False)
class Intersection:
    """A node of the street grid, the segments that meet there and its markings."""

    node_id: int
    xy: np.ndarray  # (2,)
    segment_ids: tuple[int, ...]
    has_crosswalks: bool
    has_stop_lines: bool


# --------------------------------------------------------------------------- street grid


@dataclass
class _Line:
    """One grid line of roads: its offset along the grid axis, cross-section and optional sine wave."""

    pos_m: float
    lanes: int
    parking_m: float
    sidewalk_m: float
    amp_m: float = 0.0
    wavelength_m: float = 1.0
    phase_rad: float = 0.0

    def offset(self, t: np.ndarray) -> np.ndarray:
        return self.amp_m * np.sin(2 * np.pi * t / self.wavelength_m + self.phase_rad)


def _draw_lines(rng: np.random.Generator, cfg: TownConfig, extent_m: float, spacing: tuple[float, float]) -> list[_Line]:
    lines: list[_Line] = []
    pos = -extent_m + rng.uniform(0.0, spacing[1])
    while pos < extent_m:
        lanes = 2 if rng.random() < cfg.two_lane_probability else 1
        parking = cfg.parking_width_m if rng.random() < cfg.parking_probability else 0.0
        lines.append(_Line(pos, lanes, parking, float(rng.uniform(*cfg.sidewalk_width_range_m))))
        pos += rng.uniform(*spacing)
    return lines


def _build_street_grid(rng: np.random.Generator, cfg: TownConfig) -> tuple[float, list[np.ndarray], list[dict]]:
    """Nodes (xy) and segment dicts of the rotated, perturbed grid."""
    theta = float(rng.uniform(np.deg2rad(10.0), np.deg2rad(80.0)))
    eu = np.array([math.cos(theta), math.sin(theta)])
    ev = np.array([-math.sin(theta), math.cos(theta)])
    half = cfg.size_m / 2.0
    # small towns get proportionally smaller blocks so that they still hold loops to drive
    k = float(np.clip(cfg.size_m / 450.0, 0.6, 1.0))
    length_range = (cfg.block_length_range_m[0] * k, cfg.block_length_range_m[1] * k)
    width_range = (cfg.block_width_range_m[0] * k, cfg.block_width_range_m[1] * k)
    extent = half * math.sqrt(2.0) + length_range[1]
    ulines = _draw_lines(rng, cfg, extent, length_range)  # roads running along ev
    vlines = _draw_lines(rng, cfg, extent, width_range)  # roads running along eu
    if rng.random() < cfg.curved_avenue_probability:
        central = [i for i, ln in enumerate(ulines) if abs(ln.pos_m) < cfg.size_m / 4.0]
        if central:
            ln = ulines[int(rng.choice(central))]
            ln.amp_m = float(rng.uniform(6.0, 14.0))
            ln.wavelength_m = float(rng.uniform(320.0, 520.0))
            ln.phase_rad = float(rng.uniform(0.0, 2 * np.pi))
            ln.lanes = 2
    keep_r = half + cfg.block_length_range_m[1] * 1.1
    node_index: dict[tuple[int, int], int] = {}
    nodes: list[np.ndarray] = []
    for i, ul in enumerate(ulines):
        for j, vl in enumerate(vlines):
            u = ul.pos_m + float(ul.offset(np.array(vl.pos_m)))
            xy = u * eu + vl.pos_m * ev
            if abs(xy[0]) <= keep_r and abs(xy[1]) <= keep_r:
                node_index[(i, j)] = len(nodes)
                nodes.append(xy)
    segs: list[dict] = []
    for i, ul in enumerate(ulines):
        for j in range(len(vlines) - 1):
            a, b = node_index.get((i, j)), node_index.get((i, j + 1))
            if a is None or b is None:
                continue
            v0, v1 = vlines[j].pos_m, vlines[j + 1].pos_m
            n = 2 if ul.amp_m == 0.0 else max(2, int(math.ceil((v1 - v0) / 5.0)) + 1)
            v = np.linspace(v0, v1, n)
            pts = (ul.pos_m + ul.offset(v))[:, None] * eu + v[:, None] * ev
            segs.append(dict(a=a, b=b, pts=pts, lanes=ul.lanes, parking=ul.parking_m, sidewalk=ul.sidewalk_m))
    for j, vl in enumerate(vlines):
        for i in range(len(ulines) - 1):
            a, b = node_index.get((i, j)), node_index.get((i + 1, j))
            if a is None or b is None:
                continue
            segs.append(dict(a=a, b=b, pts=np.stack([nodes[a], nodes[b]]), lanes=vl.lanes, parking=vl.parking_m, sidewalk=vl.sidewalk_m))
    # remove some interior segments (creates T-junctions and merged blocks)
    deg = np.zeros(len(nodes), dtype=np.int64)
    for s in segs:
        deg[s["a"]] += 1
        deg[s["b"]] += 1
    interior = [k for k, s in enumerate(segs) if max(np.abs(nodes[s["a"]]).max(), np.abs(nodes[s["b"]]).max()) < half]
    n_remove = int(round(cfg.missing_segment_fraction * len(interior)))
    removed: set[int] = set()
    for k in rng.permutation(interior):
        if len(removed) >= n_remove:
            break
        s = segs[int(k)]
        if deg[s["a"]] >= 3 and deg[s["b"]] >= 3:
            removed.add(int(k))
            deg[s["a"]] -= 1
            deg[s["b"]] -= 1
    segs = [s for k, s in enumerate(segs) if k not in removed]
    return theta, nodes, segs


# --------------------------------------------------------------------------- drivable network


def _largest_component(n_nodes: int, edges: list[tuple[int, int]]) -> set[int]:
    """Indices of the edges in the connected component with the most edges (union-find)."""
    parent = list(range(n_nodes))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
    counts: dict[int, int] = {}
    for a, _ in edges:
        counts[find(a)] = counts.get(find(a), 0) + 1
    if not counts:
        return set()
    best = max(sorted(counts), key=lambda r: counts[r])
    return {k for k, (a, _) in enumerate(edges) if find(a) == best}


def _select_drivable(nodes: list[np.ndarray], segs: list[dict], cfg: TownConfig) -> list[bool]:
    """Segments of the drivable network: inside the drive margin, no dead ends, largest component.

    If the margin leaves no loop (small towns), it is relaxed step by step.
    """
    for margin in (cfg.drive_margin_m, cfg.drive_margin_m / 2.0, 5.0):
        ok = _select_drivable_with_margin(nodes, segs, cfg, margin)
        if sum(ok) >= 3:
            return ok
    return ok


def _select_drivable_with_margin(nodes: list[np.ndarray], segs: list[dict], cfg: TownConfig, margin_m: float) -> list[bool]:
    inner = cfg.size_m / 2.0 - margin_m
    ok = [bool(np.abs(nodes[s["a"]]).max() <= inner and np.abs(nodes[s["b"]]).max() <= inner) for s in segs]
    while True:
        # a segment must be long enough for both clearances and a straight stretch
        hw = [s["lanes"] * cfg.lane_width_m + s["parking"] for s in segs]
        incident: dict[int, list[int]] = {}
        for k, s in enumerate(segs):
            incident.setdefault(s["a"], []).append(k)
            incident.setdefault(s["b"], []).append(k)
        for k, s in enumerate(segs):
            if not ok[k]:
                continue
            length = float(polyline_cumlength(s["pts"])[-1])
            clear = 0.0
            for n in (s["a"], s["b"]):
                others = [hw[j] for j in incident[n] if j != k]
                clear += (max(others) if others else 0.0) + max(cfg.corner_radius_m, 5.5)
            if length < clear + 10.0:
                ok[k] = False
        deg: dict[int, int] = {}
        for k, s in enumerate(segs):
            if ok[k]:
                deg[s["a"]] = deg.get(s["a"], 0) + 1
                deg[s["b"]] = deg.get(s["b"], 0) + 1
        changed = False
        for k, s in enumerate(segs):
            if ok[k] and (deg[s["a"]] < 2 or deg[s["b"]] < 2):
                ok[k] = False
                changed = True
        if not changed:
            break
    idx = [k for k in range(len(segs)) if ok[k]]
    comp = _largest_component(len(nodes), [(segs[k]["a"], segs[k]["b"]) for k in idx])
    keep = {idx[j] for j in comp}
    return [k in keep for k in range(len(segs))]


# --------------------------------------------------------------------------- topology


class RoadTopology:
    """The road network's nodes (2,) and segments, with per-node incident segments and crossing widths."""

    def __init__(self, nodes: list[np.ndarray], segments: list[RoadSegment]):
        self.nodes = nodes
        self.segments = segments
        self.incident: list[list[int]] = [[] for _ in nodes]
        for s in segments:
            self.incident[s.node_a].append(s.segment_id)
            self.incident[s.node_b].append(s.segment_id)

    def cross_half_width(self, node: int, seg_id: int) -> float:
        """The widest half width (m) of the other segments at ``node`` (0 at a dead end)."""
        others = [self.segments[k].half_width_m for k in self.incident[node] if k != seg_id]
        return max(others) if others else 0.0

    def cross_outer_width(self, node: int, seg_id: int, curb_m: float) -> float:
        """Like :meth:`cross_half_width`, out to the back of the sidewalk."""
        others = [self.segments[k].half_width_m + curb_m + self.segments[k].sidewalk_width_m for k in self.incident[node] if k != seg_id]
        return max(others) if others else 0.0

    def direction_from(self, node: int, seg: RoadSegment) -> np.ndarray:
        """(2,) unit direction in which ``seg`` leaves ``node``."""
        p = seg.centreline_xy
        return unit(p[1] - p[0]) if seg.node_a == node else unit(p[-2] - p[-1])


def fillet_polygons(topo: RoadTopology, node: int, extra_m: float, radius_m: float) -> list[np.ndarray]:
    """Rounded road corners at an intersection (road edge offset by ``extra_m``)."""
    inc = [topo.segments[k] for k in topo.incident[node]]
    if len(inc) < 2:
        return []
    c = topo.nodes[node]
    dirs = [topo.direction_from(node, s) for s in inc]
    ang = np.array([math.atan2(d[1], d[0]) for d in dirs])
    order = np.argsort(ang)
    out: list[np.ndarray] = []
    for k in range(len(order)):
        i, j = int(order[k]), int(order[(k + 1) % len(order)])
        gap = float((ang[j] - ang[i]) % (2 * np.pi))
        if gap > np.deg2rad(150.0) or gap < np.deg2rad(20.0):
            continue
        n1, n2 = rot90(dirs[i]), rot90(dirs[j])
        h1, h2 = inc[i].half_width_m + extra_m, inc[j].half_width_m + extra_m
        r = radius_m - extra_m
        m = np.stack([n1, -n2])
        F = np.linalg.solve(m, np.array([h1 + r, h2 + r]))
        Q = np.linalg.solve(m, np.array([h1, h2]))
        t1, t2 = F - r * n1, F + r * n2
        a1 = math.atan2(*(t1 - F)[::-1])
        da = float(wrap_angle_rad(math.atan2(*(t2 - F)[::-1]) - a1))
        arc_a = a1 + np.linspace(0.0, da, 12)
        arc = F + r * np.stack([np.cos(arc_a), np.sin(arc_a)], axis=1)
        out.append(np.concatenate([Q[None], arc], axis=0) + c)
    return out


def build_road_network(rng: np.random.Generator, cfg: TownConfig) -> tuple[float, RoadTopology, list[Intersection]]:
    """The grid rotation (rad), the road topology and the intersections of a new street network.

    The grid is redrawn in the rare case that its drivable part holds no loop to drive.
    """
    for _attempt in range(8):
        theta, nodes, raw = _build_street_grid(rng, cfg)
        drivable = _select_drivable(nodes, raw, cfg)
        if sum(drivable) >= 3:
            break
    segments = [
        RoadSegment(k, s["a"], s["b"], s["pts"], s["lanes"], cfg.lane_width_m, s["parking"], s["sidewalk"], drivable[k])
        for k, s in enumerate(raw)
    ]
    topo = RoadTopology(nodes, segments)
    inters = [
        Intersection(
            k,
            nodes[k],
            tuple(topo.incident[k]),
            bool(len(topo.incident[k]) >= 3 and rng.random() < cfg.crosswalk_probability),
            bool(len(topo.incident[k]) >= 3 and rng.random() < cfg.stop_line_probability),
        )
        for k in range(len(nodes))
    ]
    return theta, topo, inters
