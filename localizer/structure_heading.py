"""Heading from the orientation of the scene's edges: a no-learning alternative to the rotation stage.

Not the paper's method (the paper regresses the rotation with the self-supervised network of
``localizer.model.RotationEstimator``); offered because, trained on a CPU, that regressor barely moves the
prior (``docs/results.md``). The orientation of edges -- road borders, lane markings, kerbs,
building outlines -- does not change when the view is moved, only when it is turned. So:

1. the ground image is projected to the overhead view at the prior heading (the same ground-plane
   homography as the method's) on a fine grid, and the cells within ``query_range_m`` of the camera are
   kept (further out the road is a few pixels wide). Whatever stands above the road -- walls, trees, cars --
   is smeared along the camera's rays by the projection, so edges that run along a ray are down-weighted;
2. a histogram of edge orientation (modulo 180 deg, weighted by the gradient magnitude) is taken of that
   view and of the satellite tile around the prior;
3. the circular cross-correlation of the two histograms over the prior's yaw range peaks at the heading
   error: a direction ``a`` of the world appears at ``a - delta`` in a view laid out at the prior heading
   when the true heading is the prior's plus ``delta``.

The peak is refined below one bin by a parabola. The estimate does not depend on the translation, so it
works with a +-20 m prior; its precision is what the overhead view of a 128-px-high image allows
(docs/results.md).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from localizer.projection import OverheadGrid, project_to_overhead


@dataclass(frozen=True)
class StructureHeadingConfig:
    """Constants of the edge-orientation heading (how they were chosen: docs/results.md)."""

    grid_mpp: float = 0.1  # metres per cell of the projected ground view
    query_range_m: float = 20.0  # ground-view cells used: within this distance of the camera
    reference_radius_m: float = 50.0  # satellite pixels used: within this distance of the tile centre
    reference_mpp: float | None = 0.4  # the tile is resampled to this before its edges are taken; None: as given
    bin_deg: float = 0.25  # histogram bin
    smooth_deg: float = 1.0  # sigma of the circular Gaussian smoothing of each histogram
    mask_margin_m: float = 1.0  # cells this close to the edge of the camera's view are dropped (the view's border is an edge)
    radial_sigma_deg: float = 3.0  # edges within about this angle of the camera's ray are down-weighted; 0: kept


def edge_normals(gray: np.ndarray, used: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Gray image (H, W) float32, north up -> (direction of each pixel's gradient in radians CCW from east,
    its magnitude), both (H, W), or both (N,) for the pixels of the boolean mask ``used`` (H, W) only.
    Scharr's derivative: of the 3x3 ones, the one whose direction depends least on the pixel grid."""
    gx = cv2.Scharr(gray, cv2.CV_32F, 1, 0)
    gy = cv2.Scharr(gray, cv2.CV_32F, 0, 1)
    if used is not None:
        gx, gy = gx[used], gy[used]
    return np.arctan2(-gy, gx), np.hypot(gx, gy)  # rows grow southwards: -gy points north


def angle_histogram(angles_deg: np.ndarray, weights: np.ndarray, bin_deg: float, smooth_deg: float) -> np.ndarray:
    """Edge-normal directions (N,) in degrees CCW from east with their weights (N,) -> the (180 / bin_deg,)
    histogram modulo 180 deg, smoothed circularly by a Gaussian of ``smooth_deg``, zero mean."""
    n_bins = int(round(180.0 / bin_deg))
    index = np.floor(np.remainder(angles_deg, 180.0) / bin_deg).astype(np.int64) % n_bins
    hist = np.bincount(index, weights=weights, minlength=n_bins).astype(np.float64)
    half = int(math.ceil(3 * smooth_deg / bin_deg))
    kernel = np.exp(-0.5 * (np.arange(-half, half + 1) * bin_deg / smooth_deg) ** 2)
    padded = np.concatenate([hist[-half:], hist, hist[:half]]) if half else hist
    smoothed = np.convolve(padded, kernel / kernel.sum(), mode="valid")
    return smoothed - smoothed.mean()


def orientation_histogram(gray: np.ndarray, weight: np.ndarray, bin_deg: float, smooth_deg: float) -> np.ndarray:
    """Gray image (H, W) float32, north up, and per-pixel weights (H, W) -> (180 / bin_deg,) histogram.

    Bin ``i`` holds the gradient magnitude of the pixels whose edge normal points ``i * bin_deg`` degrees
    counter-clockwise from east, modulo 180; smoothed circularly, zero mean.
    """
    if gray.shape != weight.shape:
        raise ValueError(f"orientation_histogram: image {gray.shape} and weights {weight.shape} differ in shape")
    used = weight > 0
    normal_rad, magnitude = edge_normals(gray, used)
    return angle_histogram(np.degrees(normal_rad), magnitude * weight[used], bin_deg, smooth_deg)


