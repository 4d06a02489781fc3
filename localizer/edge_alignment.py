"""Heading by dense edge alignment: the edge-orientation heading, refined against the map's edges in place.

Not the paper's method (the paper regresses the heading; see ``localizer.structure_heading`` for why this
library offers a no-learning alternative). The histogram of ``localizer.structure_heading`` compares edge
*orientations* and forgets where the edges are, so every edge of the tile around the prior votes -- roofs,
crosswalk stripes, shadows far from the camera -- and a frame is often off by 1-3 deg. Here the heading is
refined by aligning the edges themselves:

1. the ground image is projected to a north-up overhead view (the method's ground-plane homography) at each
   heading of a sweep around the edge-orientation heading, and its image gradients are taken (a Gaussian
   derivative), cells within ``range_m`` of the body only;
2. each view's gradient field is correlated with the satellite tile's over every translation within
   ``search_m`` of the prior (the +-20 m prior box fits, whatever the heading), normalised like an NCC:
   score(t) = sum g_view . g_sat(t) / sqrt(sum |g_view|^2 * sum_window |g_sat(t)|^2);
3. the heading whose best translation scores highest, refined below one step by a parabola, is the estimate,
   unless its score is low (the view hardly matches the map: parked cars, trees overhead) or it lies at the
   end of the sweep (still climbing: a wrong structure); then the edge-orientation heading stands.

The sweep is coarse-to-fine (``coarse_step_deg`` over +-``span_deg``, then ``coarse_halvings`` times the two
headings half a step either side of the best, then ``step_deg`` over +-``fine_span_deg`` around the best); the
coarse sweep may use coarser cells (``coarse_grid_mpp``), the fine one always ``grid_mpp``; the fine one may read
only the nearer ground (``fine_range_m``) and search only +-``fine_search_m`` about the ``fine_peaks`` best
translations the coarse sweep found near its best heading.
With ``sweep = "prior"`` it covers the prior's whole yaw range about the prior's heading instead, and the
edge-orientation heading is only what stands when the alignment is not trusted (:func:`heading_within_prior_rad`).
The translation found on the way is not used: the learned translation stage estimates it at this heading.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from localizer.projection import OverheadGrid, overhead_homography, visible_boxes, warp_to_overhead
from localizer.structure_heading import batch_image_rgb, gray_image, parabola_offset

SWEEPS = ("start", "prior")  # EdgeAlignmentConfig.sweep


@dataclass(frozen=True)
class EdgeAlignmentConfig:
    """Constants of the dense edge alignment; the defaults are the shipped weights' (how they were chosen: docs/results.md)."""

    grid_mpp: float = 0.2  # metres per cell of the views and of the satellite crop
    range_m: float = 35.0  # ground-view cells used by the coarse sweep: within this distance of the body
    search_m: float = 28.0  # translations searched, +- this per axis around the prior
    span_deg: float = 5.0  # sweep "start": headings searched, +- this around the edge-orientation heading
    coarse_step_deg: float = 2.0  # heading step of the coarse sweep
    step_deg: float = 0.25  # heading step of the fine sweep (its best refined below one step by a parabola)
    gradient_sigma_px: float = 0.5  # of the Gaussian derivative, in cells
    mask_margin_px: int = 3  # view cells this close to the edge of the camera's view are left out
    min_score: float = 0.14  # below this best (fine-sweep) score the start heading is kept; 0: always trust the sweep
    gradient_power: float = 0.0  # each gradient rescaled to |g| ** power: 0 directions only, 1 the plain gradient
    sweep: str = "prior"  # "prior": the prior's whole yaw range about its heading; "start": +-span_deg about the histogram's
    coarse_grid_mpp: float | None = 0.4  # metres per cell of the coarse sweep (faster when coarser); None: grid_mpp
    fine_range_m: float | None = 25.0  # the fine sweep (and its score) read the cells within this range; None: range_m
    fine_span_deg: float | None = 1.0  # the fine sweep covers +- this about the coarse best; None: coarse_step_deg
    fine_search_m: float | None = 2.0  # the fine sweep searches the shifts within +- this of the coarse sweep's best ones; None: search_m
    coarse_halvings: int = 1  # after the coarse sweep, this many times the headings half a step either side of its best
    fine_peaks: int = 3  # with fine_search_m: how many of the coarse sweep's best translations (near its best heading) are searched about

    def __post_init__(self) -> None:
        if self.sweep not in SWEEPS:
            raise ValueError(f"EdgeAlignmentConfig.sweep: {self.sweep!r}; expected one of {', '.join(SWEEPS)}")
        if self.coarse_grid_mpp is not None and not self.coarse_grid_mpp >= self.grid_mpp:
            raise ValueError(
                f"EdgeAlignmentConfig.coarse_grid_mpp: {self.coarse_grid_mpp}; expected None or at least grid_mpp ({self.grid_mpp})"
            )
        if not 0.0 <= self.gradient_power <= 1.0:
            raise ValueError(f"EdgeAlignmentConfig.gradient_power: {self.gradient_power}; expected a number in [0, 1]")
        for name in ("grid_mpp", "range_m", "coarse_step_deg", "step_deg", "gradient_sigma_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EdgeAlignmentConfig.{name}: {getattr(self, name)}; expected a positive number")
        if self.fine_range_m is not None and not 0 < self.fine_range_m <= self.range_m:
            raise ValueError(
                f"EdgeAlignmentConfig.fine_range_m: {self.fine_range_m}; expected None or a number in (0, range_m = {self.range_m}]"
            )
        if self.fine_search_m is not None and not self.fine_search_m > 0:
            raise ValueError(f"EdgeAlignmentConfig.fine_search_m: {self.fine_search_m}; expected None or a positive number")
        if not (isinstance(self.coarse_halvings, int) and self.coarse_halvings >= 0):
            raise ValueError(f"EdgeAlignmentConfig.coarse_halvings: {self.coarse_halvings}; expected a whole number >= 0")
        if not (isinstance(self.fine_peaks, int) and self.fine_peaks >= 1):
            raise ValueError(f"EdgeAlignmentConfig.fine_peaks: {self.fine_peaks}; expected a whole number >= 1")
        if self.fine_span_deg is not None and not self.fine_span_deg > 0:
            raise ValueError(f"EdgeAlignmentConfig.fine_span_deg: {self.fine_span_deg}; expected None or a positive number")
        if self.search_m < 0 or self.span_deg < 0:
            raise ValueError(f"EdgeAlignmentConfig: search_m {self.search_m} and span_deg {self.span_deg} must not be negative")

    @property
    def view_cells(self) -> int:
        """Side of the square overhead view, in cells."""
        return int(round(2 * self.range_m / self.grid_mpp))

    @property
    def search_cells(self) -> int:
        return int(round(self.search_m / self.grid_mpp))

    @property
    def tile_px(self) -> int:
        """Side of the satellite crop (at ``grid_mpp``) the alignment reads, centred on the prior."""
        return self.view_cells + 2 * self.search_cells

    def coarse_level(self) -> EdgeAlignmentConfig:
        """The constants of the coarse sweep: these, at ``coarse_grid_mpp`` if set (the view's margin kept in metres)."""
        if self.coarse_grid_mpp is None or self.coarse_grid_mpp == self.grid_mpp:
            return self
        margin_px = max(1, int(round(self.mask_margin_px * self.grid_mpp / self.coarse_grid_mpp)))
        return dataclasses.replace(self, grid_mpp=self.coarse_grid_mpp, coarse_grid_mpp=None, mask_margin_px=margin_px)


