"""``Localizer.register(frame, tile, prior) -> Registration``: the method applied to one frame.

A :class:`Registration` is what the fusion stage consumes: the similarity map with its metric grid
(every cell's east/north position in the local frame), the estimated heading, and the estimates the
map implies.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from localizer.area_features import AreaFeatures, TileFeatures
from localizer.checkpoint import load_checkpoint
from localizer.config import HEADINGS_FROM_TILE_PIXELS, LocalizerConfig
from localizer.correlation import CorrelationGrid, subpixel_peak
from localizer.data import body_height_m, ground_at_model_size
from localizer.edge_alignment import heading_within_prior_rad, resample_tile
from localizer.inference import to_inference_form
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.structure_heading import structure_heading_rad
from sequences.drive_log import Frame
from sequences.geometry import PlanarPose, wrap_angle_rad
from sequences.satellite_map import SatelliteMap, SatelliteTile


@dataclass(frozen=True)
class Registration:
    """One frame registered against one satellite tile."""

    frame_index: int
    similarity: np.ndarray  # (h, w) float32 NCC of the body being at each cell
    grid: CorrelationGrid  # cell -> offset from the tile centre
    tile_centre_en: tuple[float, float]  # local east/north of the tile centre (the prior, or the lattice point nearest it)
    prior: PlanarPose
    yaw_rad: float  # estimated heading
    regressor_pose: PlanarPose | None  # the rotation stage's own (coarse) translation and heading; None: not run
    pose: PlanarPose  # the similarity map's peak (sub-cell) with the estimated heading
    views: RegistrationViews | None = None  # what the network saw, for inspection (rerun); kept on request
    # -d(lateral peak)/d(heading) in metres per radian, measured on request (Localizer.register(heading_step_deg=)):
    # the similarity map is conditional on the heading it was computed at.
    heading_lever_m: float | None = None

    def cell_to_en(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Output cells -> local (east, north) of the body."""
        de, dn = self.grid.cell_to_offset_m(np.asarray(row, np.float64), np.asarray(col, np.float64))
        return self.tile_centre_en[0] + de, self.tile_centre_en[1] + dn

    def cell_centres_en(self) -> tuple[np.ndarray, np.ndarray]:
        """(h, w) east and north of every cell."""
        h, w = self.similarity.shape
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        return self.cell_to_en(rows, cols)


@dataclass(frozen=True)
class _Camera:
    """A frame's camera at the model's image size, as tensors of a batch of one."""

    K: torch.Tensor  # (1, 3, 3)
    T_cam_body: torch.Tensor  # (1, 4, 4)
    height_m: torch.Tensor  # (1,) body origin above the ground plane
    image_hw: tuple[int, int]


@dataclass(frozen=True)
class RegistrationViews:
    """Intermediate images of one registration, for inspection."""

    confidence: np.ndarray  # (Hf, Wf) float32 in [0, 1]: the ground branch's confidence at feature resolution
    overhead: np.ndarray  # (n, n) float32: norm of the projected, confidence-weighted ground features (north up)
    overhead_mask: np.ndarray  # (n, n) bool: cells the camera sees


