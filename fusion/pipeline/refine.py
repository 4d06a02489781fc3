"""``g2s refine``: a drive log and a satellite map in, a refined trajectory out.

:class:`RefinePipeline` runs the steps below in order; :meth:`RefinePipeline.run` lists them and nothing else.
Every input is opened and checked before the first frame is registered, so a bad argument fails in seconds.

1. ``_open_inputs``: the log (priors from its noisy GPS/compass, ``oxts_noisy/``, or the GPS model), the map
   (a GeoTIFF or a cross-view tile folder), the checkpoint and its calibration, the odometry source.
2. ``_check_output_folder``: ``DIR`` is new, or holds this refinement's registrations (and results).
3. ``_register_frames``: each keyframe's tile -> ``Localizer.register`` -> its calibrated measurement, each
   registration cached in ``DIR/registrations/`` as it is made (``fusion.pipeline.registration_cache``); with
   ``workers`` > 1 or a Ray address, Ray workers fill that cache first (``fusion.pipeline.ray_registration``).
4. ``_write_measurements``: ``measurements.jsonl`` and ``similarity_maps.npz``.
5. ``_compute_odometry``: KISS-ICP on the lidar, OXTS dead reckoning, or a trajectory file (cached).
6. ``_fuse``: the GTSAM factor graph (``fusion.graph``).
7. ``_write_trajectories``: ``fused.tum``, ``fused.kitti``, ``local_frame.json``, ``covariances.npy``, ``frames.csv``,
   ``fused_wgs84.csv`` and ``fused.geojson`` (``fusion.geo_export``: latitude, longitude, heading in true ENU).
8. ``_evaluate``: with ground truth, ``metrics.json``, ``table.txt``, ``errors.png``, ``consistency.png``, ``nees.png``.
9. ``_write_plots`` (``trajectories.png``, ``similarity.png``: a mid-drive keyframe's similarity map), ``_write_config`` (the whole effective config), ``_write_recording`` (rerun).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fusion.calibration import Calibration, load_calibration, measurement_nees
from fusion.geo_export import write_geo_outputs
from fusion.graph import (
    CORRELATED_ERRORS,
    FusionResult,
    GpsTrack,
    GraphConfig,
    along_road_resolved,
    correlation_figures,
    fuse,
    fuse_joint,
    gps_odometry_poses,
    map_offset_figures,
)
from fusion.measurement import MeasurementRules, PoseMeasurement, measurement_from_registration
from fusion.measurement_io import FACTOR_COVARIANCES, MeasurementRecord, write_measurements
from fusion.metrics import comparison_rows, format_table
from fusion.odometry import (
    Odometry,
    OdometryNoise,
    compose_relative,
    kiss_icp_odometry,
    oxts_dead_reckoning,
    read_odometry_file,
    relative_poses,
)
from fusion.pipeline import registration_cache as cache
from fusion.pipeline.fuse_files import JOINT_NAME, write_joint_summary
from fusion.pipeline.ray_registration import register_ahead
from fusion.viz.plots import (
    write_consistency_plot,
    write_error_curves,
    write_nees_plot,
    write_similarity_plot,
    write_trajectory_plot,
)
from localizer.area_features import AreaFeatures
from localizer.checkpoint import CHECKPOINT_NAME, default_checkpoint
from localizer.config import HEADINGS, from_dict, load_config
from localizer.correlation import CorrelationGrid
from localizer.registration import Localizer, Registration
from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.files import atomic_write, atomic_write_bytes, atomic_write_text
from sequences.local_frame import write_local_frame
from sequences.logs import open_log
from sequences.maps import open_map
from sequences.ros_bag import RosBagLog, RosBagOptions
from sequences.satellite_map import GeoTiffMap, SatelliteMap, TileGrid
from sequences.trajectory_io import planar_to_kitti_camera_poses, planar_to_poses, write_kitti_trajectory, write_tum_trajectory

log = logging.getLogger(__name__)
Progress = Callable[[str, int, int], None]
CONFIG_NAME = "config.json"
ODOMETRY_CACHE = "odometry.tum"
ODOMETRY_IDENTITY = "odometry.json"
ODOMETRY_SOURCES = ("kiss-icp", "oxts")  # or a trajectory file
PRIORS = ("auto", "file", "gps", "uniform")
SATELLITE_FEATURES = ("per-frame", "per-area")


@dataclass(frozen=True)
class RefineConfig:
    """Everything that decides a refinement's result; written to ``DIR/config.json`` and checked on a rerun.
    How each default was chosen: ``docs/results.md``."""

    odometry: str = "kiss-icp"  # kiss-icp (the log's lidar) | oxts (dead reckoning) | a trajectory file (KITTI or .tum)
    keyframe_every: int = 1  # register every k-th frame; odometry carries the rest
    robust_kernel: str = GraphConfig.robust_kernel  # gnc | cauchy | huber | none (fusion.graph)
    kiss_icp_ground_band_m: float | None = 0.2  # lidar returns this close to the road plane are dropped; None: kept
    odometry_noise: OdometryNoise = field(default_factory=OdometryNoise)
    prior: str = "auto"  # auto: oxts_noisy/ where the log has it, else the GPS model | file | gps | uniform
    prior_seed: int = 0  # seed of a simulated prior (gps, uniform)
    max_frames: int | None = None  # refine only the first N frames; None: all
    use_gps: bool = True  # the log's GPS positions as a track whose error wanders (Gauss-Markov bias states)
    min_heading_sigma_deg: float | None = None  # floor of the heading measurements' sigma; None: the heading source's
    aligned_heading_floor_deg: float = 2.0  # that floor for the aligned heading ("edges")
    other_heading_floor_deg: float = 5.0  # and for the others ("regressor", "structure": the compass's bias wanders)
    satellite_features: str = "per-frame"  # per-frame (the paper's, per pair) | per-area (once per map block: faster)
    factor_covariance: str = GraphConfig.factor_covariance  # core (a right registration's) | calibrated (NEES 3)
    heading: str | None = None  # regressor | structure | edges; None: the checkpoint's
    correlated_errors: str = GraphConfig.correlated_errors  # inflate | bias-states | none (fusion.graph, fusion.error_model)
    map_offset_sigma_m: float = GraphConfig.map_offset_sigma_m  # the error all registrations share (the map's, theirs)

    def __post_init__(self) -> None:
        checks = [
            ("keyframe_every", self.keyframe_every >= 1, "an integer >= 1"),
            ("max_frames", self.max_frames is None or self.max_frames >= 1, "None or an integer >= 1"),
            ("prior", self.prior in PRIORS, " | ".join(PRIORS)),
            ("satellite_features", self.satellite_features in SATELLITE_FEATURES, " | ".join(SATELLITE_FEATURES)),
            ("factor_covariance", self.factor_covariance in FACTOR_COVARIANCES, " | ".join(FACTOR_COVARIANCES)),
            ("heading", self.heading is None or self.heading in HEADINGS, "None | " + " | ".join(HEADINGS)),
            ("odometry", bool(self.odometry), "kiss-icp | oxts | a trajectory file"),
            ("correlated_errors", self.correlated_errors in CORRELATED_ERRORS, " | ".join(CORRELATED_ERRORS)),
        ]
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"RefineConfig.{name}: {getattr(self, name)!r}; expected {expected}")
        self.graph()  # checks the robust kernel

    def graph(self) -> GraphConfig:
        return GraphConfig(
            robust_kernel=self.robust_kernel,
            odometry_noise=self.odometry_noise,
            factor_covariance=self.factor_covariance,
            correlated_errors=self.correlated_errors,
            map_offset_sigma_m=self.map_offset_sigma_m,
        )

    def heading_floor_deg(self, heading: str) -> float:
        """The floor of the heading measurements' sigma for registrations made at ``heading``."""
        if self.min_heading_sigma_deg is not None:
            return self.min_heading_sigma_deg
        return self.aligned_heading_floor_deg if heading == "edges" else self.other_heading_floor_deg

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RefineConfig:
        """From a dict (unknown keys are an error naming them)."""
        return from_dict(cls, data)

    @classmethod
    def load(cls, path: Path) -> RefineConfig:
        """A JSON file holding a RefineConfig, or a refine run folder's ``config.json`` (its ``refine`` section)."""
        return load_config(cls, path, section="refine")