def gradient_field(gray: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Gray image (H, W) float32 -> its x (columns) and y (rows) derivatives (H, W), Gaussian of ``sigma_px``."""
    half = gradient_half_width(sigma_px)
    x = np.arange(-half, half + 1, dtype=np.float32)
    smooth = np.exp(-0.5 * (x / sigma_px) ** 2)
    smooth /= smooth.sum()
    derivative = x * smooth  # cv2.sepFilter2D correlates: out[i] = sum_x k[x] in[i + x]
    derivative /= np.sum(x * derivative)  # a unit ramp has derivative 1
    gray = np.ascontiguousarray(gray, dtype=np.float32)
    return cv2.sepFilter2D(gray, cv2.CV_32F, derivative, smooth), cv2.sepFilter2D(gray, cv2.CV_32F, smooth, derivative)


def edge_field(gray: np.ndarray, config: EdgeAlignmentConfig) -> tuple[np.ndarray, np.ndarray]:
    """The field the alignment correlates (two (H, W) float32): the Gaussian gradient of ``gray`` (H, W), each
    vector rescaled to magnitude ``|g| ** config.gradient_power``."""
    gx, gy = gradient_field(gray, config.gradient_sigma_px)
    if config.gradient_power != 1.0:
        magnitude = np.maximum(np.sqrt(gx * gx + gy * gy), np.float32(1e-6))  # not cv2.magnitude: its result depends on memory alignment
        scale = 1.0 / magnitude if config.gradient_power == 0.0 else np.power(magnitude, config.gradient_power - 1.0)
        gx, gy = (gx * scale).astype(np.float32), (gy * scale).astype(np.float32)
    return gx, gy


def gradient_half_width(sigma_px: float) -> int:
    """Cells each side a :func:`gradient_field` value reads."""
    return int(math.ceil(3 * sigma_px))


EMPTY_WINDOW = 1e-4  # windows of the crop holding under this share of the richest window's gradient energy


@functools.lru_cache(maxsize=4)
def _view_grid(cells: int, mpp: float, range_m: float) -> tuple[OverheadGrid, np.ndarray]:
    grid = OverheadGrid((cells, cells), mpp)
    offsets = grid.cell_offsets_en().numpy()
    return grid, np.hypot(offsets[..., 0], offsets[..., 1]) < range_m


class SatelliteGradients:
    """The satellite crop's gradient field and squared magnitude, computed once per frame."""

    def __init__(self, tile_rgb: np.ndarray, config: EdgeAlignmentConfig) -> None:
        if tile_rgb.shape[:2] != (config.tile_px, config.tile_px):
            raise ValueError(
                f"edge alignment: the satellite crop is {tile_rgb.shape[1]}x{tile_rgb.shape[0]} px; expected "
                f"{config.tile_px}x{config.tile_px} px at {config.grid_mpp} m/px (view {config.view_cells} px + 2 x {config.search_cells} px search)"
            )
        gx, gy = edge_field(gray_image(tile_rgb), config)
        off_map = cv2.inRange(tile_rgb, (0, 0, 0), (0, 0, 0)) > 0  # black in every band
        if off_map.any():  # the border of a tile reaching off its map is no edge of the world
            near = cv2.dilate(off_map.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            gx, gy = np.where(near, 0, gx).astype(np.float32), np.where(near, 0, gy).astype(np.float32)
        self.gx, self.gy = gx, gy
        self.energy = gx * gx + gy * gy


def alignment_scores(
    views: np.ndarray,
    masks: np.ndarray,
    satellite: SatelliteGradients,
    config: EdgeAlignmentConfig,
    used_range_m: float | None = None,
) -> np.ndarray:
    """Overhead views (N, S, S) float32 with their validity (N, S, S) bool -> the best normalised gradient
    correlation of each over the search window (N,), from the view's cells within ``used_range_m`` (default
    ``config.range_m``, at most that) of the body."""
    return alignment_peaks(views, masks, satellite, config, used_range_m)[0][:, 0]


def alignment_peaks(
    views: np.ndarray,
    masks: np.ndarray,
    satellite: SatelliteGradients,
    config: EdgeAlignmentConfig,
    used_range_m: float | None = None,
    around_shifts_m: np.ndarray | None = None,
    radius_m: float = 0.0,
    peaks: int = 1,
    separation_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`alignment_scores` with where the bests lie: -> scores (N, peaks) and shifts (N, peaks, 2), each
    view's ``peaks`` highest local maxima of the score over the shifts searched, best first, the shift the view's
    offset (right, down) in metres on the crop from its centred place; where a view has fewer, the rest score 0
    at shift 0. Local maxima lie more than ``separation_m`` (default ``radius_m``; at least one cell) apart per axis.

    ``around_shifts_m`` (W, 2): only the shifts within ``radius_m`` per axis of these are searched (the fine sweep
    about the coarse sweep's translations), instead of the whole +-``search_m``."""
    _, near = _view_grid(config.view_cells, config.grid_mpp, config.range_m if used_range_m is None else used_range_m)
    kernel = np.ones((2 * config.mask_margin_px + 1,) * 2, np.uint8)
    n = config.search_cells
    r = int(math.ceil(radius_m / config.grid_mpp - 1e-9))
    if around_shifts_m is None:
        windows = [((0, 0), (2 * n, 2 * n))]  # the shifts searched, in cells from the crop's corner: rows, cols (inclusive)
    else:
        windows = []
        for shift in np.asarray(around_shifts_m, np.float64).reshape(-1, 2):
            centre = [n + int(round(shift[k] / config.grid_mpp)) for k in (1, 0)]
            first = tuple(int(np.clip(c - r, 0, 2 * n)) for c in centre)
            windows.append((first, tuple(int(np.clip(c + r, 0, 2 * n)) for c in centre)))
    pad = config.mask_margin_px + gradient_half_width(config.gradient_sigma_px)
    separation = max(1, int(math.ceil((radius_m if separation_m is None else separation_m) / config.grid_mpp - 1e-9)))
    nothing = (np.zeros(peaks), np.zeros((peaks, 2)))

    def best(view: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not mask.any():
            return nothing
        # Everything below reads the view's valid cells and ``pad`` around them only: the same values on the
        # box holding them (the erosion and the gradient read no farther), at a fraction of the cells.
        outer_rows, outer_cols = box_of(mask, pad)
        eroded = cv2.erode(mask[outer_rows, outer_cols].astype(np.uint8), kernel) > 0
        used = (eroded & near[outer_rows, outer_cols]).astype(np.float32)
        if not used.any():
            return nothing
        vx, vy = edge_field(view[outer_rows, outer_cols], config)
        vx, vy = vx * used, vy * used
        view_energy = float(np.sum(vx * vx, dtype=np.float64) + np.sum(vy * vy, dtype=np.float64))
        if view_energy <= 0:
            return nothing
        inner_rows, inner_cols = box_of(used)
        rows = slice(outer_rows.start + inner_rows.start, outer_rows.start + inner_rows.stop)
        cols = slice(outer_cols.start + inner_cols.start, outer_cols.start + inner_cols.stop)
        vx, vy, used = vx[inner_rows, inner_cols], vy[inner_rows, inner_cols], used[inner_rows, inner_cols]
        found: list[tuple[float, int, int]] = []  # (score, row, col) of the shift, cells from the crop's corner
        for first, last in windows:
            # Only the camera's wedge of the view is non-zero: correlate its bounding box against the same box of
            # the crop grown by the shifts searched. The same sums over the same translations on a smaller
            # template, which keeps OpenCV's matchTemplate fast.
            sat_rows = slice(rows.start + first[0], rows.stop + last[0])
            sat_cols = slice(cols.start + first[1], cols.stop + last[1])
            product = cv2.matchTemplate(satellite.gx[sat_rows, sat_cols], vx, cv2.TM_CCORR) + cv2.matchTemplate(
                satellite.gy[sat_rows, sat_cols], vy, cv2.TM_CCORR
            )
            window_energy = cv2.matchTemplate(satellite.energy[sat_rows, sat_cols], used, cv2.TM_CCORR)
            # A window of the crop with (next to) no edges, flat ground, holds only the round-off of OpenCV's DFT
            # in both sums, whose ratio can be anything: it scores 0.
            edged = window_energy > EMPTY_WINDOW * float(window_energy.max())
            score = np.where(edged, product / np.sqrt(np.maximum(window_energy * view_energy, 1e-12)), 0.0).astype(np.float32)
            found += [(v, i + first[0], j + first[1]) for v, i, j in local_maxima(score, peaks, separation)]
        kept = separated_peaks(found, peaks, separation)
        scores, shifts = np.zeros(peaks), np.zeros((peaks, 2))
        for k, (v, i, j) in enumerate(kept):
            scores[k], shifts[k] = v, ((j - n) * config.grid_mpp, (i - n) * config.grid_mpp)
        return scores, shifts

    # The headings are independent and OpenCV releases the GIL: one thread per core the process may use
    # (torch's setting); each score is computed the same way whatever the thread.
    workers = max(1, min(torch.get_num_threads(), len(views)))
    if workers == 1:
        found = [best(v, m) for v, m in zip(views, masks)]
    else:
        found = list(_heading_threads(workers).map(best, views, masks))
    return np.stack([f[0] for f in found]).reshape(len(found), peaks), np.stack([f[1] for f in found]).reshape(len(found), peaks, 2)


@functools.lru_cache(maxsize=2)
def _heading_threads(workers: int) -> ThreadPoolExecutor:
    """The threads the headings of a sweep are scored on, kept for the process (starting them per sweep cost ~5 ms a frame)."""
    return ThreadPoolExecutor(workers, thread_name_prefix="g2s-align")


def local_maxima(score: np.ndarray, count: int, separation: int) -> list[tuple[float, int, int]]:
    """The ``count`` highest positive local maxima (score, row, col) of ``score`` (H, W) float32, highest first:
    cells no lower than any within ``separation`` cells per axis (the single best where ``count`` is 1)."""
    if count == 1:
        i, j = np.unravel_index(int(np.argmax(score)), score.shape)
        return [(float(score[i, j]), int(i), int(j))] if score[i, j] > 0 else []
    dilated = cv2.dilate(score, np.ones((2 * separation + 1,) * 2, np.uint8))
    rows, cols = np.nonzero((score >= dilated) & (score > 0))
    order = np.argsort(-score[rows, cols], kind="stable")[: 4 * count]  # plateaus may repeat a maximum: the rest is culled below
    return separated_peaks([(float(score[rows[k], cols[k]]), int(rows[k]), int(cols[k])) for k in order], count, separation)


def separated_peaks(found: list[tuple[float, int, int]], count: int, separation: int) -> list[tuple[float, int, int]]:
    """Of peaks (score, row, col), the ``count`` highest each more than ``separation`` cells per axis from every
    higher one kept (ties in the order given)."""
    kept: list[tuple[float, int, int]] = []
    for peak in sorted(found, key=lambda p: -p[0]):
        if all(max(abs(peak[1] - q[1]), abs(peak[2] - q[2])) > separation for q in kept):
            kept.append(peak)
            if len(kept) == count:
                break
    return kept


def box_of(mask: np.ndarray, pad: int = 0) -> tuple[slice, slice]:
    """The (rows, cols) slices of the smallest box holding every non-zero cell of ``mask`` (H, W), not empty,
    grown by ``pad`` cells each side within the array."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (
        slice(max(0, int(rows[0]) - pad), min(h, int(rows[-1]) + 1 + pad)),
        slice(max(0, int(cols[0]) - pad), min(w, int(cols[-1]) + 1 + pad)),
    )


def _project(
    gray: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    yaws_rad: np.ndarray,
    config: EdgeAlignmentConfig,
    used_range_m: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The gray image (H, W) float32 seen from overhead at each heading -> views (N, S, S) float32, validity (N, S, S) bool.

    Only the box of the cells :func:`alignment_peaks` reads is warped (those within ``used_range_m``, default
    ``config.range_m``, and the margin its erosion and gradient read around them); the rest is invalid, which
    changes no score."""
    grid, _ = _view_grid(config.view_cells, config.grid_mpp, config.range_m)
    within_m = config.range_m if used_range_m is None else min(used_range_m, config.range_m)
    pad = config.mask_margin_px + gradient_half_width(config.gradient_sigma_px)
    homographies = np.stack([overhead_homography(grid, K, T_cam_body, body_height_m, float(yaw)) for yaw in yaws_rad])
    boxes = visible_boxes(grid, homographies, gray.shape[:2], within_m, pad=pad)
    pairs = [warp_to_overhead(gray, grid, K, T_cam_body, body_height_m, float(yaw), box=box) for yaw, box in zip(yaws_rad, boxes)]
    return np.stack([v for v, _ in pairs]), np.stack([m for _, m in pairs])


def resample_tile(tile_rgb: np.ndarray, tile_mpp: float, out_px: int, out_mpp: float) -> np.ndarray:
    """A north-up tile (S, S, 3) uint8 at ``tile_mpp`` -> the (out_px, out_px, 3) crop at ``out_mpp`` about the
    same centre, bilinear (black where the tile ends): the alignment's crop where no finer map is at hand."""
    size = tile_rgb.shape[0]
    scale = out_mpp / tile_mpp  # tile pixels per output pixel
    offset = size / 2 - 0.5 - (out_px / 2 - 0.5) * scale  # pixel-centre coordinates: output 0 -> tile offset
    A = np.array([[scale, 0, offset], [0, scale, offset]], np.float64)
    return cv2.warpAffine(
        tile_rgb, A, (out_px, out_px), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )


def edge_alignment_batch(
    ground: torch.Tensor,
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    prior_yaw_rad: torch.Tensor,
    start_yaw_rad: torch.Tensor,
    satellite: torch.Tensor,
    satellite_mpp: float,
    max_yaw_deg: float,
    config: EdgeAlignmentConfig | None = None,
) -> torch.Tensor:
    """:func:`edge_alignment_heading_rad` for a training batch, against the batch's own tiles resampled to the
    alignment's crop: ground (B, 3, H, W) and satellite (B, 3, S, S) floats in [0, 1] (tiles centred on the
    priors), K (B, 3, 3) at the ground images' size, T_cam_body (B, 4, 4), body_height_m, prior_yaw_rad and
    start_yaw_rad (B,) -> headings (B,) radians, within +-``max_yaw_deg`` of the priors."""
    config = config or EdgeAlignmentConfig()
    rgb = batch_image_rgb
    yaws = []
    for b in range(ground.shape[0]):
        crop = resample_tile(rgb(satellite, b), satellite_mpp, config.tile_px, config.grid_mpp)
        yaws.append(
            heading_within_prior_rad(
                rgb(ground, b),
                K[b].numpy(),
                T_cam_body[b].numpy(),
                float(body_height_m[b]),
                float(prior_yaw_rad[b]),
                float(start_yaw_rad[b]),
                crop,
                max_yaw_deg,
                config,
            )
        )
    return torch.tensor(yaws, dtype=prior_yaw_rad.dtype)


def within_prior_yaw(yaw_rad: float, prior_yaw_rad: float, max_yaw_deg: float) -> float:
    """``yaw_rad`` moved into +-``max_yaw_deg`` of the prior's heading (the sweep may reach past the prior's range)."""
    limit = math.radians(max_yaw_deg)
    return prior_yaw_rad + float(np.clip(math.remainder(yaw_rad - prior_yaw_rad, 2 * math.pi), -limit, limit))


def coarse_translations(scores: np.ndarray, shifts_m: np.ndarray, count: int, separation_m: float) -> np.ndarray:
    """Peaks of several views, scores (N, P) and shifts (N, P, 2) metres (:func:`alignment_peaks`) -> the shifts
    (<= count, 2) of the ``count`` best, each more than ``separation_m`` per axis from every better one kept."""
    kept: list[np.ndarray] = []
    for k in np.argsort(-scores.ravel(), kind="stable"):
        if scores.ravel()[k] <= 0:
            break
        shift = shifts_m.reshape(-1, 2)[k]
        if all(np.max(np.abs(shift - q)) > separation_m + 1e-9 for q in kept):
            kept.append(shift)
            if len(kept) == count:
                break
    return np.array(kept).reshape(-1, 2)


@dataclass(frozen=True)
class HeadingAlignment:
    """The sweep's outcome for one frame."""

    yaw_rad: float  # the heading taken: the aligned one if accepted, else the start
    aligned_yaw_rad: float  # the best-scoring heading of the sweep (sub-step)
    score: float  # its normalised gradient correlation, in [-1, 1] (0: nothing of the ground in view)
    accepted: bool  # score >= min_score and the peak inside the sweep, not at its end


def align_heading(
    image_rgb: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    start_yaw_rad: float,
    tile_rgb: np.ndarray,
    config: EdgeAlignmentConfig | None = None,
) -> HeadingAlignment:
    """Sweep the headings within +-``span_deg`` of ``start_yaw_rad`` for the one whose overhead view's edges best
    align with the satellite crop's, at any translation within ``search_m``.

    ``image_rgb`` (H, W, 3) uint8 with its (3, 3) intrinsics ``K``; ``tile_rgb`` (P, P, 3) uint8 north-up,
    centred on the prior position, ``P = config.tile_px`` at ``config.grid_mpp`` m/px. The start is kept where
    the best score is below ``min_score`` (what the camera sees hardly matches the map: parked cars, trees
    overhead) or the best heading is the sweep's last (the score still climbing: a wrong structure).
    """
    config = config or EdgeAlignmentConfig()
    satellite = SatelliteGradients(tile_rgb, config)
    gray = gray_image(image_rgb)
    coarse_config = config.coarse_level()
    coarse_satellite = (
        satellite
        if coarse_config is config
        else SatelliteGradients(resample_tile(tile_rgb, config.grid_mpp, coarse_config.tile_px, coarse_config.grid_mpp), coarse_config)
    )

    def sweep(
        offsets_deg: np.ndarray,
        level: EdgeAlignmentConfig,
        level_satellite: SatelliteGradients,
        used_range_m: float | None = None,
        around_shifts_m: np.ndarray | None = None,
        peaks: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        views, masks = _project(gray, K, T_cam_body, body_height_m, start_yaw_rad + np.radians(offsets_deg), level, used_range_m)
        radius = level.fine_search_m or 0.0
        return alignment_peaks(views, masks, level_satellite, level, used_range_m, around_shifts_m, radius, peaks, radius)

    restricted = config.fine_search_m is not None
    n_coarse = int(math.floor(config.span_deg / config.coarse_step_deg + 1e-9))
    coarse = np.arange(-n_coarse, n_coarse + 1) * config.coarse_step_deg
    peaks = config.fine_peaks if restricted else 1
    coarse_scores, coarse_shifts = sweep(coarse, coarse_config, coarse_satellite, peaks=peaks)
    if not coarse_scores.any():  # nothing of the ground in view
        return HeadingAlignment(float(start_yaw_rad), float(start_yaw_rad), 0.0, False)
    best = int(np.argmax(coarse_scores[:, 0]))
    centre = coarse[best]
    step = config.coarse_step_deg
    for _ in range(config.coarse_halvings):  # the headings half a step either side of the best, at the coarse level
        step /= 2
        more = np.array([d for d in (centre - step, centre + step) if abs(d) <= config.span_deg + 1e-9])
        if len(more) == 0:
            break
        more_scores, more_shifts = sweep(more, coarse_config, coarse_satellite, peaks=peaks)
        coarse, coarse_scores = np.concatenate([coarse, more]), np.concatenate([coarse_scores, more_scores])
        coarse_shifts = np.concatenate([coarse_shifts, more_shifts])
        centre = coarse[int(np.argmax(coarse_scores[:, 0]))]
    fine_span = config.coarse_step_deg if config.fine_span_deg is None else config.fine_span_deg
    n_fine = int(math.ceil(fine_span / config.step_deg - 1e-9))
    fine = centre + np.arange(-n_fine, n_fine + 1) * config.step_deg
    fine = fine[np.abs(fine) <= config.span_deg + 1e-9]
    around = None
    if restricted:  # the best translations of the coarse headings the fine sweep spans, pooled
        near_best = np.abs(coarse - centre) <= fine_span + 1e-9
        around = coarse_translations(coarse_scores[near_best], coarse_shifts[near_best], config.fine_peaks, config.fine_search_m)
    fine_scores = sweep(fine, config, satellite, config.fine_range_m, around)[0][:, 0]
    k = int(np.argmax(fine_scores))
    aligned = float(start_yaw_rad + math.radians(fine[k] + parabola_offset(fine_scores, k) * config.step_deg))
    score = float(fine_scores[k])
    accepted = score >= config.min_score and abs(fine[k]) < config.span_deg - 1e-9
    return HeadingAlignment(aligned if accepted else float(start_yaw_rad), aligned, score, accepted)


def edge_alignment_heading_rad(
    image_rgb: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    start_yaw_rad: float,
    tile_rgb: np.ndarray,
    config: EdgeAlignmentConfig | None = None,
) -> float:
    """The heading (rad, CCW from east) of :func:`align_heading`: the aligned one, or the start where the
    alignment is not to be trusted."""
    return align_heading(image_rgb, K, T_cam_body, body_height_m, start_yaw_rad, tile_rgb, config).yaw_rad


def heading_within_prior_rad(
    image_rgb: np.ndarray,
    K: np.ndarray,
    T_cam_body: np.ndarray,
    body_height_m: float,
    prior_yaw_rad: float,
    start_yaw_rad: float | Callable[[], float],
    tile_rgb: np.ndarray,
    max_yaw_deg: float,
    config: EdgeAlignmentConfig | None = None,
) -> float:
    """The "edges" heading (rad, CCW from east) of a frame whose prior heading is ``prior_yaw_rad`` +-
    ``max_yaw_deg``, within that range.

    ``config.sweep == "start"``: :func:`edge_alignment_heading_rad` about ``start_yaw_rad`` (the edge-orientation
    heading). ``"prior"``: the sweep covers the prior's whole range (+-``max_yaw_deg`` and one coarse step more,
    about the prior's heading); where its alignment is not trusted, ``start_yaw_rad`` stands. ``start_yaw_rad``
    may be a function computing it, called only where it is needed (with ``"prior"``, only where the alignment
    is not trusted). Arguments as :func:`align_heading`.
    """
    config = config or EdgeAlignmentConfig()
    start = start_yaw_rad if callable(start_yaw_rad) else (lambda: float(start_yaw_rad))
    if config.sweep == "prior":
        wide = dataclasses.replace(config, span_deg=max_yaw_deg + config.coarse_step_deg)
        result = align_heading(image_rgb, K, T_cam_body, body_height_m, prior_yaw_rad, tile_rgb, wide)
        yaw = result.aligned_yaw_rad if result.accepted else start()
    else:
        yaw = edge_alignment_heading_rad(image_rgb, K, T_cam_body, body_height_m, start(), tile_rgb, config)
    return within_prior_yaw(yaw, prior_yaw_rad, max_yaw_deg)