def histogram_rotation_deg(query: np.ndarray, reference: np.ndarray, max_deg: float, bin_deg: float) -> float:
    """The rotation ``s`` (deg, within +-``max_deg``) maximising sum_a query(a) * reference(a + s), below one bin."""
    if query.shape != reference.shape:
        raise ValueError(f"histogram_rotation_deg: histograms of {query.shape} and {reference.shape} bins")
    shifts = np.arange(-int(max_deg / bin_deg), int(max_deg / bin_deg) + 1)
    scores = np.array([float(np.dot(query, np.roll(reference, -int(s)))) for s in shifts])
    k = int(np.argmax(scores))
    return float((shifts[k] + parabola_offset(scores, k)) * bin_deg)


def parabola_offset(scores: np.ndarray, k: int) -> float:
    """Offset in (-0.5, 0.5) steps of the vertex of the parabola through scores[k-1:k+2] from k; 0 at the ends
    or where that parabola has no maximum."""
    if not 0 < k < len(scores) - 1:
        return 0.0
    left, mid, right = scores[k - 1], scores[k], scores[k + 1]
    curvature = left - 2 * mid + right
    return float(0.5 * (left - right) / curvature) if curvature < 0 else 0.0


def gray_image(image_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W) float32 in [0, 1], the channels' mean."""
    mean = cv2.transform(np.ascontiguousarray(image_rgb, np.float32), np.full((1, 3), 1.0 / 765.0, np.float32))
    return mean.reshape(image_rgb.shape[:2])


def batch_image_rgb(images: torch.Tensor, b: int) -> np.ndarray:
    """Item ``b`` of a (B, 3, H, W) batch of floats in [0, 1] -> (H, W, 3) uint8."""
    return (images[b].permute(1, 2, 0).clamp(0, 1) * 255).round().to(torch.uint8).numpy()


@functools.lru_cache(maxsize=8)
def _forward_view(range_m: float, mpp: float) -> tuple[OverheadGrid, np.ndarray, np.ndarray]:
    """The grid of the ground view, laid out forward-up (the body's x axis as the grid's north, its right as
    east; the camera's field of view lies ahead), with each cell's (east, north) offset (H, W, 2) from the
    body and whether it lies within ``range_m`` of the body (H, W)."""
    rows, cols = int(math.ceil(range_m / mpp)), 2 * int(math.ceil(range_m / mpp))
    grid = OverheadGrid((rows, cols), mpp, centre_en_m=(0.0, rows * mpp / 2))
    offsets = grid.cell_offsets_en().numpy()
    return grid, offsets, np.hypot(offsets[..., 0], offsets[..., 1]) < range_m


def ground_view_histogram(
    image_rgb: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    yaw_rad: float,
    config: StructureHeadingConfig,
) -> np.ndarray:
    """The ground image (H, W, 3) uint8 with its (3, 3) intrinsics, projected at ``yaw_rad`` -> its histogram.

    The view is projected forward-up (only the half-plane ahead of the body is sampled) and its edge
    directions turned into the world by ``yaw_rad - 90 deg``.
    """
    grid, offsets, near = _forward_view(config.query_range_m, config.grid_mpp)
    gray = torch.from_numpy(gray_image(image_rgb))[None, None]
    view, mask = project_to_overhead(  # heading 90 deg: the body's x axis along the grid's north
        gray,
        grid,
        torch.from_numpy(np.asarray(K, np.float32))[None],
        torch.from_numpy(np.asarray(T_cam_body, np.float32))[None],
        torch.tensor([body_height_m], dtype=torch.float32),
        torch.tensor([math.pi / 2], dtype=torch.float32),
    )
    margin = max(1, int(round(2 * config.mask_margin_m / config.grid_mpp)) + 1)
    used = (cv2.erode(mask[0, 0].numpy(), np.ones((margin, margin), np.uint8)) > 0) & near
    normal_rad, weight = edge_normals(view[0, 0].numpy(), used)
    if config.radial_sigma_deg > 0:
        T = np.asarray(T_cam_body, np.float64)
        camera_body = -T[:3, :3].T @ T[:3, 3]  # the camera in the body frame (x forward, y left): east -y, north x
        rays = offsets[used] - np.array([-camera_body[1], camera_body[0]])
        weight = weight * along_ray_suppression(normal_rad, np.arctan2(rays[:, 1], rays[:, 0]), config.radial_sigma_deg)
    return angle_histogram(np.degrees(normal_rad + yaw_rad - math.pi / 2), weight, config.bin_deg, config.smooth_deg)