@dataclass(frozen=True)
class RefineInputs:
    log: DriveLog
    satellite: SatelliteMap
    localizer: Localizer
    calibration: Calibration
    checkpoint: Path
    frames: int  # how many frames of the log are refined
    keyframes: list[int]  # the frames to register: every k-th whose tile lies inside the map
    odometry_file: Odometry | None  # the odometry read from a file (checked before anything runs), else None


@dataclass(frozen=True)
class SimilarityMaps:
    """Every keyframe's similarity map in one array (allocated once: held per frame, small arrays would
    fragment the heap of a long log), with each map's metric grid."""

    frames: np.ndarray  # (K,) frame index of each map
    maps: np.ndarray  # (K, h, w) float32 NCC
    tile_centre_en: np.ndarray  # (K, 2) local east/north of each map's tile centre
    grid: CorrelationGrid  # cell -> offset from the tile centre (the same for every map)


@dataclass(frozen=True)
class RefineResult:
    out: Path
    poses: np.ndarray  # (N, 3) fused
    covariances: np.ndarray  # (N, 3, 3)
    measurements: list[PoseMeasurement]
    metrics: dict[str, dict[str, float]] | None
    registered_now: int  # registrations computed in this run (the rest came from the cache)
    recording: Path | None = None

    @property
    def table(self) -> str | None:
        return format_table(self.metrics) if self.metrics else None


