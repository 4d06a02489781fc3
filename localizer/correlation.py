"""Confidence-weighted normalized cross-correlation (the paper's Eq. 2), computed by FFT.

For ground kernels ``K_g = C_g * F_g`` (the projected overhead features weighted by their confidence)
and satellite features ``F_s``, the similarity of placing the kernel's top-left cell at satellite cell
(r, c) is

    S(r, c) = sum_{i,j,ch} F_s(r+i, c+j, ch) K_g(i, j, ch)
              / ( sqrt(sum_{i,j,ch} M(i, j) F_s(r+i, c+j, ch)^2) * sqrt(sum_{i,j,ch} K_g(i, j, ch)^2) )

with ``M`` the box of ones (the paper's Eq. 2) or the kernel's valid-projection mask (the satellite window
is then normalised over the cells the ground camera actually sees). Every ground kernel is correlated
with every satellite map of the batch (B_g x B_s maps, as the contrastive loss needs), in one product per
frequency: for the paper's B = 8 batch (64 channels, 128 x 128 features, 51 x 51 kernels) 52-55 times faster
than torch's batched direct convolution on this machine (``benchmarks/correlation.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_EPS = 1e-8


@dataclass(frozen=True)
class CorrelationGrid:
    """Which output cell is which translation.

    The kernel is the crop starting at overhead cell (``crop_row``, ``crop_col``) of an overhead grid laid
    exactly like the satellite feature grid (north up, the camera at its centre). Output cell (r, c) moves
    the overhead grid by (r - crop_row, c - crop_col) cells, so the camera sits
    east ``(c - crop_col) * metres_per_cell`` and north ``-(r - crop_row) * metres_per_cell`` of the satellite
    tile's centre.
    """

    size_hw: tuple[int, int]
    crop_row: int
    crop_col: int
    metres_per_cell: float

    def cell_to_offset_m(self, row: torch.Tensor | float, col: torch.Tensor | float) -> tuple:
        """Output cell coordinates (may be fractional) -> (east_m, north_m) of the camera from the tile centre."""
        return (col - self.crop_col) * self.metres_per_cell, -(row - self.crop_row) * self.metres_per_cell

    def offset_to_cell(self, east_m: torch.Tensor | float, north_m: torch.Tensor | float) -> tuple:
        """(east_m, north_m) from the tile centre -> output cell coordinates (row, col), fractional."""
        return self.crop_row - north_m / self.metres_per_cell, self.crop_col + east_m / self.metres_per_cell


def _correlate_fft(maps: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """Valid cross-correlation summed over channels, every kernel with every map.

    maps (B_s, C, H, W), kernels (B_g, C, kh, kw) -> (B_g, B_s, H - kh + 1, W - kw + 1).
    """
    _, c, h, w = maps.shape
    kh, kw = kernels.shape[-2:]
    fft_shape = (h, w)  # circular correlation; the valid part does not wrap
    maps_f = torch.fft.rfft2(maps, s=fft_shape)  # (B_s, C, H, W/2+1)
    kern_f = torch.fft.rfft2(kernels, s=fft_shape)  # (B_g, C, H, W/2+1)
    # Correlation = convolution with the flipped kernel: multiply by the conjugate spectrum and sum over channels.
    if c == 1:  # one channel: every kernel times every map, by broadcasting
        prod = kern_f.conj()[:, None, 0] * maps_f[None, :, 0]  # (B_g, B_s, H, W/2+1)
    else:
        # One (B_g x C) @ (C x B_s) complex product per frequency (a batched matmul over the frequencies). The
        # spectra only need the channels innermost: torch's channels-last copy does that about twice as fast as a
        # general permutation, and the matmul reads each frequency's (B x C) matrix in place from it (rows
        # H * (W/2+1) * C apart, frequencies C apart), the maps' side transposed.
        fh, fw = kern_f.shape[-2:]  # the spectrum's rows and columns
        a = kern_f.conj().contiguous(memory_format=torch.channels_last)  # memory (B_g, H, W/2+1, C)
        b = maps_f.contiguous(memory_format=torch.channels_last)  # memory (B_s, H, W/2+1, C)
        a = a.permute(2, 3, 0, 1).reshape(fh * fw, a.shape[0], c)  # (H * (W/2+1), B_g, C), a view
        b = b.permute(2, 3, 0, 1).reshape(fh * fw, b.shape[0], c)  # (H * (W/2+1), B_s, C), a view
        prod = torch.bmm(a, b.transpose(1, 2)).view(fh, fw, a.shape[1], b.shape[1]).permute(2, 3, 0, 1)  # (B_g, B_s, H, W/2+1)
    full = torch.fft.irfft2(prod, s=fft_shape)
    return full[..., : h - kh + 1, : w - kw + 1]


def channel_energy(x: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> (B, 1, H, W): the sum over channels of x^2, one multiply-add per channel (2-3x faster
    here than ``(x * x).sum(1)``, which reduces across the strided channel axis)."""
    acc = x[:, :1] * x[:, :1]
    for ch in range(1, x.shape[1]):
        acc = acc.addcmul(x[:, ch : ch + 1], x[:, ch : ch + 1])
    return acc


