"""The two stages of the method, assembled.

Rotation estimator (Sec. 3.1): features of the overhead query and of the satellite tile, their
normalised residual, the Swin pose regressor -> (delta_east, delta_north, delta_yaw) in prior units.
Translation estimator (Sec. 3.2): ground features and confidence projected to the overhead view at the
estimated heading, the confidence-weighted NCC of their central crop over the satellite features.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from localizer.config import GeometryConfig, LocalizerConfig
from localizer.correlation import CorrelationGrid, weighted_ncc
from localizer.feature_extractor import UNetFeatureExtractor, build_feature_extractor
from localizer.pose_regressor import PoseRegressor
from localizer.projection import OverheadGrid, project_to_overhead
from localizer.rotation_pairs import grid_turn_rad, turned_en, view_heading_rad, view_range_m, warp_north_up
from sequences.kitti_calib import scale_intrinsics


def feature_intrinsics(K: torch.Tensor, image_hw: tuple[int, int], feature_hw: tuple[int, int]) -> torch.Tensor:
    """(B, 3, 3) intrinsics of an image -> of its feature map (pixel centres aligned)."""
    return scale_intrinsics(K, (image_hw[1], image_hw[0]), (feature_hw[1], feature_hw[0]))


def normalise(features: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) -> unit norm over each sample's whole C x H x W."""
    return features / features.flatten(1).norm(dim=1).clamp_min(1e-8).view(-1, 1, 1, 1)


def overhead_grid(geometry: GeometryConfig) -> OverheadGrid:
    n = geometry.feature_cells
    return OverheadGrid((n, n), geometry.feature_mpp)


def correlation_grid(geometry: GeometryConfig) -> CorrelationGrid:
    """The metric grid of the similarity map: the kernel is the central k x k crop of the n x n overhead grid."""
    n, k = geometry.feature_cells, geometry.kernel_cells
    c = (n - k) // 2
    return CorrelationGrid((n - k + 1, n - k + 1), c, c, geometry.feature_mpp)


def central_crop(overhead: torch.Tensor, geometry: GeometryConfig) -> torch.Tensor:
    """(..., n, n) overhead maps -> their (..., k, k) correlation-kernel crop."""
    c, k = correlation_grid(geometry).crop_row, geometry.kernel_cells
    return overhead[..., c : c + k, c : c + k]