# Inputs ------------------------------------------------------------------------------------------------


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _odometry_from_file(path: Path, frames: int) -> Odometry:
    """The odometry trajectory file, read and checked (at least ``frames`` poses) before anything runs."""
    if not path.is_file():
        raise DataError(path, "odometry file not found (expected kiss-icp, oxts, or a KITTI / .tum trajectory file)")
    odo = read_odometry_file(path)
    if len(odo.poses) < frames:
        raise DataError(path, f"odometry has {len(odo.poses)} poses for the log's {frames} refined frames")
    return odo


def open_inputs(
    log_dir: Path,
    map_path: Path,
    checkpoint: Path | None,
    config: RefineConfig,
    bag: RosBagOptions | None = None,
    localizer: Localizer | None = None,
) -> RefineInputs:
    """Open and check every input (``bag``: which topics of a ROS bag log); nothing is registered or written yet.
    ``localizer``: the model of ``checkpoint`` at ``config.heading``, already loaded (a Ray worker loads it once)."""
    checkpoint = default_checkpoint(checkpoint)
    localizer = localizer or Localizer.from_checkpoint(checkpoint, heading=config.heading)
    calibration = load_calibration(checkpoint)
    g = localizer.config.geometry
    log_ = open_log(Path(log_dir), tuple(g.ground_size_wh), config.prior, config.prior_seed, bag)
    n = len(log_) if config.max_frames is None else min(len(log_), config.max_frames)
    odometry_file = None
    if config.odometry == "kiss-icp" and not log_.has_lidar:
        raise DataError(log_.path, "odometry kiss-icp needs lidar scans, which this log lacks; use oxts or a trajectory file (--odometry)")
    if config.odometry == "oxts" and not getattr(log_, "has_oxts", False):
        raise DataError(log_.path, "odometry oxts integrates a KITTI drive's oxts/ (speed and yaw rate), which this log lacks (--odometry)")
    if config.odometry not in ODOMETRY_SOURCES:
        odometry_file = _odometry_from_file(Path(config.odometry), n)
    satellite = open_map(map_path, log_)
    priors = log_.prior_poses()
    if priors is None:
        raise DataError(log_.path, "no prior poses (GPS/compass) to refine")
    keyframes = list(range(0, n, config.keyframe_every))
    inside = [i for i in keyframes if satellite.covers(TileGrid(tuple(priors[i, :2]), (g.satellite_px,) * 2, g.satellite_mpp))]
    if not inside:
        raise DataError(
            Path(map_path),
            f"does not cover the drive: no keyframe's {g.satellite_px}-px tile at "
            f"{g.satellite_mpp} m/px lies inside it ({log_.name}, {len(keyframes)} keyframes)",
        )
    if len(inside) < len(keyframes):
        log.warning(
            "%d of %d keyframes have tiles reaching outside %s: they get no registration (odometry carries them)",
            len(keyframes) - len(inside),
            len(keyframes),
            Path(map_path).name,
        )
    return RefineInputs(log_, satellite, localizer, calibration, checkpoint, n, inside, odometry_file)


def inference_config(localizer: dict[str, Any]) -> dict[str, Any]:
    """A localizer config without its ``training`` section: how the weights were trained does not change a registration."""
    return {k: v for k, v in localizer.items() if k != "training"}


def registration_identity(log_dir: Path, map_path: Path, inputs: RefineInputs, config: RefineConfig) -> dict[str, Any]:
    """What a cached registration depends on: a cache of another identity does not apply."""
    ckpt_file = inputs.checkpoint / CHECKPOINT_NAME if inputs.checkpoint.is_dir() else inputs.checkpoint
    topics = {"bag_topics": inputs.log.topics} if isinstance(inputs.log, RosBagLog) else {}
    return _jsonable(
        {
            **topics,
            "log": str(Path(log_dir).resolve()),
            "map": str(Path(map_path).resolve()),
            "checkpoint_sha256": _file_digest(ckpt_file),
            "localizer": inference_config(inputs.localizer.config.to_dict()),
            "prior": config.prior,
            "prior_seed": config.prior_seed,
            "satellite_features": _features_mode(inputs, config),
        }
    )


def _features_mode(inputs: RefineInputs, config: RefineConfig) -> str:
    """Per-area satellite features need a GeoTIFF; a tile folder (one tile per frame) is always per frame."""
    return config.satellite_features if isinstance(inputs.satellite, GeoTiffMap) else "per-frame"


# Registrations ----------------------------------------------------------------------------------------


