"""The choices of the ``g2s`` options, as Enums (so ``--help`` lists them and a typo fails at once)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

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


def east_north_m(value: str) -> tuple[float, float]:
    """``E,N`` in metres (e.g. ``1.0,-0.7``) -> (east, north)."""
    parts = value.split(",")
    try:
        if len(parts) == 2:
            return float(parts[0]), float(parts[1])
    except ValueError:
        pass
    raise typer.BadParameter(f"{value!r}: expected east,north in metres, e.g. 1.0,-0.7")


def _checked_east_north(value: str) -> str:
    east_north_m(value)  # fails as the command line is parsed
    return value


MapOffsetOption = Annotated[
    str,
    typer.Option(
        metavar="E,N",
        parser=_checked_east_north,
        help="Write the orthophoto with its georeference off by this much (metres east, north; stated minus true), "
        "as a real one is: the fusion's map offset state can be checked against it (town.json records it).",
    ),
]

MapOffsetSigma = Annotated[
    float,
    typer.Option(
        min=1e-6,
        help="Sigma (m, east and north) of the error all registrations of a drive share: the map's georeference and "
        "the registrations' own bias (add a real orthophoto's stated accuracy).",
    ),
]


# ROS bag logs: which topics (found by message type where there is one of each) ----------------------------
CameraTopic = Annotated[str | None, typer.Option(help="ROS bag: the camera's Image or CompressedImage topic.", rich_help_panel="ROS bags")]
CameraInfoTopic = Annotated[str | None, typer.Option(help="ROS bag: the camera's CameraInfo topic.", rich_help_panel="ROS bags")]
GnssTopic = Annotated[str | None, typer.Option(help="ROS bag: the NavSatFix topic (the prior's position).", rich_help_panel="ROS bags")]
ImuTopic = Annotated[
    str | None, typer.Option(help="ROS bag: the Imu topic (its ENU orientation is the prior's heading).", rich_help_panel="ROS bags")
]
LidarTopic = Annotated[str | None, typer.Option(help="ROS bag: the PointCloud2 topic (for KISS-ICP).", rich_help_panel="ROS bags")]
CameraHeight = Annotated[
    float | None,
    typer.Option(
        help="ROS bag: the camera's height above the road in metres (default: from /tf_static's base_footprint).",
        rich_help_panel="ROS bags",
    ),
]
StampGap = Annotated[
    float,
    typer.Option(
        help="ROS bag: the largest stamp difference in seconds at which a message pairs with a camera frame.", rich_help_panel="ROS bags"
    ),
]


def bag_options(
    camera_topic: str | None,
    camera_info_topic: str | None,
    gnss_topic: str | None,
    imu_topic: str | None,
    lidar_topic: str | None,
    camera_height_m: float | None,
    max_stamp_gap_s: float,
):
    """The ROS bag reader's options from the command line."""
    from sequences.ros_bag import RosBagOptions

    return RosBagOptions(
        camera_topic=camera_topic,
        camera_info_topic=camera_info_topic,
        gnss_topic=gnss_topic,
        imu_topic=imu_topic,
        lidar_topic=lidar_topic,
        camera_height_m=camera_height_m,
        max_stamp_gap_s=max_stamp_gap_s,
    )


# Many logs on Ray (fusion.pipeline.ray_registration) ----------------------------------------------------------
Workers = Annotated[
    int,
    typer.Option(
        min=1,
        help="Ray workers (one CPU each) for the registrations of all logs: > 1 starts a local Ray cluster of this many CPUs "
        '(pip install -e ".[ray]"); default 1: one process, or with --ray-address one worker per CPU of the cluster.',
        rich_help_panel="Scaling",
    ),
]
RayAddress = Annotated[
    str | None,
    typer.Option(
        metavar="ADDR",
        help="Join the running Ray cluster at ADDR (its head node's host:port, or auto) instead of starting a local one; "
        "logs, map and --out on a file system every node shares.",
        rich_help_panel="Scaling",
    ),
]
