"""Satellite-satellite pseudo pairs for the self-supervised rotation stage.

A reference tile is the north-up satellite image around a (prior) position ``p``. The query imitates a
ground image projected to the overhead view at the prior heading ``psi``: it is the satellite image
around the true camera position ``p + t`` seen with the true heading ``psi + dtheta`` but laid out with
the prior heading, then masked to the camera's field-of-view wedge. A query cell at offset ``q``
(east, north metres from the grid centre) shows the world point ``p + t + R(dtheta) q``.
The regressor learns (t_east, t_north, dtheta) from such pairs; at inference the query is the real
projected ground view.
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


def fov_wedge_mask(grid: OverheadGrid, heading_rad: torch.Tensor, half_fov_rad: float, min_range_m: float = 6.0) -> torch.Tensor:
    """(B,) headings -> (B, 1, H, W) 1 inside the camera's horizontal field of view, beyond ``min_range_m``."""
    offsets = grid.cell_offsets_en(heading_rad.device)  # (H, W, 2)
    bearing = torch.atan2(offsets[..., 1], offsets[..., 0])[None]
    dist = offsets.norm(dim=-1)[None]
    diff = torch.remainder(bearing - heading_rad[:, None, None] + math.pi, 2 * math.pi) - math.pi
    return ((diff.abs() <= half_fov_rad) & (dist >= min_range_m)).float()[:, None]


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
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """satellite (B, 3, Hs, Ws) north-up around the priors (larger than ``grid`` by the shift range).

    Returns (query (B, 3, H, W), reference (B, 3, H, W), query mask (B, 1, H, W), target (B, 3)) with the
    target (t_east, t_north, dtheta) in prior units (``max_shift_m``, ``max_shift_m``, ``max_yaw_deg``).
    """
    b = satellite.shape[0]
    unit = torch.rand(b, 3, generator=generator) * 2 - 1
    shift = unit[:, :2] * prior.max_shift_m
    dtheta = unit[:, 2] * math.radians(prior.max_yaw_deg)
    zeros = torch.zeros(b)
    reference = warp_north_up(satellite, satellite_mpp, grid, torch.zeros(b, 2), zeros)
    mask = fov_wedge_mask(grid, heading_rad, half_fov_rad)
    query = warp_north_up(satellite, satellite_mpp, grid, shift, dtheta) * mask
    return query, reference, mask, unit
