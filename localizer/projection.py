"""Ground-plane homography projection of ground-view features into the overhead (satellite) grid.

Inverse warping, no learned parameters: every cell of a north-up overhead grid centred on the body's
ground point is a point on the road plane; it is moved into the camera by the body's heading and the
camera's extrinsics, projected through the intrinsics, and the ground feature map is sampled there.
Cells behind the camera or outside the image are zero, and flagged invalid.

Overhead cell (r, c) of an H x W grid at ``metres_per_cell`` lies (east, north) =
((c - W/2 + 0.5) m, -(r - H/2 + 0.5) m) from the body, the convention of ``sequences.satellite_map.TileGrid``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class OverheadGrid:
    """A north-up grid of cells around the body's ground point."""

    size_hw: tuple[int, int]
    metres_per_cell: float
    centre_en_m: tuple[float, float] = (0.0, 0.0)  # the grid centre's east/north offset from the body's ground point

    def cell_offsets_en(self, device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(H, W, 2) east, north offsets in metres of every cell centre from the body's ground point."""
        h, w = self.size_hw
        cols = (torch.arange(w, device=device, dtype=dtype) - w / 2 + 0.5) * self.metres_per_cell + self.centre_en_m[0]
        rows = -(torch.arange(h, device=device, dtype=dtype) - h / 2 + 0.5) * self.metres_per_cell + self.centre_en_m[1]
        north, east = torch.meshgrid(rows, cols, indexing="ij")
        return torch.stack([east, north], dim=-1)


def ground_plane_pixels(
    grid: OverheadGrid,
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    yaw_rad: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where every overhead cell's road point appears in the image.

    K (B, 3, 3) at the feature map's resolution; T_cam_body (B, 4, 4); body_height_m (B,) the body origin
    above the road; yaw_rad (B,) the body's heading (CCW from east). Returns pixel coordinates (B, H, W, 2)
    (u, v; centres at integers) and the depth in the camera (B, H, W).
    """
    offsets = grid.cell_offsets_en(K.device, K.dtype)  # (H, W, 2)
    c, s = torch.cos(yaw_rad)[:, None, None], torch.sin(yaw_rad)[:, None, None]
    east, north = offsets[..., 0][None], offsets[..., 1][None]
    # World offset -> body frame: rotate by -yaw.
    x_b = c * east + s * north
    y_b = -s * east + c * north
    z_b = -body_height_m[:, None, None].expand_as(x_b)
    pts = torch.stack([x_b, y_b, z_b], dim=-1)  # (B, H, W, 3)
    cam = torch.einsum("bij,bhwj->bhwi", T_cam_body[:, :3, :3], pts) + T_cam_body[:, None, None, :3, 3]
    depth = cam[..., 2]
    pix = torch.einsum("bij,bhwj->bhwi", K, cam)
    uv = pix[..., :2] / depth.clamp_min(1e-6)[..., None]
    return uv, depth


def project_to_overhead(
    features: torch.Tensor,
    grid: OverheadGrid,
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    yaw_rad: torch.Tensor,
    min_depth_m: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground features (B, C, Hf, Wf) -> overhead features (B, C, H, W) and validity mask (B, 1, H, W).

    ``K`` must describe the feature map (intrinsics scaled to its resolution).
    """
    b, _, hf, wf = features.shape
    uv, depth = ground_plane_pixels(grid, K, T_cam_body, body_height_m, yaw_rad)
    u, v = uv[..., 0], uv[..., 1]
    valid = (depth > min_depth_m) & (u >= -0.5) & (u <= wf - 0.5) & (v >= -0.5) & (v <= hf - 0.5)
    # grid_sample with align_corners=False: normalised -1 is the left edge of pixel 0.
    norm = torch.stack([(u + 0.5) / wf * 2 - 1, (v + 0.5) / hf * 2 - 1], dim=-1)
    norm = torch.where(valid[..., None], norm, torch.full_like(norm, -2.0))
    sampled = F.grid_sample(features, norm, mode="bilinear", padding_mode="border", align_corners=False)
    mask = valid[:, None].to(features.dtype)
    return sampled * mask, mask


def overhead_homography(grid: OverheadGrid, K: np.ndarray, T_cam_body: np.ndarray, body_height_m: float, yaw_rad: float) -> np.ndarray:
    """The (3, 3) homography of :func:`ground_plane_pixels` for one heading: grid cell (col, row, 1) -> image
    (u d, v d, d), pixel centres at integers, d the depth in the camera (m).

    The same map as the per-cell computation, as one matrix: cell -> (east, north, 1) (the grid's layout) ->
    body frame (rotated by -yaw, the road ``body_height_m`` below) -> camera -> pixels. OpenCV's
    ``warpPerspective`` with ``WARP_INVERSE_MAP`` samples an image through it.
    """
    h, w = grid.size_hw
    m = grid.metres_per_cell
    cell_to_en = np.array(
        [[m, 0.0, (0.5 - w / 2) * m + grid.centre_en_m[0]], [0.0, -m, (h / 2 - 0.5) * m + grid.centre_en_m[1]], [0.0, 0.0, 1.0]]
    )
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    en_to_body = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, -float(body_height_m)]])
    T = np.asarray(T_cam_body, np.float64)
    en_to_cam = T[:3, :3] @ en_to_body
    en_to_cam[:, 2] += T[:3, 3]  # the translation enters with the homogeneous 1 of (east, north, 1)
    return np.asarray(K, np.float64) @ en_to_cam @ cell_to_en


def warp_to_overhead(
    image: np.ndarray,
    grid: OverheadGrid,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    yaw_rad: float,
    min_depth_m: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_to_overhead` of one (H, W) float32 image at one heading, by OpenCV: -> the overhead view
    (h, w) float32 (zero where invalid) and its validity (h, w) bool.

    The same bilinear samples but for OpenCV's 1/32-pixel quantisation of the sampling position; many times
    faster than the per-cell computation for one image at many headings (the edge alignment's sweep).
    """
    H = overhead_homography(grid, K, T_cam_body, body_height_m, yaw_rad)
    rows, cols = grid.size_hw
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    view = cv2.warpPerspective(np.ascontiguousarray(image, np.float32), H, (cols, rows), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    inside = np.ones(image.shape, np.uint8)  # nearest: pixel (i, j) covers [i - 0.5, i + 0.5], the valid range's ends
    inside = cv2.warpPerspective(inside, H, (cols, rows), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0) > 0
    depth = H[2, 0] * np.arange(cols)[None, :] + (H[2, 1] * np.arange(rows) + H[2, 2])[:, None]  # linear in (col, row)
    valid = inside & (depth > min_depth_m)
    return np.where(valid, view, 0.0).astype(np.float32), valid
