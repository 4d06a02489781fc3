"""The two training objectives.

Rotation stage (self-supervised): L1 on (delta_east, delta_north, delta_yaw) in prior units (the paper's L_1).
Translation stage (weakly supervised, the paper's Eq. 3 and 4): for B ground images and their B satellite
tiles, the B x B similarity maps; each ground image's own tile is its positive, the others negatives:

    L_2 = mean_g mean_{s != g} log(1 + exp(alpha * (max S[g, s] - max S[g, g])))
    L_3 = mean_g | max S[g, g] - max S[g, g][window of radius ceil(d / mpp) cells around the label] |
    L   = L_2 + lambda * L_3
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def rotation_l1_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, 3) predictions and targets in prior units -> scalar: sum over the three terms, mean over the batch."""
    return (predicted - target).abs().sum(dim=1).mean()


def contrastive_loss(similarity: torch.Tensor, alpha: float = 10.0) -> torch.Tensor:
    """similarity (B, B, h, w), [g, s] = ground g against satellite s -> scalar L_2."""
    b = similarity.shape[0]
    if similarity.shape[1] != b or b < 2:
        raise ValueError(f"contrastive_loss: expected (B, B, h, w) maps with B >= 2, got {tuple(similarity.shape)}")
    peak = similarity.flatten(2).amax(dim=2)  # (B, B)
    positive = peak.diagonal()[:, None]
    off_diagonal = ~torch.eye(b, dtype=torch.bool, device=similarity.device)
    return F.softplus(alpha * (peak - positive))[off_diagonal].mean()


def label_window_loss(positive_maps: torch.Tensor, label_rc: torch.Tensor, radius_m: float, metres_per_cell: float) -> torch.Tensor:
    """positive_maps (B, h, w); label_rc (B, 2) the label's (row, col) cell -> scalar L_3 (radius ceil(d / mpp) cells)."""
    b, h, w = positive_maps.shape
    radius = int(math.ceil(radius_m / metres_per_cell))
    rows = torch.arange(h, device=positive_maps.device)[None, :, None]
    cols = torch.arange(w, device=positive_maps.device)[None, None, :]
    r0, c0 = label_rc[:, 0].round()[:, None, None], label_rc[:, 1].round()[:, None, None]
    inside = ((rows - r0).abs() <= radius) & ((cols - c0).abs() <= radius)
    global_max = positive_maps.flatten(1).amax(dim=1)
    local_max = positive_maps.masked_fill(~inside, float("-inf")).flatten(1).amax(dim=1)
    return (global_max - local_max).abs().mean()


def translation_loss(
    similarity: torch.Tensor,
    label_rc: torch.Tensor | None,
    alpha: float = 10.0,
    lambda_weight: float = 0.0,
    radius_m: float = 5.0,
    metres_per_cell: float = 1.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L = L_2 + lambda L_3; returns the loss and its parts for logging."""
    l2 = contrastive_loss(similarity, alpha)
    parts = {"contrastive": float(l2.detach())}
    if lambda_weight == 0.0 or label_rc is None:
        return l2, parts
    positives = similarity.diagonal(dim1=0, dim2=1).permute(2, 0, 1)  # (B, h, w)
    l3 = label_window_loss(positives, label_rc, radius_m, metres_per_cell)
    parts["label_window"] = float(l3.detach())
    return l2 + lambda_weight * l3, parts
