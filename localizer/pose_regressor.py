"""The rotation stage's pose regressor: two Swin transformer layers and two fully connected layers.

Input: the residual between the (normalised) overhead query features and the satellite features,
(B, C, H, W). Output: (B, 3) = (delta_east, delta_north, delta_yaw) in units of the configured prior
(``shift_unit_m`` metres, ``yaw_unit_deg`` degrees), the pose of the query relative to the reference.
Layer 1 attends within windows, layer 2 within windows shifted by half a window (Liu et al., ICCV 2021).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn


@dataclass(frozen=True)
class PoseRegressorConfig:
    in_channels: int = 16
    patch_size: int = 4
    embed_dim: int = 48
    window_size: int = 8
    num_heads: int = 3
    mlp_ratio: float = 4.0
    hidden_dim: int = 128


class WindowAttention(nn.Module):
    """Multi-head self-attention inside non-overlapping windows, with a learned relative position bias."""

    def __init__(self, dim: int, window: int, heads: int) -> None:
        super().__init__()
        self.window, self.heads = window, heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, heads))
        nn.init.trunc_normal_(self.bias_table, std=0.02)
        coords = torch.stack(torch.meshgrid(torch.arange(window), torch.arange(window), indexing="ij")).flatten(1)
        rel = (coords[:, :, None] - coords[:, None, :]).permute(1, 2, 0) + (window - 1)
        self.register_buffer("bias_index", rel[..., 0] * (2 * window - 1) + rel[..., 1], persistent=False)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x (B*nW, w*w, C); mask (nW, w*w, w*w) of 0 / -inf or None."""
        bw, n, c = x.shape
        qkv = self.qkv(x).view(bw, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * self.scale, qkv[1], qkv[2]
        attn = q @ k.transpose(-2, -1) + self.bias_table[self.bias_index].permute(2, 0, 1)[None]
        if mask is not None:
            nw = mask.shape[0]
            attn = attn.view(bw // nw, nw, self.heads, n, n) + mask[None, :, None]
            attn = attn.view(bw, self.heads, n, n)
        out = (attn.softmax(-1) @ v).transpose(1, 2).reshape(bw, n, c)
        return self.proj(out)


def _windows(x: torch.Tensor, w: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * H/w * W/w, w*w, C)."""
    b, h, wd, c = x.shape
    return x.view(b, h // w, w, wd // w, w, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, w * w, c)


def _unwindows(x: torch.Tensor, w: int, b: int, h: int, wd: int) -> torch.Tensor:
    c = x.shape[-1]
    return x.view(b, h // w, wd // w, w, w, c).permute(0, 1, 3, 2, 4, 5).reshape(b, h, wd, c)


class SwinBlock(nn.Module):
    def __init__(self, dim: int, window: int, heads: int, shift: int, mlp_ratio: float) -> None:
        super().__init__()
        self.window, self.shift = window, shift
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, window, heads)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def _shift_mask(self, h: int, w: int, device: torch.device) -> torch.Tensor | None:
        if self.shift == 0:
            return None
        region = torch.zeros(1, h, w, 1, device=device)
        cuts = (slice(0, -self.window), slice(-self.window, -self.shift), slice(-self.shift, None))
        label = 0
        for hs in cuts:
            for ws in cuts:
                region[:, hs, ws] = label
                label += 1
        ids = _windows(region, self.window).squeeze(-1)  # (nW, w*w)
        diff = ids[:, None, :] - ids[:, :, None]
        return torch.zeros_like(diff).masked_fill(diff != 0, float("-inf"))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, H, W, C) -> (B, H, W, C)."""
        b, h, w, _ = x.shape
        y = self.norm1(x)
        if self.shift:
            y = torch.roll(y, (-self.shift, -self.shift), dims=(1, 2))
        y = _unwindows(self.attn(_windows(y, self.window), self._shift_mask(h, w, x.device)), self.window, b, h, w)
        if self.shift:
            y = torch.roll(y, (self.shift, self.shift), dims=(1, 2))
        x = x + y
        return x + self.mlp(self.norm2(x))


class PoseRegressor(nn.Module):
    """(B, C, H, W) residual features -> (B, 3) relative pose in prior units, or (B, 1) the yaw alone (``outputs=1``)."""

    def __init__(self, config: PoseRegressorConfig, outputs: int = 3) -> None:
        super().__init__()
        c = config
        self.config = c
        self.patch_embed = nn.Conv2d(c.in_channels, c.embed_dim, c.patch_size, c.patch_size)
        self.norm0 = nn.LayerNorm(c.embed_dim)
        self.blocks = nn.ModuleList(
            [SwinBlock(c.embed_dim, c.window_size, c.num_heads, shift, c.mlp_ratio) for shift in (0, c.window_size // 2)]
        )
        self.norm = nn.LayerNorm(c.embed_dim)
        self.head = nn.Sequential(nn.Linear(c.embed_dim, c.hidden_dim), nn.GELU(), nn.Linear(c.hidden_dim, outputs))

    def forward(self, residual: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed(residual).permute(0, 2, 3, 1)  # (B, h, w, C)
        _, h, w, _ = x.shape
        win = self.config.window_size
        if h % win or w % win:
            raise ValueError(f"pose regressor: token grid {h}x{w} must be a multiple of the window {win}")
        x = self.norm0(x)
        for block in self.blocks:
            x = block(x)
        return self.head(self.norm(x).mean(dim=(1, 2)))