def along_ray_suppression(normal_rad: np.ndarray, bearing_rad: np.ndarray, sigma_deg: float) -> np.ndarray:
    """Weights in [0, 1) of edges with these normals (N,) seen along these bearings from the camera (N,): near 0
    where the edge runs along the ray (its normal perpendicular to the bearing), 1 - exp(-a^2 / 2 sigma^2) for an
    edge ``a`` degrees off the ray."""
    off_ray_deg = np.degrees(np.abs(np.remainder(normal_rad - bearing_rad, np.pi) - np.pi / 2))
    return 1.0 - np.exp(-0.5 * (off_ray_deg / sigma_deg) ** 2)


@functools.lru_cache(maxsize=8)
def _disc(h: int, w: int, radius_px: float) -> np.ndarray:
    rows, cols = np.mgrid[0:h, 0:w]
    return np.hypot(cols - w / 2 + 0.5, rows - h / 2 + 0.5) < radius_px


def at_reference_resolution(tile_rgb: np.ndarray, metres_per_pixel: float, reference_mpp: float | None) -> tuple[np.ndarray, float]:
    """A north-up tile (S, S, 3) at ``metres_per_pixel`` -> the same ground at ``reference_mpp`` (area-averaged
    when coarser, bilinear when finer; unchanged when None or equal) and its metres per pixel."""
    if reference_mpp is None or abs(reference_mpp - metres_per_pixel) < 1e-9:
        return tile_rgb, metres_per_pixel
    side = int(round(tile_rgb.shape[0] * metres_per_pixel / reference_mpp))
    interpolation = cv2.INTER_AREA if reference_mpp > metres_per_pixel else cv2.INTER_LINEAR
    resized = cv2.resize(tile_rgb, (side, side), interpolation=interpolation)
    return resized, metres_per_pixel * tile_rgb.shape[0] / side


def satellite_histogram(tile_rgb: np.ndarray, metres_per_pixel: float, config: StructureHeadingConfig) -> np.ndarray:
    """A north-up tile (S, S, 3) uint8 centred on the prior -> its histogram (pixels off the map, black, left out),
    taken at ``config.reference_mpp``."""
    tile_rgb, metres_per_pixel = at_reference_resolution(tile_rgb, metres_per_pixel, config.reference_mpp)
    h, w = tile_rgb.shape[:2]
    used = _disc(h, w, config.reference_radius_m / metres_per_pixel)
    if not tile_rgb.all():  # a tile reaching off its map: leave out the black and a border around it
        used = used & (cv2.erode((tile_rgb.max(axis=2) > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    normal_rad, magnitude = edge_normals(gray_image(tile_rgb), used)
    return angle_histogram(np.degrees(normal_rad), magnitude, config.bin_deg, config.smooth_deg)


def structure_heading_batch(
    ground: torch.Tensor,
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    prior_yaw_rad: torch.Tensor,
    satellite: torch.Tensor,
    satellite_mpp: float,
    max_yaw_deg: float,
    config: StructureHeadingConfig | None = None,
) -> torch.Tensor:
    """:func:`structure_heading_rad` for a training batch: ground (B, 3, H, W) and satellite (B, 3, S, S)
    floats in [0, 1], K (B, 3, 3) at the ground images' size, T_cam_body (B, 4, 4), body_height_m and
    prior_yaw_rad (B,) -> headings (B,) radians."""
    rgb = batch_image_rgb
    yaws = [
        structure_heading_rad(
            rgb(ground, b),
            K[b].numpy(),
            T_cam_body[b].numpy(),
            float(body_height_m[b]),
            float(prior_yaw_rad[b]),
            rgb(satellite, b),
            satellite_mpp,
            max_yaw_deg,
            config,
        )
        for b in range(ground.shape[0])
    ]
    return torch.tensor(yaws, dtype=prior_yaw_rad.dtype)


def structure_heading_rad(
    image_rgb: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    prior_yaw_rad: float,
    tile_rgb: np.ndarray,
    tile_mpp: float,
    max_yaw_deg: float,
    config: StructureHeadingConfig | None = None,
) -> float:
    """The heading (rad, CCW from east) within +-``max_yaw_deg`` of the prior that aligns the edges of the
    ground view with those of the satellite tile around the prior."""
    config = config or StructureHeadingConfig()
    query = ground_view_histogram(image_rgb, K, T_cam_body, body_height_m, prior_yaw_rad, config)
    reference = satellite_histogram(tile_rgb, tile_mpp, config)
    return prior_yaw_rad + math.radians(histogram_rotation_deg(query, reference, max_yaw_deg, config.bin_deg))
