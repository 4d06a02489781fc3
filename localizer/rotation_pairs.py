"""Satellite-satellite pseudo pairs for the self-supervised rotation stage.

A reference tile is the north-up satellite image around a (prior) position ``p``. The query imitates a
ground image projected to the overhead view at the prior heading ``psi``: it is the satellite image
around the true camera position ``p + t`` seen with the true heading ``psi + dtheta`` but laid out with
the prior heading, then masked to the camera's field-of-view wedge. A query cell at offset ``q``
(east, north metres from the grid centre) shows the world point ``p + t + R(dtheta) q``.
The regressor learns (t_east, t_north, dtheta) from such pairs; at inference the query is the real
projected ground view.

Two layouts (:class:`RotationStageConfig`): ``north``, the paper's, lays both grids north up, so the wedge points
wherever the prior heading does; ``aligned`` turns both grids to the prior heading (its direction up), so the
wedge always lies ahead and the shift is drawn along and across the prior heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from localizer.projection import OverheadGrid


@dataclass(frozen=True)
class PriorRange:
    """The coarse prior the rotation stage is trained to undo (the paper's defaults: +-20 m, +-10 deg)."""

    max_shift_m: float = 20.0
    max_yaw_deg: float = 10.0


ROTATION_LAYOUTS = ("north", "aligned")
ROTATION_RESIDUALS = ("paper", "masked", "concat")
ROTATION_OUTPUTS = ("pose", "yaw")


@dataclass(frozen=True)
class RotationStageConfig:
    """How the rotation stage lays out and compares its two views, and what it regresses (the defaults: the
    paper's; the settings the experiment in docs/method.md found: ``benchmarks/configs/train_rotation_aligned.json``)."""

    layout: str = "north"  # "north": north-up grids (the paper); "aligned": grids turned to the prior heading
    # "paper": the query masked to its view, each side normalised over its whole C x H x W; "masked": both sides
    # masked to the query's view and scaled to unit RMS there, so an aligned pair gives a zero residual; "concat":
    # those two sides stacked as 2C channels, no difference taken (the regressor's in_channels must be 2C)
    residual: str = "paper"
    outputs: str = "pose"  # "pose": east, north and yaw (the paper's L1 on all three); "yaw": the heading alone
    pair_shift_m: float | None = None  # training pairs' shift range per axis; None: the prior's max_shift_m

    def __post_init__(self) -> None:
        for name, options in (("layout", ROTATION_LAYOUTS), ("residual", ROTATION_RESIDUALS), ("outputs", ROTATION_OUTPUTS)):
            if getattr(self, name) not in options:
                raise ValueError(f"RotationStageConfig.{name}: {getattr(self, name)!r}; expected one of {', '.join(options)}")
        if self.pair_shift_m is not None and not self.pair_shift_m >= 0:
            raise ValueError(f"RotationStageConfig.pair_shift_m: {self.pair_shift_m}; expected a number >= 0 or null")

    def shift_range_m(self, prior: PriorRange) -> float:
        return prior.max_shift_m if self.pair_shift_m is None else self.pair_shift_m


def grid_turn_rad(layout: str, prior_yaw_rad: torch.Tensor) -> torch.Tensor:
    """(B,) prior headings -> (B,) how far a layout's grid is turned from north up (CCW): 0 for ``north``, the
    prior heading less 90 deg for ``aligned`` (the heading then points up the grid)."""
    return prior_yaw_rad - math.pi / 2 if layout == "aligned" else torch.zeros_like(prior_yaw_rad)


def turned_en(vectors: torch.Tensor, turn_rad: torch.Tensor) -> torch.Tensor:
    """(B, 2) vectors in a grid turned ``turn_rad`` (B,) CCW from north up -> the same vectors east/north."""
    c, s = torch.cos(turn_rad), torch.sin(turn_rad)
    return torch.stack([c * vectors[:, 0] - s * vectors[:, 1], s * vectors[:, 0] + c * vectors[:, 1]], dim=1)


def view_heading_rad(layout: str, prior_yaw_rad: torch.Tensor) -> torch.Tensor:
    """(B,) prior headings -> (B,) the direction the camera looks in the layout's grid (CCW from the grid's east)."""
    return prior_yaw_rad - grid_turn_rad(layout, prior_yaw_rad)


def fov_wedge_mask(
    grid: OverheadGrid, heading_rad: torch.Tensor, half_fov_rad: float, min_range_m: float = 6.0, max_range_m: float = math.inf
) -> torch.Tensor:
    """(B,) headings -> (B, 1, H, W) 1 inside the camera's horizontal field of view, between ``min_range_m`` and
    ``max_range_m``."""
    offsets = grid.cell_offsets_en(heading_rad.device)  # (H, W, 2)
    bearing = torch.atan2(offsets[..., 1], offsets[..., 0])[None]
    dist = offsets.norm(dim=-1)[None]
    diff = torch.remainder(bearing - heading_rad[:, None, None] + math.pi, 2 * math.pi) - math.pi
    return ((diff.abs() <= half_fov_rad) & (dist >= min_range_m) & (dist <= max_range_m)).float()[:, None]


def view_range_m(grid: OverheadGrid, layout: str) -> float:
    """How far the query's wedge reaches: the whole grid north up; in the ``aligned`` layout the disc inside the
    grid, the part of a turned north-up tile that is never off the tile."""
    return math.inf if layout == "north" else min(grid.size_hw) * grid.metres_per_cell / 2


def warp_north_up(
    source: torch.Tensor, source_mpp: float, grid: OverheadGrid, shift_en_m: torch.Tensor, dtheta_rad: torch.Tensor
) -> torch.Tensor:
    """Sample ``source`` (B, C, Hs, Ws), a north-up image centred on ``p``, at ``p + shift + R(dtheta) q``.

    shift_en_m (B, 2), dtheta_rad (B,) -> (B, C, H, W) on ``grid``. Zero outside the source.
    """
    offsets = grid.cell_offsets_en(source.device, source.dtype)  # (H, W, 2)
    c, s = torch.cos(dtheta_rad)[:, None, None], torch.sin(dtheta_rad)[:, None, None]
    east = shift_en_m[:, 0, None, None] + c * offsets[..., 0] - s * offsets[..., 1]
    north = shift_en_m[:, 1, None, None] + s * offsets[..., 0] + c * offsets[..., 1]
    hs, ws = source.shape[-2:]
    # North-up source: col = east / mpp + Ws/2 - 0.5, row = -north / mpp + Hs/2 - 0.5 (pixel centres).
    u = east / source_mpp + ws / 2 - 0.5
    v = -north / source_mpp + hs / 2 - 0.5
    norm = torch.stack([(u + 0.5) / ws * 2 - 1, (v + 0.5) / hs * 2 - 1], dim=-1)
    return F.grid_sample(source, norm, mode="bilinear", padding_mode="zeros", align_corners=False)


def make_pseudo_pairs(
    satellite: torch.Tensor,
    satellite_mpp: float,
    grid: OverheadGrid,
    heading_rad: torch.Tensor,
    prior: PriorRange,
    half_fov_rad: float,
    generator: torch.Generator,
    stage: RotationStageConfig | None = None,
    min_range_m: float = 6.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """satellite (B, 3, Hs, Ws) north-up around the priors (larger than ``grid`` by the shift range), heading_rad (B,)
    the prior headings.

    Returns (query (B, 3, H, W), reference (B, 3, H, W), query mask (B, 1, H, W), target (B, 3)) with the target
    (shift along the grid's east, along its north, dtheta) in prior units (``max_shift_m``, ``max_shift_m``,
    ``max_yaw_deg``); the shift is drawn within ``stage.shift_range_m`` per axis. In the ``aligned`` layout the
    grid's north is the prior heading.
    """
    stage = stage or RotationStageConfig()
    b = satellite.shape[0]
    unit = torch.rand(b, 3, generator=generator) * 2 - 1
    unit[:, :2] *= stage.shift_range_m(prior) / prior.max_shift_m if prior.max_shift_m else 0.0
    turn = grid_turn_rad(stage.layout, heading_rad)
    shift_en = turned_en(unit[:, :2] * prior.max_shift_m, turn)
    dtheta = unit[:, 2] * math.radians(prior.max_yaw_deg)
    reference = warp_north_up(satellite, satellite_mpp, grid, torch.zeros(b, 2), turn)
    mask = fov_wedge_mask(grid, view_heading_rad(stage.layout, heading_rad), half_fov_rad, min_range_m, view_range_m(grid, stage.layout))
    query = warp_north_up(satellite, satellite_mpp, grid, shift_en, turn + dtheta) * mask
    return query, reference, mask, unit
