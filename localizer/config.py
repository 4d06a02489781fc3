"""Typed configuration of the localizer, with the paper's full-size preset and a small CPU preset.

Everything the network and its training need is here, with defaults in code; a run writes the
effective config next to its checkpoints and refuses to resume under a different one.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from localizer.edge_alignment import EdgeAlignmentConfig
from localizer.feature_extractor import FeatureExtractorConfig
from localizer.pose_regressor import PoseRegressorConfig
from localizer.rotation_pairs import PriorRange, RotationStageConfig
from localizer.structure_heading import StructureHeadingConfig
from sequences.errors import DataError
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
    # Where the training priors (each tile's centre and query heading, the noisy label) come from: "file" (the
    # logs' oxts_noisy/, tiles moved by tile_offset_*), "uniform-fixed" (the paper's +-20 m / +-10 deg drawn once per
    # frame), "uniform-per-sample" (drawn anew for every sample, as the papers' loaders do), "auto" (file where
    # the logs have oxts_noisy/, else uniform-per-sample).
    prior_source: str = "auto"

    def __post_init__(self) -> None:
        for name in ("tile_offset_m", "tile_offset_yaw_deg"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrainingConfig.{name}: {getattr(self, name)}; expected a number >= 0")
        if self.prior_source not in TRAINING_PRIORS:
            raise ValueError(f"TrainingConfig.prior_source: {self.prior_source!r}; expected one of {', '.join(TRAINING_PRIORS)}")


TRAINING_PRIORS = ("auto", "file", "uniform-fixed", "uniform-per-sample")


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
    rotation: RotationStageConfig = field(default_factory=RotationStageConfig)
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
        """A JSON localizer config, or a run folder's ``config.json`` (its ``config`` section); errors name the file."""
        return load_config(cls, path, section="config")


def load_config(cls: type, path: Path, section: str) -> Any:
    """A config dataclass from a JSON file holding its fields, or holding them under ``section`` (a run folder's
    ``config.json``); a DataError naming the file for an unreadable file, bad JSON, an unknown key or a wrong type."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as e:
        raise DataError(path, f"cannot read the config ({e.strerror})") from None
    except ValueError as e:
        raise DataError(path, f"not JSON ({e})") from None
    if isinstance(data, dict) and isinstance(data.get(section), dict):
        data = data[section]
    try:
        return from_dict(cls, data)
    except (TypeError, ValueError) as e:
        raise DataError(path, str(e)) from None


def from_dict(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Build a (nested) frozen dataclass from a dict (a JSON config); an unknown key or a value of the wrong type is a
    ValueError naming the key (``where``: the dotted path of ``data`` in the whole config)."""
    name = where or cls.__name__
    if not isinstance(data, dict):
        raise ValueError(f"{name}: expected a JSON object of {cls.__name__} fields, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{name}: unknown config keys {sorted(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        f = fields[key]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            kwargs[key] = from_dict(type(default), value, f"{name}.{key}")
        else:
            kwargs[key] = _checked(value, hints[key], f"{name}.{key}")
    return cls(**kwargs)


def _checked(value: Any, hint: Any, where: str) -> Any:
    """``value`` as a field of type ``hint`` (JSON lists become tuples); a ValueError naming ``where`` if it is not one."""
    options = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    if value is None and type(None) in options:
        return None
    for option in (o for o in options if o is not type(None)):
        origin = typing.get_origin(option) or option
        if origin is tuple and isinstance(value, (list, tuple)):
            return tuple(value)
        if origin is bool and isinstance(value, bool):
            return value
        if origin is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if origin is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if origin is str and isinstance(value, str):
            return value
        if origin not in (tuple, bool, int, float, str):
            return value  # a type this check does not know: the dataclass's own checks decide
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string", tuple: "a list", type(None): "null"}
    expected = " or ".join(words.get(typing.get_origin(o) or o, str(o)) for o in options)
    raise ValueError(f"{where}: {value!r}; expected {expected}")


#: The cross-view KITTI tiles' resolution at the loaders' latitude, 49.015 deg N (zoom 18 at scale 2), in m/px.
KITTI_TILE_MPP = 0.1958


def paper_config() -> LocalizerConfig:
    """The paper's sizes: 256x1024 ground, 512x512 satellite crops at the KITTI tiles' 0.1958 m/px, VGG16, 64
    channels, Swin at 1/4."""
    feats = FeatureExtractorConfig(backbone="vgg16", out_channels=64)
    return LocalizerConfig(
        geometry=GeometryConfig(ground_size_wh=(1024, 256), satellite_px=512, satellite_mpp=KITTI_TILE_MPP),
        rotation_features=feats,
        translation_features=feats,
        regressor=PoseRegressorConfig(in_channels=64, patch_size=4, embed_dim=48, window_size=8, num_heads=3),
    )


def cpu_config() -> LocalizerConfig:
    """Small enough to train on two CPU cores: 128x512 ground, 256-px satellite at 0.4 m, the small encoder.

    The shipped weights (``weights/cpu``) take the same ground images with 512-px tiles at 0.2 m (the paper's
    satellite geometry; 0.8-m feature cells; training times in weights/cpu/README.md) and the
    ``efficientnet-lite0`` encoder: their configs are ``weights/cpu/train_rotation.json`` and
    ``weights/cpu/train_translation.json``."""
    return LocalizerConfig()


PRESETS = {"cpu": cpu_config, "paper": paper_config}