class Localizer:
    """The trained two-stage model, for use from Python."""

    def __init__(self, config: LocalizerConfig, rotation: RotationEstimator, translation: TranslationEstimator) -> None:
        self.config = config
        # Copies for inference only, BatchNorm folded into the convolutions (localizer.inference); the
        # caller's modules are left as they are.
        self.rotation, self.translation = copy.deepcopy(rotation).eval(), copy.deepcopy(translation).eval()
        to_inference_form(self.rotation, ("extractor",))
        to_inference_form(self.translation, ("ground_extractor", "satellite_extractor"))

    @classmethod
    def from_checkpoint(cls, path: Path, heading: str | None = None) -> Localizer:
        """A translation-stage run folder (or its checkpoint file), which records its rotation stage.

        ``heading``: where the translation stage's heading comes from ("regressor", "structure" or "edges",
        ``LocalizerConfig.heading``), instead of what the checkpoint's config says.
        """
        ckpt = load_checkpoint(Path(path))
        config = LocalizerConfig.from_dict(ckpt["config"])
        if heading is not None:
            config = dataclasses.replace(config, heading=heading)
        if ckpt.get("stage") != "translation" or "rotation" not in ckpt:
            raise ValueError(
                f"{path}: a {ckpt.get('stage')!r}-stage checkpoint; registration needs a translation-stage run (it holds both stages)"
            )
        rotation, translation = RotationEstimator(config), TranslationEstimator(config)
        for name, module in (("rotation", rotation), ("translation", translation)):
            try:
                module.load_state_dict(ckpt[name])
            except RuntimeError as e:
                first = str(e).splitlines()[1].strip() if len(str(e).splitlines()) > 1 else str(e)
                raise ValueError(
                    f"{path}: the {name} weights do not fit the architecture of the checkpoint's own config ({first[:300]})"
                ) from None
        return cls(config, rotation, translation)

    def area_features(self, satellite: SatelliteMap) -> AreaFeatures:
        """Satellite features of ``satellite`` computed once per map area (block by block) for both stages."""
        return AreaFeatures(self.rotation.satellite_features, self.translation.satellite_features, satellite, self.config.geometry)

    @property
    def reads_tile_pixels(self) -> bool:
        """Whether the heading reads the satellite tile's pixels, not only its features: the no-learning headings,
        and the rotation stage in a layout that turns the tile."""
        if self.config.heading == "regressor":
            return self.config.rotation.layout != "north"
        return self.config.heading in HEADINGS_FROM_TILE_PIXELS

    @property
    def uses_rotation_features(self) -> bool:
        """Whether the heading reads the rotation stage's north-up satellite features (per-area features hold them)."""
        return self.config.heading == "regressor" and self.config.rotation.layout == "north"

    def detail_tile_spec(self) -> tuple[int, float] | None:
        """(side in px, m/px) of the fine satellite crop the "edges" heading reads (``register(detail_tile=)``),
        centred like the tile; None where the heading reads none."""
        if self.config.heading != "edges":
            return None
        return self.config.edge_alignment.tile_px, self.config.edge_alignment.grid_mpp

    def detail_tile(self, satellite: SatelliteMap, tile: SatelliteTile) -> SatelliteTile | None:
        """The crop of :meth:`detail_tile_spec` cut from ``satellite`` about ``tile``'s centre (black beyond the
        map, which the alignment leaves out); None where the heading reads none."""
        spec = self.detail_tile_spec()
        return None if spec is None else satellite.cut_tile(tile.grid.centre_en, spec[0], spec[1], allow_outside=True)

    @torch.no_grad()
    def register(
        self,
        frame: Frame,
        tile: SatelliteTile | None,
        prior: PlanarPose | None = None,
        keep_views: bool = False,
        features: TileFeatures | None = None,
        yaw_rad: float | None = None,
        heading_step_deg: float | None = None,
        regressor: bool | None = None,
        detail_tile: SatelliteTile | None = None,
    ) -> Registration:
        """Register one frame against a north-up tile centred on its prior (at the configured size and m/px).

        ``features``: the tile's satellite features computed beforehand (:meth:`area_features`); then the
        tile is not run through the extractors (and may be None), and its centre is the features' lattice point.
        ``keep_views`` keeps the confidence map and the projected overhead features in ``Registration.views``.
        ``yaw_rad``: register at this heading instead of the estimated one. The estimated heading is the
        rotation stage's, or with ``config.heading == "structure"`` the edge-orientation estimate
        (``localizer.structure_heading``; it needs ``tile``), or with ``"edges"`` the heading found by aligning
        the edges in place (``localizer.edge_alignment``: about that estimate, or with ``edge_alignment.sweep ==
        "prior"`` over the prior's whole yaw range, that estimate the fallback) against ``detail_tile``, a crop of the map at
        :meth:`detail_tile_spec` centred like ``tile`` (without it, ``tile`` resampled to that crop: coarser,
        fewer frames within 1 deg). ``regressor``: run the rotation stage for
        ``regressor_pose`` (default: where the heading comes from it; otherwise ``regressor_pose`` is None).
        ``heading_step_deg``: also measure how far the peak moves across the road per radian of heading
        (``Registration.heading_lever_m``), re-projecting at +-this step (two more correlations).
        """
        geometry = self.config.geometry
        prior = prior or frame.prior
        if prior is None:
            raise ValueError(f"frame {frame.index}: no prior pose to refine")
        if tile is None and features is None:
            raise ValueError(f"frame {frame.index}: register needs a satellite tile or its features")
        if tile is None and yaw_rad is None and self.reads_tile_pixels:
            raise ValueError(
                f"frame {frame.index}: the {self.config.heading!r} heading reads the satellite tile's pixels; pass the tile "
                "with its features (cut at the features' centre)"
            )
        if tile is not None and (
            tile.grid.size_hw != (geometry.satellite_px,) * 2 or abs(tile.grid.metres_per_pixel - geometry.satellite_mpp) > 1e-9
        ):
            raise ValueError(
                f"frame {frame.index}: the tile is {tile.grid.size_hw} px at {tile.grid.metres_per_pixel} m/px; "
                f"this model expects {geometry.satellite_px} px at {geometry.satellite_mpp} m/px"
            )
        if (
            tile is not None
            and features is not None
            and np.hypot(tile.grid.centre_en[0] - features.centre_en[0], tile.grid.centre_en[1] - features.centre_en[1]) > 1e-6
        ):
            raise ValueError(f"frame {frame.index}: the tile and the satellite features given are not centred on the same point")
        cx, cy = features.centre_en if features is not None else tile.grid.centre_en
        offset_m = float(np.hypot(cx - prior.x_m, cy - prior.y_m))
        if offset_m > geometry.feature_mpp:  # per-area features snap the centre by up to half a cell per axis
            raise ValueError(
                f"frame {frame.index}: the tile is centred {offset_m:.1f} m from the prior; the search window "
                f"(+-{self.translation.grid.size_hw[0] // 2 * geometry.feature_mpp:.0f} m) is laid around the tile centre, so cut the tile at the prior"
            )
        image, K = ground_at_model_size(frame, geometry)
        ground = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
        sat = None if tile is None else torch.from_numpy(tile.image).permute(2, 0, 1)[None].float() / 255.0
        camera = _Camera(
            torch.from_numpy(K)[None].float(),
            torch.from_numpy(frame.T_cam_body)[None].float(),
            torch.tensor([body_height_m(frame)]),
            ground.shape[-2:],
        )
        yaw0 = torch.tensor([prior.yaw_rad], dtype=torch.float32)

        regressor_pose = None
        heading_from_regressor = self.config.heading == "regressor" and yaw_rad is None
        run_regressor = self.config.heading == "regressor" if regressor is None else regressor
        if heading_from_regressor or run_regressor:
            if features is not None and features.rotation is None and sat is None:
                raise ValueError(f"frame {frame.index}: the rotation stage runs, but the satellite features given hold none of its own")
            units = self.rotation.forward_ground(
                ground, camera.K, camera.T_cam_body, camera.height_m, yaw0, sat, None if features is None else features.rotation
            )
            shift, dyaw = self.rotation.to_metric(units, yaw0)
            regressor_yaw = float(wrap_angle_rad(prior.yaw_rad + float(dyaw[0])))
            regressor_pose = PlanarPose(cx + float(shift[0, 0]), cy + float(shift[0, 1]), regressor_yaw)
        if yaw_rad is not None:
            yaw = float(wrap_angle_rad(yaw_rad))
        elif self.config.heading in HEADINGS_FROM_TILE_PIXELS:

            def histogram_heading() -> float:
                return structure_heading_rad(
                    image,
                    K,
                    frame.T_cam_body,
                    body_height_m(frame),
                    prior.yaw_rad,
                    tile.image,
                    tile.grid.metres_per_pixel,
                    self.config.prior.max_yaw_deg,
                    self.config.structure_heading,
                )

            if self.config.heading == "edges":  # the histogram heading computed only where the alignment needs it
                yaw = self._aligned_heading(frame, image, K, prior, histogram_heading, tile, detail_tile)
            else:
                yaw = histogram_heading()
            yaw = float(wrap_angle_rad(yaw))
        else:
            yaw = regressor_pose.yaw_rad
        feats, conf = self.translation.ground_extractor(ground)
        sat_feats = self.translation.satellite_features(sat) if features is None else features.translation
        sim, proj_conf, projected = self._similarity_at(feats, conf, camera, yaw, sat_feats)
        views = None
        if keep_views:
            weighted = (proj_conf * projected)[0].norm(dim=0)
            views = RegistrationViews(
                conf[0, 0].numpy().astype(np.float32), weighted.numpy().astype(np.float32), (proj_conf[0, 0] > 0).numpy()
            )
        lever = None
        if heading_step_deg is not None:
            lever = self._heading_lever(feats, conf, camera, yaw, sat_feats, math.radians(heading_step_deg))
        row, col, _ = subpixel_peak(sim)
        grid = self.translation.grid
        de, dn = grid.cell_to_offset_m(float(row), float(col))
        return Registration(
            frame_index=frame.index,
            similarity=sim.numpy().astype(np.float32),
            grid=grid,
            tile_centre_en=(cx, cy),
            prior=prior,
            yaw_rad=yaw,
            regressor_pose=regressor_pose,
            pose=PlanarPose(cx + de, cy + dn, yaw),
            views=views,
            heading_lever_m=lever,
        )

    def _aligned_heading(
        self,
        frame: Frame,
        image: np.ndarray,
        K: np.ndarray,
        prior: PlanarPose,
        start_yaw_rad: Callable[[], float],
        tile: SatelliteTile,
        detail_tile: SatelliteTile | None,
    ) -> float:
        """The "edges" heading: :func:`heading_within_prior_rad` from the edge-orientation heading ``start_yaw_rad()``."""
        ea = self.config.edge_alignment
        if detail_tile is None:
            pixels = resample_tile(tile.image, tile.grid.metres_per_pixel, ea.tile_px, ea.grid_mpp)
        else:
            if detail_tile.grid.size_hw != (ea.tile_px, ea.tile_px) or abs(detail_tile.grid.metres_per_pixel - ea.grid_mpp) > 1e-9:
                raise ValueError(
                    f"frame {frame.index}: the detail tile is {detail_tile.grid.size_hw} px at {detail_tile.grid.metres_per_pixel} m/px; "
                    f"the 'edges' heading expects {ea.tile_px} px at {ea.grid_mpp} m/px (Localizer.detail_tile_spec)"
                )
            if (
                np.hypot(detail_tile.grid.centre_en[0] - tile.grid.centre_en[0], detail_tile.grid.centre_en[1] - tile.grid.centre_en[1])
                > 1e-6
            ):
                raise ValueError(f"frame {frame.index}: the detail tile and the tile are not centred on the same point")
            pixels = detail_tile.image
        return heading_within_prior_rad(
            image, K, frame.T_cam_body, body_height_m(frame), prior.yaw_rad, start_yaw_rad, pixels, self.config.prior.max_yaw_deg, ea
        )

    def _similarity_at(
        self, feats: torch.Tensor, conf: torch.Tensor, camera: _Camera, yaw_rad: float, sat_feats: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Ground features projected at ``yaw_rad`` against the satellite features: the (h, w) similarity map,
        the projected confidence (1, 1, n, n) and the projected features (1, C, n, n)."""
        kernels, mask, proj_conf, projected = self.translation.kernels_from_features(
            feats, conf, camera.image_hw, camera.K, camera.T_cam_body, camera.height_m, torch.tensor([yaw_rad], dtype=torch.float32)
        )
        return self.translation.similarity(kernels, mask, sat_feats)[0, 0], proj_conf, projected

    def _heading_lever(
        self, feats: torch.Tensor, conf: torch.Tensor, camera: _Camera, yaw_rad: float, sat_feats: torch.Tensor, step_rad: float
    ) -> float:
        """-d(lateral peak offset)/d(heading), metres per radian, by central differences at +-``step_rad``.

        Lateral is across the heading ``yaw_rad`` (+ left). The kernel turns about the camera, so the peak moves
        across the road by about the distance of what the camera sees times the heading change, the other way.
        """
        lateral = []
        for sign in (1.0, -1.0):
            sim, _, _ = self._similarity_at(feats, conf, camera, yaw_rad + sign * step_rad, sat_feats)
            row, col, _ = subpixel_peak(sim)
            de, dn = self.translation.grid.cell_to_offset_m(float(row), float(col))
            lateral.append(-math.sin(yaw_rad) * de + math.cos(yaw_rad) * dn)
        return -(lateral[0] - lateral[1]) / (2.0 * step_rad)