def project_ground(
    extractor: UNetFeatureExtractor,
    geometry: GeometryConfig,
    ground: torch.Tensor,
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    yaw_rad: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Ground images -> overhead features (B, C, n, n), projected confidence (B, 1, n, n) or None, mask (B, 1, n, n)."""
    feats, conf = extractor(ground)
    return project_extracted(feats, conf, geometry, ground.shape[-2:], K, T_cam_body, body_height_m, yaw_rad)


def project_extracted(
    feats: torch.Tensor,
    conf: torch.Tensor | None,
    geometry: GeometryConfig,
    image_hw: tuple[int, int],
    K: torch.Tensor,
    T_cam_body: torch.Tensor,
    body_height_m: torch.Tensor,
    yaw_rad: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Ground features (B, C, Hf, Wf) and confidence (B, 1, Hf, Wf) or None of images of ``image_hw`` ->
    as :func:`project_ground`."""
    Kf = feature_intrinsics(K, image_hw, feats.shape[-2:])
    grid = overhead_grid(geometry)
    stacked = feats if conf is None else torch.cat([feats, conf], dim=1)
    projected, mask = project_to_overhead(stacked, grid, Kf, T_cam_body, body_height_m, yaw_rad)
    if conf is None:
        return projected, None, mask
    return projected[:, :-1], projected[:, -1:], mask


def unit_rms(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) features, (B, 1, H, W) mask -> the features masked and scaled to unit RMS over the mask's cells."""
    count = (mask.flatten(1).sum(dim=1) * features.shape[1]).clamp_min(1.0)
    rms = ((features * features * mask).flatten(1).sum(dim=1) / count).sqrt().clamp_min(1e-8)
    return features * mask / rms.view(-1, 1, 1, 1)


def rotation_residual(query: torch.Tensor, query_mask: torch.Tensor, reference: torch.Tensor, kind: str) -> torch.Tensor:
    """The rotation stage's input from query features (B, C, n, n), their mask (B, 1, n, n) and the reference's
    features (B, C, n, n): ``paper`` normalises each side over its whole C x n x n (the reference unmasked),
    ``masked`` masks both to the query's view at unit RMS there (an aligned pair gives zero), ``concat`` stacks those
    two as (B, 2C, n, n)."""
    if kind == "paper":
        return normalise(query * query_mask) - normalise(reference)
    if kind == "concat":
        return torch.cat([unit_rms(query, query_mask), unit_rms(reference, query_mask)], dim=1)
    return unit_rms(query, query_mask) - unit_rms(reference, query_mask)


class RotationEstimator(nn.Module):
    def __init__(self, config: LocalizerConfig) -> None:
        super().__init__()
        self.geometry = config.geometry
        self.prior = config.prior
        self.stage = config.rotation
        self.extractor = build_feature_extractor(config.rotation_features, confidence=False)
        channels = config.rotation_features.out_channels * (2 if self.stage.residual == "concat" else 1)
        if config.regressor.in_channels != channels:
            raise ValueError(
                f"regressor.in_channels: {config.regressor.in_channels}; the {self.stage.residual!r} residual of "
                f"{config.rotation_features.out_channels}-channel features gives {channels}"
            )
        outputs = 1 if self.stage.outputs == "yaw" else 3
        self.regressor = PoseRegressor(config.regressor, outputs)
        self.grid = overhead_grid(config.geometry)

    def satellite_features(self, satellite: torch.Tensor) -> torch.Tensor:
        """Satellite images (B, 3, S, S) -> the rotation stage's satellite features (B, C, n, n)."""
        feats, _ = self.extractor(satellite)
        return feats

    def from_features(self, query_feats: torch.Tensor, query_mask: torch.Tensor, sat_feats: torch.Tensor) -> torch.Tensor:
        """Query features with their mask and the reference's features, all (B, ., n, n) laid out alike -> (B, 3)
        prior units (the shift in the layout's grid frame; zero where the stage regresses the yaw alone)."""
        out = self.regressor(rotation_residual(query_feats, query_mask, sat_feats, self.stage.residual))
        if out.shape[1] == 1:
            return torch.cat([torch.zeros_like(out), torch.zeros_like(out), out], dim=1)
        return out

    def forward(self, query_image: torch.Tensor, query_mask: torch.Tensor, satellite: torch.Tensor) -> torch.Tensor:
        """Training on satellite-satellite pairs: the query (B, 3, S, S) with its mask (B, 1, S, S) and the reference
        (B, 3, S, S), laid out alike. Both go through the extractor as one batch, so BatchNorm's statistics are
        those of the mix it sees at inference too."""
        feats, _ = self.extractor(torch.cat([query_image, satellite], dim=0))
        q_feats, sat_feats = feats.chunk(2, dim=0)
        mask = nn.functional.interpolate(query_mask, size=q_feats.shape[-2:], mode="area")
        return self.from_features(q_feats, mask, sat_feats)

    def reference_image(self, satellite: torch.Tensor, prior_yaw_rad: torch.Tensor) -> torch.Tensor:
        """North-up tiles (B, 3, S, S) centred on the priors -> the reference as the layout lays it out."""
        if self.stage.layout == "north":
            return satellite
        g = self.geometry
        grid = OverheadGrid((g.satellite_px, g.satellite_px), g.satellite_mpp)
        turn = grid_turn_rad(self.stage.layout, prior_yaw_rad)
        return warp_north_up(satellite, g.satellite_mpp, grid, torch.zeros(len(turn), 2, device=satellite.device), turn)

    def forward_ground(
        self,
        ground: torch.Tensor,
        K: torch.Tensor,
        T_cam_body: torch.Tensor,
        body_height_m: torch.Tensor,
        prior_yaw_rad: torch.Tensor,
        satellite: torch.Tensor | None,
        satellite_feats: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Inference: the query is the ground image projected at the prior heading (laid out as the stage's layout
        lays it) against the satellite images (B, 3, S, S), or, north up only, their features (B, C, n, n) computed
        beforehand. -> (B, 3) prior units, the shift in the layout's grid frame (:meth:`to_metric` turns it)."""
        view_yaw = view_heading_rad(self.stage.layout, prior_yaw_rad)
        q_feats, _, mask = project_ground(self.extractor, self.geometry, ground, K, T_cam_body, body_height_m, view_yaw)
        if self.stage.layout != "north" or satellite_feats is None:
            if satellite is None:
                raise ValueError("forward_ground needs the satellite images (or, north up, their features)")
            satellite_feats = self.satellite_features(self.reference_image(satellite, prior_yaw_rad))
        reach = view_range_m(self.grid, self.stage.layout)
        if math.isfinite(reach):  # the disc of the turned tile that is never off the tile
            mask = mask * (self.grid.cell_offsets_en(mask.device).norm(dim=-1) <= reach).to(mask.dtype)
        return self.from_features(q_feats, mask, satellite_feats)

    def to_metric(self, units: torch.Tensor, prior_yaw_rad: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3) prior units -> shift (B, 2) metres east/north and delta yaw (B,) radians. The ``aligned`` layout's
        shift is along and across the prior heading: ``prior_yaw_rad`` (B,) turns it east/north."""
        shift = units[:, :2] * self.prior.max_shift_m
        if self.stage.layout != "north":
            if prior_yaw_rad is None:
                raise ValueError("to_metric: the aligned layout's shift needs the prior headings")
            shift = turned_en(shift, grid_turn_rad(self.stage.layout, prior_yaw_rad))
        return shift, units[:, 2] * math.radians(self.prior.max_yaw_deg)


class TranslationEstimator(nn.Module):
    def __init__(self, config: LocalizerConfig) -> None:
        super().__init__()
        self.geometry = config.geometry
        self.satellite_norm = config.satellite_norm
        self.ground_extractor = build_feature_extractor(config.translation_features, confidence=True)
        self.satellite_extractor = (
            self.ground_extractor
            if config.share_ground_satellite_extractor
            else build_feature_extractor(config.translation_features, confidence=False)
        )
        self.grid = correlation_grid(self.geometry)

    @property
    def crop(self) -> int:
        """The overhead cell where the kernel crop starts: the similarity map's zero-offset cell."""
        return self.grid.crop_row

    def ground_kernels(
        self, ground: torch.Tensor, K: torch.Tensor, T_cam_body: torch.Tensor, body_height_m: torch.Tensor, yaw_rad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> kernels C_g * F_g (B, C, k, k), their mask (B, 1, k, k), and the projected confidence (B, 1, n, n)."""
        feats, conf = self.ground_extractor(ground)
        kernels, mask, projected_conf, _ = self.kernels_from_features(feats, conf, ground.shape[-2:], K, T_cam_body, body_height_m, yaw_rad)
        return kernels, mask, projected_conf

    def kernels_from_features(
        self,
        feats: torch.Tensor,
        conf: torch.Tensor,
        image_hw: tuple[int, int],
        K: torch.Tensor,
        T_cam_body: torch.Tensor,
        body_height_m: torch.Tensor,
        yaw_rad: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Extracted ground features -> kernels, kernel mask, projected confidence and the projected features (B, C, n, n)."""
        projected, projected_conf, mask = project_extracted(feats, conf, self.geometry, image_hw, K, T_cam_body, body_height_m, yaw_rad)
        return central_crop(projected_conf * projected, self.geometry), central_crop(mask, self.geometry), projected_conf, projected

    def satellite_features(self, satellite: torch.Tensor) -> torch.Tensor:
        feats, _ = self.satellite_extractor(satellite)
        return feats

    def similarity(self, kernels: torch.Tensor, kernel_mask: torch.Tensor, sat_feats: torch.Tensor) -> torch.Tensor:
        """(B_g, B_s, h, w) similarity of every ground kernel with every satellite feature map."""
        return weighted_ncc(sat_feats, kernels, kernel_mask if self.satellite_norm == "masked" else None)

    def forward(
        self,
        ground: torch.Tensor,
        K: torch.Tensor,
        T_cam_body: torch.Tensor,
        body_height_m: torch.Tensor,
        yaw_rad: torch.Tensor,
        satellite: torch.Tensor,
    ) -> torch.Tensor:
        """Every ground image of the batch against every satellite tile: (B, B, h, w)."""
        kernels, mask, _ = self.ground_kernels(ground, K, T_cam_body, body_height_m, yaw_rad)
        return self.similarity(kernels, mask, self.satellite_features(satellite))