def weighted_ncc(
    satellite: torch.Tensor,
    ground_kernels: torch.Tensor,
    satellite_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Normalized cross-correlation of every ground kernel with every satellite map.

    satellite (B_s, C, H, W) features; ground_kernels (B_g, C, kh, kw) = confidence * projected features
    (zero where the camera sees nothing); satellite_mask (B_g, 1, kh, kw) the weights M of the satellite
    window's norm, or None for the box of ones. Returns (B_g, B_s, H - kh + 1, W - kw + 1) in [-1, 1].
    """
    if satellite.dim() != 4 or ground_kernels.dim() != 4 or satellite.shape[1] != ground_kernels.shape[1]:
        raise ValueError(
            f"weighted_ncc: expected satellite (B, C, H, W) and kernels (B, C, kh, kw) with equal C, "
            f"got {tuple(satellite.shape)} and {tuple(ground_kernels.shape)}"
        )
    numerator = _correlate_fft(satellite, ground_kernels)
    energy = channel_energy(satellite)  # (B_s, 1, H, W)
    if satellite_mask is None:
        # A box sum of the energy, the same for every kernel: integral image, exact.
        kh, kw = ground_kernels.shape[-2:]
        sat_sq = _box_sum(energy, kh, kw)[:, 0].unsqueeze(0)  # (1, B_s, h', w')
    else:
        sat_sq = _correlate_fft(energy, satellite_mask)  # (B_g, B_s, h', w')
    kernel_norm = ground_kernels.flatten(1).norm(dim=1).view(-1, 1, 1, 1)
    return numerator / (torch.sqrt(sat_sq.clamp_min(0.0)) * kernel_norm + _EPS)


def _box_sum(x: torch.Tensor, kh: int, kw: int) -> torch.Tensor:
    """(B, 1, H, W) -> (B, 1, H - kh + 1, W - kw + 1) sums over every kh x kw window (float64 integral image)."""
    ii = torch.nn.functional.pad(x.double().cumsum(-1).cumsum(-2), (1, 0, 1, 0))
    s = ii[..., kh:, kw:] - ii[..., :-kh, kw:] - ii[..., kh:, :-kw] + ii[..., :-kh, :-kw]
    return s.to(x.dtype)


def direct_weighted_ncc(satellite: torch.Tensor, ground_kernels: torch.Tensor, satellite_mask: torch.Tensor | None = None) -> torch.Tensor:
    """The same as :func:`weighted_ncc` by direct convolution (the paper's way): slow, for reference and benchmarks."""
    numerator = torch.nn.functional.conv2d(satellite, ground_kernels).transpose(0, 1)  # (B_g, B_s, h', w')
    energy = (satellite * satellite).sum(dim=1, keepdim=True)
    if satellite_mask is None:
        satellite_mask = torch.ones_like(ground_kernels[:, :1])
    sat_sq = torch.nn.functional.conv2d(energy, satellite_mask).transpose(0, 1)
    kernel_norm = ground_kernels.flatten(1).norm(dim=1).view(-1, 1, 1, 1)
    return numerator / (torch.sqrt(sat_sq.clamp_min(0.0)) * kernel_norm + _EPS)


def subpixel_peak(similarity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Peak of each map, refined below one cell by a parabola through its neighbours on each axis.

    similarity (..., H, W) -> (row, col, value), each (...); rows/cols fractional, clamped to the map.
    """
    *lead, h, w = similarity.shape
    flat = similarity.reshape(-1, h, w)
    idx = flat.flatten(1).argmax(dim=1)
    r, c = idx // w, idx % w
    n = torch.arange(flat.shape[0], device=flat.device)

    def offset(minus: torch.Tensor, centre: torch.Tensor, plus: torch.Tensor) -> torch.Tensor:
        denom = minus - 2 * centre + plus
        delta = 0.5 * (minus - plus) / torch.where(denom.abs() > 1e-12, denom, torch.full_like(denom, -1e-12))
        return delta.clamp(-0.5, 0.5)

    rm, rp = (r - 1).clamp(0, h - 1), (r + 1).clamp(0, h - 1)
    cm, cp = (c - 1).clamp(0, w - 1), (c + 1).clamp(0, w - 1)
    centre = flat[n, r, c]
    dr = torch.where((r > 0) & (r < h - 1), offset(flat[n, rm, c], centre, flat[n, rp, c]), torch.zeros_like(centre))
    dc = torch.where((c > 0) & (c < w - 1), offset(flat[n, r, cm], centre, flat[n, r, cp]), torch.zeros_like(centre))
    shape = tuple(lead)
    return (r + dr).reshape(shape), (c + dc).reshape(shape), centre.reshape(shape)
