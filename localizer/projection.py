"""Ground-plane homography projection of ground-view features into the overhead (satellite) grid.

Inverse warping, no learned parameters: every cell of a north-up overhead grid centred on the body's
ground point is a point on the road plane; it is moved into the camera by the body's heading and the
camera's extrinsics, projected through the intrinsics, and the ground feature map is sampled there.
Cells behind the camera or outside the image are zero, and flagged invalid.

Overhead cell (r, c) of an H x W grid at ``metres_per_cell`` lies (east, north) =
((c - W/2 + 0.5) m, -(r - H/2 + 0.5) m) from the body, the convention of ``sequences.satellite_map.TileGrid``.
"""

from __future__ import annotations

import functools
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
    box: tuple[slice, slice] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_to_overhead` of one (H, W) float32 image at one heading, by OpenCV: -> the overhead view
    (h, w) float32 (zero where invalid) and its validity (h, w) bool.

    The same bilinear samples but for OpenCV's 1/32-pixel quantisation of the sampling position; many times
    faster than the per-cell computation for one image at many headings (the edge alignment's sweep).
    ``box``: (rows, cols) slices of the grid; only its cells are sampled, the others are invalid (e.g.
    :func:`visible_boxes`, the cells that can be valid).
    """
    H = overhead_homography(grid, K, T_cam_body, body_height_m, yaw_rad)
    rows, cols = grid.size_hw
    if box is None:
        box = (slice(0, rows), slice(0, cols))
    r0, c0 = box[0].start, box[1].start
    box_rows, box_cols = box[0].stop - r0, box[1].stop - c0
    view_out, valid_out = np.zeros((rows, cols), np.float32), np.zeros((rows, cols), bool)
    if box_rows <= 0 or box_cols <= 0:
        return view_out, valid_out
    H_box = H @ np.array([[1.0, 0.0, c0], [0.0, 1.0, r0], [0.0, 0.0, 1.0]])  # box cell (x, y) is grid cell (c0 + x, r0 + y)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    size = (box_cols, box_rows)
    view = cv2.warpPerspective(np.ascontiguousarray(image, np.float32), H_box, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    inside = np.ones(image.shape, np.uint8)  # nearest: pixel (i, j) covers [i - 0.5, i + 0.5], the valid range's ends
    inside = cv2.warpPerspective(inside, H_box, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderValue=0) > 0
    depth = H_box[2, 0] * np.arange(box_cols)[None, :] + (H_box[2, 1] * np.arange(box_rows) + H_box[2, 2])[:, None]  # linear in (col, row)
    valid = inside & (depth > min_depth_m)
    view_out[box] = np.where(valid, view, 0.0)
    valid_out[box] = valid
    return view_out, valid_out


def visible_boxes(
    grid: OverheadGrid,
    H: np.ndarray,
    image_hw: tuple[int, int],
    within_m: float,
    min_depth_m: float = 0.5,
    pad: int = 0,
) -> list[tuple[slice, slice]]:
    """For each homography (N, 3, 3) of :func:`overhead_homography`, the (rows, cols) box of ``grid`` holding every
    cell that :func:`warp_to_overhead` can find valid through it and that lies within ``within_m`` of the body,
    grown by ``pad`` cells each side (and 2 more for OpenCV's rounding), within the grid; an empty box where
    there is none.

    In cell coordinates (col, row) the valid cells are a convex polygon: each image edge and the depth limit
    is a half-plane, linear in the cell because the depth is. With the sides of a polygon circumscribing the
    disc of ``within_m`` (the camera's wedge, not the grid's square) they bound a convex region, whose corners are
    among the crossings of their lines: the box is taken around the crossings that satisfy every half-plane.
    """
    h_img, w_img = image_hw
    rows, cols = grid.size_hw
    radius = within_m / grid.metres_per_cell
    centre = np.array(
        [(cols - 1) / 2 - grid.centre_en_m[0] / grid.metres_per_cell, (rows - 1) / 2 + grid.centre_en_m[1] / grid.metres_per_cell]
    )
    H = np.asarray(H, np.float64).reshape(-1, 3, 3)
    u, v, d = H[:, 0], H[:, 1], H[:, 2]  # (N, 3) each: (u d, v d, d) as linear functions of (col, row, 1)
    depth_limit = d - np.array([0.0, 0.0, min_depth_m])
    camera = np.stack([u + 0.5 * d, (w_img - 0.5) * d - u, v + 0.5 * d, (h_img - 0.5) * d - v, depth_limit], axis=1)
    disc = np.concatenate([-_DISC_NORMALS, (radius + _DISC_NORMALS @ centre)[:, None]], axis=1)  # n . (p - centre) <= radius
    planes = np.concatenate([camera, np.broadcast_to(disc, (len(H), *disc.shape))], axis=1)  # (N, P, 3)
    planes = planes / np.linalg.norm(planes[..., :2], axis=-1, keepdims=True)
    i, j = _pairs(planes.shape[1])
    crossings = np.cross(planes[:, i], planes[:, j])  # (N, pairs, 3): homogeneous points where two lines meet
    w = crossings[..., 2]
    finite = np.abs(w) > 1e-12
    points = crossings[..., :2] / np.where(finite, w, 1.0)[..., None]
    inside = finite & np.all(np.einsum("npk,nqk->npq", points, planes[..., :2]) + planes[:, None, :, 2] >= -1e-6, axis=2)
    boxes: list[tuple[slice, slice]] = []
    grow = pad + 2
    for n in range(len(H)):
        if not inside[n].any():
            boxes.append((slice(0, 0), slice(0, 0)))
            continue
        kept = points[n][inside[n]]
        c_lo, r_lo = np.floor(kept.min(axis=0)).astype(int) - grow
        c_hi, r_hi = np.ceil(kept.max(axis=0)).astype(int) + grow + 1
        boxes.append((slice(max(0, int(r_lo)), min(rows, int(r_hi))), slice(max(0, int(c_lo)), min(cols, int(c_hi)))))
    return boxes


_DISC_SIDES = 12
_DISC_NORMALS = np.stack(
    [np.cos(2 * np.pi * np.arange(_DISC_SIDES) / _DISC_SIDES), np.sin(2 * np.pi * np.arange(_DISC_SIDES) / _DISC_SIDES)], axis=1
)


@functools.lru_cache(maxsize=2)
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, k=1)