def register_frame(inputs: RefineInputs, i: int, area: AreaFeatures | None = None) -> Registration:
    """Frame ``i``'s registration, with its inspection images (what the cache stores). ``area``: satellite features
    computed once per map block (``localizer.area_features``, the per-area mode) instead of per tile.

    The one per-frame code path: :func:`registrations` and the Ray workers (``fusion.pipeline.ray_registration``) both call it."""
    g = inputs.localizer.config.geometry
    frame = inputs.log[i]
    p = frame.prior
    if area is None:
        tile = inputs.satellite.cut_tile((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp)
        return inputs.localizer.register(frame, tile, keep_views=True, detail_tile=inputs.localizer.detail_tile(inputs.satellite, tile))
    features = area.tile((p.x_m, p.y_m), rotation=inputs.localizer.uses_rotation_features)
    tile = None  # a heading that reads the tile's pixels gets the tile cut at the features' lattice point
    if inputs.localizer.reads_tile_pixels:
        tile = inputs.satellite.cut_tile(features.centre_en, g.satellite_px, g.satellite_mpp)
    return inputs.localizer.register(
        frame,
        tile,
        keep_views=True,
        features=features,
        detail_tile=None if tile is None else inputs.localizer.detail_tile(inputs.satellite, tile),
    )


def satellite_area_features(inputs: RefineInputs, config: RefineConfig) -> AreaFeatures | None:
    """The per-area satellite features where the run uses them (``RefineConfig.satellite_features``), else None."""
    return inputs.localizer.area_features(inputs.satellite) if _features_mode(inputs, config) == "per-area" else None


def registrations(
    inputs: RefineInputs, out: Path, keyframes: list[int], progress: Progress | None = None, per_area: bool = False
) -> Iterator[tuple[Registration, bool]]:
    """Each keyframe's registration, from the cache where it is there, else registered and cached at once;
    -> (registration without its inspection images, whether it was computed now).

    ``per_area``: satellite features computed once per map block (``localizer.area_features``) instead of per tile.
    """
    area = inputs.localizer.area_features(inputs.satellite) if per_area else None
    for done, i in enumerate(keyframes, start=1):
        path = cache.cache_path(out, i)
        reg = cache.load_cached(path)
        if reg is None and path.is_file():
            log.warning("%s: unreadable cached registration; registering frame %d again", path, i)
        computed = reg is None
        if computed:
            reg = register_frame(inputs, i, area)
            cache.save_registration(path, reg)
            reg = replace(reg, views=None)
        yield reg, computed
        if progress is not None:
            progress("register", done, len(keyframes))


# Outputs ----------------------------------------------------------------------------------------------

FRAME_COLUMNS = (
    "frame",
    "t",
    "prior_x",
    "prior_y",
    "prior_yaw",
    "per_frame_x",
    "per_frame_y",
    "per_frame_yaw",
    "fused_x",
    "fused_y",
    "fused_yaw",
    "fused_cov_xx",
    "fused_cov_xy",
    "fused_cov_yy",
    "fused_cov_yawyaw",
    "meas_cov_xx",
    "meas_cov_xy",
    "meas_cov_yy",
    "meas_cov_yawyaw",
    "peak_ratio",
    "entropy",
    "mode_mass",
    "inlier",
    "along_resolved",
    "gt_x",
    "gt_y",
    "gt_yaw",
)


def write_frames_csv(
    path: Path,
    times_s: np.ndarray,
    priors: np.ndarray,
    fused: FusionResult,
    measurements: dict[int, PoseMeasurement],
    gt: np.ndarray | None,
    resolved: np.ndarray | None = None,
) -> Path:
    """One row per frame: prior, per-frame estimate (keyframes), fused pose, covariances, quality, inlier flag, and
    whether the registrations resolved the frame along the road (``along_resolved``; empty without a GPS track)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(FRAME_COLUMNS)
    nan4 = ["", "", "", ""]
    for i in range(len(fused.poses)):
        m = measurements.get(i)
        c = fused.covariances[i]
        row = [
            i,
            f"{times_s[i]:.6f}",
            *(f"{v:.4f}" for v in priors[i]),
            *((f"{m.x_m:.4f}", f"{m.y_m:.4f}", f"{m.yaw_rad:.6f}") if m else ("", "", "")),
            *(f"{v:.4f}" for v in fused.poses[i]),
            *(f"{v:.6g}" for v in (c[0, 0], c[0, 1], c[1, 1], c[2, 2])),
            *((f"{v:.6g}" for v in (m.cov[0, 0], m.cov[0, 1], m.cov[1, 1], m.cov[2, 2])) if m else nan4),
            *((f"{m.peak_ratio:.4g}", f"{m.entropy:.4f}", f"{m.mode_mass:.4f}", int(m.inlier)) if m else nan4),
            "" if resolved is None else int(resolved[i]),
            *((f"{v:.4f}" for v in gt[i]) if gt is not None else ("", "", "")),
        ]
        writer.writerow(row)
    return atomic_write_text(path, buffer.getvalue())


def write_similarity_maps(path: Path, maps: SimilarityMaps) -> Path:
    """All similarity maps of the log in one ``.npz``: ``maps`` (K, h, w), ``frames``, and each map's metric grid
    (``tile_centre_en`` (K, 2), ``crop_rc`` (2,), ``metres_per_cell``): cell (r, c) is the body at
    tile centre + ((c - crop_c) * m, -(r - crop_r) * m)."""
    g = maps.grid

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # straight to the file: no second copy of the maps in memory
            np.savez_compressed(
                f,
                maps=maps.maps,
                frames=maps.frames,
                tile_centre_en=maps.tile_centre_en,
                crop_rc=np.array([g.crop_row, g.crop_col]),
                metres_per_cell=np.array(g.metres_per_cell),
            )

    return atomic_write(path, write)


def write_trajectories(out: Path, poses: np.ndarray, times_s: np.ndarray, local_frame=None, heights_m: np.ndarray | None = None) -> None:
    """``fused.tum`` (local east/north; z the log's GNSS height above its first frame where it has one, else 0),
    ``fused.kitti`` (KITTI camera convention, planar) and, for a log with geography, ``local_frame.json``."""
    write_tum_trajectory(out / "fused.tum", planar_to_poses(poses, heights_m), times_s)
    write_kitti_trajectory(out / "fused.kitti", planar_to_kitti_camera_poses(poses))
    if local_frame is not None:
        write_local_frame(out / "local_frame.json", local_frame)


def write_covariances(path: Path, covariances: np.ndarray) -> Path:
    buffer = io.BytesIO()
    np.save(buffer, covariances)
    return atomic_write_bytes(path, buffer.getvalue())


def _anchored(start: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Odometry alone, started at the first prior."""
    return compose_relative(np.asarray(start, float), relative)


def _measurement_nees(measurements: list[PoseMeasurement], gt: np.ndarray) -> dict[str, float]:
    """Mean and median 3-DoF NEES of the inlier measurements' calibrated covariances against the ground truth."""
    nees = [measurement_nees(m, gt[m.frame])[2] for m in measurements if m.inlier]
    if not nees:
        return {}
    return {"measurement_nees_mean": float(np.mean(nees)), "measurement_nees_median": float(np.median(nees))}


# The pipeline -----------------------------------------------------------------------------------------


class RefinePipeline:
    """One drive log refined against a satellite map (the module's steps, in order, by :meth:`run`).

    ``recorder``: a ``fusion.viz`` recorder (rerun) or None; ``progress(step, done, total)`` is called as work is done.
    """

    def __init__(
        self,
        log_dir: Path,
        map_path: Path,
        out: Path,
        checkpoint: Path | None = None,
        config: RefineConfig = RefineConfig(),
        progress: Progress | None = None,
        recorder=None,
        bag: RosBagOptions | None = None,
        joint_with: tuple[str, ...] = (),
    ) -> None:
        self.log_dir, self.map_path, self.out = Path(log_dir), Path(map_path), Path(out)
        self.checkpoint, self.config, self.progress, self.recorder = checkpoint, config, progress, recorder
        self.bag = bag
        self.joint_with = joint_with  # the other logs fused in the same graph (refine_joint), as given
        self.registered_ahead = 0  # registrations made for this log before prepare() (by Ray workers), counted as now

    def run(self) -> RefineResult:
        self.open()
        self.prepare()
        self._fuse()
        return self.finish()

    def open(self, localizer: Localizer | None = None) -> None:
        """Steps 1-2: every input opened and checked, and the output folder. ``localizer``: the model, already loaded
        (several logs share one)."""
        self._open_inputs(localizer)
        self._check_output_folder()

    def prepare(self) -> None:
        """Steps 3-5: the registrations, their measurements and the odometry (after :meth:`open`)."""
        self._register_frames()
        self._write_measurements()
        self._compute_odometry()
        self._select_factors()

    def finish(self) -> RefineResult:
        """Steps 7-9, after the graph was solved (:meth:`_fuse`, or with other drives: :func:`refine_joint`)."""
        self._write_trajectories()
        self._evaluate()
        self._write_plots()
        self._write_config()
        self._write_recording()
        return RefineResult(
            self.out, self.fused.poses, self.fused.covariances, self.measurements, self.metrics, self.registered_now, self.recording
        )

    # 1-2. Inputs and the output folder
    def _open_inputs(self, localizer: Localizer | None = None) -> None:
        self.inputs = open_inputs(self.log_dir, self.map_path, self.checkpoint, self.config, self.bag, localizer)
        n, log_ = self.inputs.frames, self.inputs.log
        self.times = log_.timestamps_s[:n]
        self.priors = log_.prior_poses()[:n]
        self.gt = None if log_.ground_truth_poses() is None else log_.ground_truth_poses()[:n]
        rules = self.inputs.calibration.rules(MeasurementRules())
        floor = math.radians(self.config.heading_floor_deg(self.inputs.localizer.config.heading))
        self.rules = replace(rules, yaw_sigma_rad=max(rules.yaw_sigma_rad, floor))
        self.identity = registration_identity(self.log_dir, self.map_path, self.inputs, self.config)  # hashes the checkpoint once

    def effective_config(self) -> dict[str, Any]:
        """The whole effective config of this run: inputs, refine, graph, measurement rules, localizer."""
        from fusion import __version__

        ident = self.identity
        return _jsonable(
            {
                "g2s_version": __version__,
                "log": ident["log"],
                "map": ident["map"],
                "checkpoint": str(self.inputs.checkpoint.resolve()),
                "checkpoint_sha256": ident["checkpoint_sha256"],
                "refine": asdict(self.config),
                "graph": asdict(self.config.graph()),
                "measurement": asdict(self.rules),
                "localizer": self.inputs.localizer.config.to_dict(),
                **({"joint_with": list(self.joint_with)} if self.joint_with else {}),
            }
        )

    def _check_output_folder(self) -> None:
        out = self.out
        wanted = self.effective_config()
        path = out / CONFIG_NAME
        if path.is_file():
            try:
                stored = json.loads(path.read_text())
            except (OSError, ValueError) as e:
                raise DataError(path, f"unreadable ({e}); pick another --out or remove the file") from None
            keys = [k for k in cache.differing_keys(stored, wanted) if k != "g2s_version"]
            if keys:
                raise DataError(
                    out,
                    "holds the results of a different refinement ("
                    + cache.describe_differences(stored, wanted, keys)
                    + "); pick another --out, or remove its config.json to refine into it again "
                    "(the registrations that still apply are kept)",
                )
        elif out.exists() and not (cache.cache_dir(out) / cache.IDENTITY_NAME).is_file() and any(out.iterdir()):
            raise DataError(out, "exists and is not a g2s refine output folder; pick another --out")
        cache.check_identity(out, self.identity)

    # 3-4. Registrations and measurements
    def _register_frames(self) -> None:
        """Register (or read from the cache) every keyframe and turn each into its measurement as it comes:
        memory stays flat with the log's length but for one similarity map and one measurement per keyframe."""
        inputs, keyframes = self.inputs, self.inputs.keyframes
        geometry = inputs.localizer.config.geometry
        grid = inputs.localizer.translation.grid
        maps = np.empty((len(keyframes),) + grid.size_hw, np.float32)
        centres = np.empty((len(keyframes), 2))
        self.measurements, self.registered_now = [], self.registered_ahead
        per_area = _features_mode(inputs, self.config) == "per-area"
        for j, (reg, now) in enumerate(registrations(inputs, self.out, keyframes, self.progress, per_area)):
            if reg.similarity.shape != maps.shape[1:]:
                raise DataError(
                    cache.cache_path(self.out, reg.frame_index),
                    f"a {reg.similarity.shape} similarity map; this model's {geometry.satellite_px}-px tiles "
                    f"give {maps.shape[1:]} (a cache of another checkpoint?)",
                )
            maps[j], centres[j] = reg.similarity, reg.tile_centre_en
            self.measurements.append(measurement_from_registration(reg, float(self.times[reg.frame_index]), self.rules))
            self.registered_now += now
        self.maps = SimilarityMaps(np.asarray(keyframes), maps, centres, grid)

    def _write_measurements(self) -> None:
        frame = self.inputs.log.local_frame
        records = [
            MeasurementRecord(
                m.frame,
                m.t_s,
                np.array([m.x_m, m.y_m, m.yaw_rad]),
                m.cov,
                {"peak_ratio": m.peak_ratio, "entropy": m.entropy, "mode_mass": m.mode_mass, "inlier": m.inlier},
                m.core_cov,
            )
            for m in self.measurements
        ]
        write_measurements(self.out / "measurements.jsonl", records, (frame.origin_lat_deg, frame.origin_lon_deg))
        write_similarity_maps(self.out / "similarity_maps.npz", self.maps)

    # 5. Odometry
    def _odometry_identity(self) -> dict[str, Any]:
        source = self.config.odometry
        ident: dict[str, Any] = {"odometry": source, "frames": self.inputs.frames}
        if source == "kiss-icp":
            ident["kiss_icp_ground_band_m"] = self.config.kiss_icp_ground_band_m
        elif source != "oxts":
            ident["sha256"] = _file_digest(Path(source))
        return ident

    def _compute_odometry(self) -> None:
        """The odometry, from ``DIR/odometry.tum`` when an earlier run of the same source wrote it (KISS-ICP is slow)."""
        path, ident_path = self.out / ODOMETRY_CACHE, self.out / ODOMETRY_IDENTITY
        ident = self._odometry_identity()
        if path.is_file() and ident_path.is_file() and _read_json(ident_path) == ident:
            try:
                cached = read_odometry_file(path).poses
                if len(cached) == self.inputs.frames:
                    self.relative = relative_poses(cached)
                    return
                log.warning("%s: %d poses for %d frames (truncated?); computing the odometry again", path, len(cached), self.inputs.frames)
            except DataError as e:  # a truncated cache is computed again
                log.warning("%s; computing the odometry again", e)
        if self.progress is not None:
            self.progress("odometry", 0, 1)
        odo = self._odometry()
        times = odo.timestamps_s if odo.timestamps_s is not None else self.times
        write_tum_trajectory(path, planar_to_poses(odo.poses), times)
        atomic_write_text(ident_path, json.dumps(ident) + "\n")
        if self.progress is not None:
            self.progress("odometry", 1, 1)
        self.relative = relative_poses(read_odometry_file(path).poses)  # as a later run reads it: runs agree to the digit

    def _odometry(self) -> Odometry:
        n, log_ = self.inputs.frames, self.inputs.log
        if self.config.odometry == "kiss-icp":
            odo = kiss_icp_odometry(log_, ground_band_m=self.config.kiss_icp_ground_band_m, frames=n)
        elif self.config.odometry == "oxts":
            odo = oxts_dead_reckoning(log_)
        else:
            odo = self.inputs.odometry_file
        return Odometry(odo.poses[:n], None if odo.timestamps_s is None else odo.timestamps_s[:n])

    # 6. The factor graph
    def _select_factors(self) -> None:
        which = self.config.factor_covariance
        self.accepted = {m.frame: (np.array([m.x_m, m.y_m, m.yaw_rad]), m.factor_cov(which)) for m in self.measurements if m.inlier}
        if not self.accepted:
            log.warning(
                "%s: no registration passed the inlier rule; the trajectory is anchored by all of them (robust kernel)", self.log_dir
            )
            self.accepted = {m.frame: (np.array([m.x_m, m.y_m, m.yaw_rad]), m.factor_cov(which)) for m in self.measurements}
        self.gps = GpsTrack.from_priors(self.priors, self.times) if self.config.use_gps else None

    def sequence(self) -> tuple:
        """This drive's part of a factor graph (``fusion.graph.fuse_joint``): odometry, registrations, GPS."""
        return (self.relative, self.accepted, [], self.gps)

    def _fuse(self) -> None:
        self.set_fused(fuse(self.relative, self.accepted, self.config.graph(), gps=self.gps))

    def set_fused(self, fused: FusionResult) -> None:
        self.fused = fused
        gps, graph = self.gps, self.config.graph()
        self.resolved = None if gps is None else along_road_resolved(self.fused, self.relative, gps, graph)

    # 7. Trajectories
    def _write_trajectories(self) -> None:
        heights = self.inputs.log.heights_m()
        heights = None if heights is None else heights[: self.inputs.frames]
        write_trajectories(self.out, self.fused.poses, self.times, self.inputs.log.local_frame, heights)
        write_covariances(self.out / "covariances.npy", self.fused.covariances)
        inlier = np.full(self.inputs.frames, np.nan)
        for m in self.measurements:
            inlier[m.frame] = float(m.inlier)
        frame = self.inputs.log.local_frame
        write_geo_outputs(self.out, self.times, self.fused.poses, self.fused.covariances, frame, {"inlier": inlier})
        by_frame = {m.frame: m for m in self.measurements}
        write_frames_csv(self.out / "frames.csv", self.times, self.priors, self.fused, by_frame, self.gt, self.resolved)

    # 8. Against ground truth
    def _evaluate(self) -> None:
        n = self.inputs.frames
        per_frame = np.full((n, 3), np.nan)
        for m in self.measurements:
            per_frame[m.frame] = (m.x_m, m.y_m, m.yaw_rad)
        self.estimates = {
            "odometry": _anchored(self.priors[0], self.relative),
            "gps_odometry": gps_odometry_poses(self.relative, self.priors, self.config.graph()),
            "per_frame": per_frame,
            "fused": self.fused.poses,
        }
        self.metrics = None
        if self.gt is None:
            return
        self.metrics = comparison_rows(self.estimates, self.gt, self.fused.covariances)
        keyframes_all = len(range(0, n, self.config.keyframe_every))
        self.metrics["fused"].update(
            {
                "measurements": float(len(self.measurements)),
                "measurements_inlier": float(len(self.accepted)),
                "keyframes_outside_map": float(keyframes_all - len(self.inputs.keyframes)),
                **_measurement_nees(self.measurements, self.gt),
                **({} if self.resolved is None else {"along_resolved_share": float(np.mean(self.resolved))}),
                **correlation_figures(self.fused),
                **map_offset_figures(self.fused),
            }
        )
        atomic_write_text(self.out / "metrics.json", json.dumps(self.metrics, indent=2) + "\n")
        atomic_write_text(self.out / "table.txt", format_table(self.metrics) + "\n")
        write_error_curves(self.out / "errors.png", self.estimates, self.gt)
        write_consistency_plot(self.out / "consistency.png", self.fused.poses, self.fused.covariances, self.gt)
        write_nees_plot(self.out / "nees.png", self.times, self.fused.poses, self.fused.covariances, self.gt)

    # 9. Plots, config, recording
    def _write_plots(self) -> None:
        write_trajectory_plot(
            self.out / "trajectories.png",
            self.inputs.satellite,
            {"ground_truth": self.gt, "gps_prior": self.priors, "per_frame": self.estimates["per_frame"], "fused": self.fused.poses},
        )
        j = len(self.maps.frames) // 2  # a keyframe mid-drive; g2s view shows every frame's
        frame, centre, g = int(self.maps.frames[j]), self.maps.tile_centre_en[j], self.maps.grid
        truth = None if self.gt is None else tuple(self.gt[frame, :2] - centre)
        write_similarity_plot(self.out / "similarity.png", self.maps.maps[j], g.metres_per_cell, (g.crop_row, g.crop_col), truth)

    def _write_config(self) -> None:
        atomic_write_text(self.out / CONFIG_NAME, json.dumps(self.effective_config(), indent=2) + "\n")

    def _write_recording(self) -> None:
        self.recording = None
        if self.recorder is None:
            return
        keyframes = set(self.inputs.keyframes)

        def registration(i: int) -> Registration | None:
            return cache.load_cached(cache.cache_path(self.out, i), views=True) if i in keyframes else None

        self.recording = self.recorder.log_refinement(
            self.inputs.log,
            self.inputs.satellite,
            self.inputs.localizer.config.geometry,
            registration,
            self.measurements,
            self.estimates,
            self.fused.covariances,
            self.gt,
            self.progress,
        )


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _jsonable(value: Any) -> Any:
    """Tuples and numpy scalars as JSON has them, so a config read back compares equal."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def log_names(logs: list[Path]) -> list[str]:
    """One output subfolder name per log: its own name, numbered where two logs share one."""
    names = [Path(p).name.removesuffix(".bag").removesuffix(".mcap").removesuffix(".db3") for p in logs]
    if len(set(names)) < len(names):
        names = [f"{i:02d}_{n}" for i, n in enumerate(names)]
    return names


def refine_logs(
    logs: list[Path],
    map_path: Path,
    out: Path,
    checkpoint: Path | None = None,
    config: RefineConfig = RefineConfig(),
    progress: Progress | None = None,
    recorders: list | None = None,
    bag: RosBagOptions | None = None,
    joint: bool = False,
    workers: int | None = 1,
    ray_address: str | None = None,
) -> list[RefineResult]:
    """Several drive logs against one map, each log's results in ``out/<log name>/`` as a single-log run writes
    them. Every log is opened and checked before the first frame of any is registered.

    ``joint``: all in one factor graph (``fusion.graph.fuse_joint``): the drives share the map's georeference
    error, one offset state, which ``out/joint.json`` reports. Otherwise each log is fused on its own.

    ``workers`` > 1 or ``ray_address``: the registrations of all logs run on Ray first (``fusion.pipeline.ray_registration``;
    ``workers`` None: one per CPU of the cluster at ``ray_address``); the rest runs here, on the registrations they cached."""
    if joint and len(logs) < 2:
        raise ValueError("refine --joint: give two or more logs")
    if joint and config.correlated_errors == "none":
        raise ValueError("refine --joint: the drives share the map offset state of --correlated-errors inflate or bias-states; got none")
    names = log_names(logs)
    recorders = recorders or [None] * len(logs)
    pipelines = []
    for k, (path, name) in enumerate(zip(logs, names)):
        others = tuple(str(p) for j, p in enumerate(logs) if j != k) if joint else ()
        pipelines.append(RefinePipeline(path, map_path, Path(out) / name, checkpoint, config, progress, recorders[k], bag, others))
    results = _run_pipelines(pipelines, joint, workers, ray_address, progress)
    if joint:
        write_joint_summary(Path(out) / JOINT_NAME, {name: str(path) for name, path in zip(names, logs)}, [p.fused for p in pipelines])
    return results


def _run_pipelines(
    pipelines: list[RefinePipeline], joint: bool, workers: int | None, ray_address: str | None, progress: Progress | None
) -> list[RefineResult]:
    """Open every pipeline, register on Ray where asked, then prepare, fuse (each alone or ``joint``) and finish each."""
    localizer = None
    for p in pipelines:  # the same checkpoint and heading: the model loaded once, for every log
        p.open(localizer)
        localizer = p.inputs.localizer
    register_ahead(pipelines, workers, ray_address, progress)  # nothing without workers > 1 or an address
    if not joint:
        results = []
        for p in pipelines:  # one log after another: each log's results are written before the next is prepared
            p.prepare()
            p._fuse()
            results.append(p.finish())
        return results
    for p in pipelines:
        p.prepare()
    fused = fuse_joint([p.sequence() for p in pipelines], pipelines[0].config.graph())
    for p, result in zip(pipelines, fused):
        p.set_fused(result)
    return [p.finish() for p in pipelines]


def refine(
    log_dir: Path,
    map_path: Path,
    out: Path,
    checkpoint: Path | None = None,
    config: RefineConfig = RefineConfig(),
    progress: Progress | None = None,
    recorder=None,
    bag: RosBagOptions | None = None,
    workers: int | None = 1,
    ray_address: str | None = None,
) -> RefineResult:
    """Refine one drive log (a KITTI raw drive or a ROS bag, ``bag`` choosing its topics) against a satellite map
    (:class:`RefinePipeline`); returns what it wrote. ``workers``, ``ray_address``: its registrations on Ray (:func:`refine_logs`)."""
    pipeline = RefinePipeline(log_dir, map_path, out, checkpoint, config, progress, recorder, bag)
    return _run_pipelines([pipeline], False, workers, ray_address, progress)[0]
