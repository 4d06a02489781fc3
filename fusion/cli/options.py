"""The choices of the ``g2s`` options, as Enums (so ``--help`` lists them and a typo fails at once)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer


class PoseSource(str, Enum):
    gt = "gt"
    prior = "prior"


class Preset(str, Enum):
    cpu = "cpu"
    kitti = "kitti"


class Stage(str, Enum):
    rotation = "rotation"
    translation = "translation"


class LocalizerPreset(str, Enum):
    cpu = "cpu"
    paper = "paper"


class RobustKernel(str, Enum):
    gnc = "gnc"
    cauchy = "cauchy"
    huber = "huber"
    none = "none"


class CorrelatedErrors(str, Enum):
    inflate = "inflate"
    bias_states = "bias-states"
    none = "none"


class Solver(str, Enum):
    lm = "lm"
    isam2 = "isam2"


class FactorCovariance(str, Enum):
    core = "core"
    calibrated = "calibrated"


class Heading(str, Enum):
    regressor = "regressor"
    structure = "structure"
    edges = "edges"


class SatelliteFeatures(str, Enum):
    per_frame = "per-frame"
    per_area = "per-area"


class RefinePrior(str, Enum):
    auto = "auto"
    file = "file"
    gps = "gps"
    uniform = "uniform"


class TrainingPrior(str, Enum):
    auto = "auto"
    file = "file"
    uniform_fixed = "uniform-fixed"
    uniform_per_sample = "uniform-per-sample"


class EvaluationPrior(str, Enum):
    uniform = "uniform"
    file = "file"


ODOMETRY_METAVAR = "kiss-icp|oxts|FILE"


def odometry_source(value: str) -> str:
    """``kiss-icp``, ``oxts``, or an existing trajectory file (checked as the command line is parsed)."""
    if value in ("kiss-icp", "oxts") or Path(value).is_file():
        return value
    raise typer.BadParameter(f"{value!r} is neither kiss-icp, oxts nor an existing trajectory file")
