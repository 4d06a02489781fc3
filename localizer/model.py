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


class RotationEstimator(nn.Module):
    def __init__(self, config: LocalizerConfig) -> None:
        super().__init__()
        self.geometry = config.geometry
        self.prior = config.prior
        self.extractor = build_feature_extractor(config.rotation_features, confidence=False)
        self.regressor = PoseRegressor(config.regressor)

    def satellite_features(self, satellite: torch.Tensor) -> torch.Tensor:
        """Satellite images (B, 3, S, S) -> the rotation stage's satellite features (B, C, n, n)."""
        feats, _ = self.extractor(satellite)
        return feats

    def from_overhead(self, query_feats: torch.Tensor, query_mask: torch.Tensor, satellite: torch.Tensor) -> torch.Tensor:
        """Overhead query features (B, C, n, n) with their mask, satellite images (B, 3, S, S) -> (B, 3) prior units."""
        return self.from_features(query_feats, query_mask, self.satellite_features(satellite))

    def from_features(self, query_feats: torch.Tensor, query_mask: torch.Tensor, sat_feats: torch.Tensor) -> torch.Tensor:
        """Overhead query features with their mask and satellite features, all (B, ., n, n) -> (B, 3) prior units."""
        residual = normalise(query_feats * query_mask) - normalise(sat_feats)
        return self.regressor(residual)

    def forward(self, query_image: torch.Tensor, query_mask: torch.Tensor, satellite: torch.Tensor) -> torch.Tensor:
        """Training on satellite-satellite pairs: the query is an overhead image (B, 3, S, S) with its mask (B, 1, S, S)."""
        q_feats, _ = self.extractor(query_image)
        mask = nn.functional.interpolate(query_mask, size=q_feats.shape[-2:], mode="area")
        return self.from_overhead(q_feats, mask, satellite)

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
        """Inference: the query is the ground image projected at the prior heading; against the satellite
        images (B, 3, S, S), or their features (B, C, n, n) where they were computed beforehand."""
        q_feats, _, mask = project_ground(self.extractor, self.geometry, ground, K, T_cam_body, body_height_m, prior_yaw_rad)
        if satellite_feats is None:
            if satellite is None:
                raise ValueError("forward_ground needs the satellite images or their features")
            satellite_feats = self.satellite_features(satellite)
        return self.from_features(q_feats, mask, satellite_feats)

    def to_metric(self, units: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3) prior units -> shift (B, 2) metres east/north and delta yaw (B,) radians."""
        return units[:, :2] * self.prior.max_shift_m, units[:, 2] * math.radians(self.prior.max_yaw_deg)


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
