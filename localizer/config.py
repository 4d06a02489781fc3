"""Typed configuration of the localizer, with the paper's full-size preset and a small CPU preset.

Everything the network and its training need is here, with defaults in code; a run writes the
effective config next to its checkpoints and refuses to resume under a different one.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from localizer.edge_alignment import EdgeAlignmentConfig
from localizer.feature_extractor import FeatureExtractorConfig
from localizer.pose_regressor import PoseRegressorConfig
from localizer.rotation_pairs import PriorRange
from localizer.structure_heading import StructureHeadingConfig
from sequences.files import atomic_write_text


@dataclass(frozen=True)
class GeometryConfig:
    """Image sizes and metric scales."""

    ground_size_wh: tuple[int, int] = (512, 128)  # ground images are resized to this; intrinsics follow
    satellite_px: int = 256  # satellite tile side, north up, centred on the prior position
    satellite_mpp: float = 0.4  # metres per satellite pixel (the paper: 512 px at about 0.2 m)
    kernel_m: float = 40.0  # side of the overhead ground-feature crop correlated over the satellite features
    min_ground_range_m: float = 6.0  # the wedge of the rotation stage's pseudo queries starts here

    @property
    def feature_mpp(self) -> float:
        return self.satellite_mpp * 4  # the U-Net decodes to 1/4

    @property
    def feature_cells(self) -> int:
        return self.satellite_px // 4

    @property
    def kernel_cells(self) -> int:
        """Odd number of overhead cells of the correlation kernel."""
        n = int(round(self.kernel_m / self.feature_mpp))
        return n if n % 2 else n + 1


@dataclass(frozen=True)
class TrainingConfig:
    batch_size: int = 8  # B: B x B similarity maps per step
    learning_rate: float = 1e-4
    steps: int = 200
    checkpoint_every: int = 50
    seed: int = 2022
    min_negative_distance_m: float = 60.0  # negatives of a batch lie at least this far apart (by their priors)
    alpha: float = 10.0  # contrastive loss sharpness
    lambda_weight: float = 0.0  # the paper's lambda: 0 = noisy labels only
    label_radius_m: float = 5.0  # d of the lambda term
    # Translation stage: each tile is centred up to this far (uniform per axis, from the seed) from the frame's noisy
    # label, and the query heading is off it by up to tile_offset_yaw_deg, as a deployment prior is: the paper's
    # training pairs carry errors "up to tens of metres". The lambda window stays on the label. 0: the tile on
    # the label.
    tile_offset_m: float = 0.0
    tile_offset_yaw_deg: float = 0.0
    num_workers: int = 0
    accumulate_batches: int = 1  # k: a step's gradient is the mean over k batches (per process under torchrun)

    def __post_init__(self) -> None:
        for name in ("tile_offset_m", "tile_offset_yaw_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrainingConfig.{name}: {getattr(self, name)}; expected a number >= 0")


HEADINGS = ("regressor", "structure", "edges")
HEADINGS_FROM_TILE_PIXELS = ("structure", "edges")  # no-learning headings: they read the satellite tile's pixels


@dataclass(frozen=True)
class LocalizerConfig:
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    rotation_features: FeatureExtractorConfig = field(default_factory=FeatureExtractorConfig)
    translation_features: FeatureExtractorConfig = field(default_factory=FeatureExtractorConfig)
    share_ground_satellite_extractor: bool = True  # pinhole cameras: one extractor for both views (the paper)
    regressor: PoseRegressorConfig = field(default_factory=lambda: PoseRegressorConfig(in_channels=16, window_size=4))
    prior: PriorRange = field(default_factory=PriorRange)
    satellite_norm: str = "masked"  # "box" (Eq. 2 as printed) or "masked" (normalise over the camera's view)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    # The translation stage's heading: "regressor" (the paper's rotation stage), "structure" (edge orientations,
    # localizer.structure_heading) or "edges" (those aligned in place, localizer.edge_alignment; the shipped one).
    heading: str = "edges"
    structure_heading: StructureHeadingConfig = field(default_factory=StructureHeadingConfig)
    edge_alignment: EdgeAlignmentConfig = field(default_factory=EdgeAlignmentConfig)

    def __post_init__(self) -> None:
        if self.heading not in HEADINGS:
            raise ValueError(f"LocalizerConfig.heading: {self.heading!r}; expected one of {', '.join(HEADINGS)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LocalizerConfig:
        return from_dict(cls, data)

    def save(self, path: Path) -> None:
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> LocalizerConfig:
        return cls.from_dict(json.loads(Path(path).read_text()))


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Build a (nested) frozen dataclass from a dict; unknown keys are an error naming them."""
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected a JSON object of its fields, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            kwargs[name] = from_dict(type(default), value)
        else:
            kwargs[name] = tuple(value) if isinstance(value, list) else value
    return cls(**kwargs)


def paper_config() -> LocalizerConfig:
    """The paper's sizes: 256x1024 ground, 512x512 satellite at 0.2 m, VGG16, 64 channels, Swin at 1/4."""
    feats = FeatureExtractorConfig(backbone="vgg16", out_channels=64)
    return LocalizerConfig(
        geometry=GeometryConfig(ground_size_wh=(1024, 256), satellite_px=512, satellite_mpp=0.2),
        rotation_features=feats,
        translation_features=feats,
        regressor=PoseRegressorConfig(in_channels=64, patch_size=4, embed_dim=48, window_size=8, num_heads=3),
    )


def cpu_config() -> LocalizerConfig:
    """Small enough to train on two CPU cores: 128x512 ground, 256-px satellite at 0.4 m, the small encoder.

    The shipped weights (``weights/cpu``) take the same ground images with 512-px tiles at 0.2 m (the paper's
    satellite geometry; 0.8-m feature cells, 31 minutes of training for both stages on this machine) and the
    ``efficientnet-lite0`` encoder: their configs are ``weights/cpu/train_rotation.json`` and
    ``weights/cpu/train_translation.json``."""
    return LocalizerConfig()


PRESETS = {"cpu": cpu_config, "paper": paper_config}
