"""``g2s refine``: a drive log and a satellite map in, a refined trajectory out.

Table of contents of :func:`refine` (each step a function below):
1. ``open_inputs``: the log (priors from its noisy GPS/compass, ``oxts_noisy/``, or the GPS model), the map
   (a GeoTIFF or a cross-view tile folder), the checkpoint and its calibration; the output folder's config.
2. ``register_frames``: each keyframe's prior and its satellite features (per tile, or computed once per map
   block, ``localizer.area_features``) -> ``Localizer.register`` -> its calibrated measurement; every
   registration is cached in ``DIR/registrations/`` as it is made, so a second run (or one after an
   interruption) registers nothing twice.
3. ``measurement_records``: the calibrated pose measurements as ``measurements.jsonl``.
4. ``odometry_for``: KISS-ICP on the lidar, OXTS dead reckoning, or a trajectory file.
5. ``fuse``: the GTSAM factor graph (``fusion.graph``): odometry, the accepted registrations, and (``use_gps``)
   the log's GPS/compass priors, all but the odometry under the robust kernel.
6. ``write_outputs``: ``fused.tum``, ``fused.kitti``, ``covariances.npy``, ``frames.csv``, ``similarity_maps.npz``,
   and with ground truth ``metrics.json`` and the comparison table; plots (``trajectories.png``, ``errors.png``).
7. Optionally a rerun recording (``fusion.viz``).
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

import numpy as np

from fusion.calibration import Calibration, load_calibration, measurement_nees
from fusion.fuse import GPS_SIGMA_M, GPS_YAW_SIGMA_DEG, comparison_rows, format_table, gps_odometry_poses
from fusion.graph import FusionResult, GraphConfig, fuse
from fusion.measurement import MeasurementRules, PoseMeasurement, measurement_from_registration
from fusion.measurement_io import FACTOR_COVARIANCES, MeasurementRecord, write_measurements
from fusion.odometry import Odometry, OdometryNoise, compose_relative, kiss_icp_odometry, oxts_dead_reckoning, read_odometry_file, relative_poses
from fusion.plots import write_error_curves, write_trajectory_plot
from localizer.checkpoint import CHECKPOINT_NAME, default_checkpoint
from localizer.config import HEADINGS_FROM_TILE_PIXELS
from localizer.correlation import CorrelationGrid
from localizer.registration import Localizer, Registration, RegistrationViews
from sequences.errors import DataError
from sequences.files import atomic_write, atomic_write_bytes, atomic_write_text
from sequences.geometry import PlanarPose
from sequences.kitti_raw import NOISY_OXTS, KittiRawLog, KittiRawOptions
from sequences.satellite_map import GeoTiffMap, SatelliteMap, TileGrid
from sequences.trajectory_io import planar_to_kitti_camera_poses, planar_to_poses, write_kitti_trajectory, write_tum_trajectory

log = logging.getLogger(__name__)
Progress = Callable[[str, int, int], None]
REGISTRATIONS_DIR = "registrations"
CONFIG_NAME = "config.json"
#: Default ground band KISS-ICP drops on logs whose roads are flat (see ``fusion.odometry.kiss_icp_poses``).
KISS_ICP_GROUND_BAND_M = 0.2
GPS_COVARIANCE = np.diag([GPS_SIGMA_M**2, GPS_SIGMA_M**2, math.radians(GPS_YAW_SIGMA_DEG) ** 2])


# The default floor of the heading measurements' sigma, per heading source (RefineConfig.min_heading_sigma_deg).
HEADING_FLOOR_DEG = {"regressor": 5.0, "structure": 5.0, "edges": 2.0}


@dataclass(frozen=True)
class RefineConfig:
    """Everything that decides a refinement's result; written to ``DIR/config.json`` and checked on a rerun."""

    odometry: str = "kiss-icp"  # kiss-icp | oxts | a trajectory file (KITTI camera convention or .tum)
    keyframe_every: int = 1  # register every k-th frame; odometry carries the rest
    robust_kernel: str = "gnc"  # gnc (batch; measured best on validation drives), cauchy, huber or none
    kiss_icp_ground_band_m: float | None = KISS_ICP_GROUND_BAND_M
    odometry_noise: OdometryNoise = field(default_factory=OdometryNoise)
    prior: str = "auto"  # auto: oxts_noisy/ where the log has it, else the GPS model; file; gps
    prior_seed: int = 0
    max_frames: int | None = None  # refine only the first N frames (quick looks)
    # The log's GPS/compass priors as (robust) factors too. Off by default: GPS errors wander (a correlated
    # bias), so one independent factor per frame overweights them; on the synthetic towns they pulled the
    # fused lateral error from 71.5 % within 1 m (without) to 30 % (with).
    use_gps: bool = False
    # Heading measurements with the rotation stage's heading are the prior's compass heading corrected by the
    # regressor, so they carry the compass's slowly wandering bias, which a per-frame calibration cannot see:
    # their sigma is at least this.
    # Chosen on validation towns 204, 206 and 207 with the shipped weights and calibration (fused lateral /
    # longitudinal / yaw within 1, town 204 | 206; 207 is 100 / 100 / 100 % at all of them): 3 deg 65.0 / 68.0 /
    # 44.7 | 47.0 / 58.0 / 0.0 %, 4 deg 65.3 / 68.3 / 58.0 | 48.5 / 61.5 / 9.0 %, 5 deg 66.0 / 68.3 / 64.7 |
    # 49.5 / 55.0 / 31.5 %, 7 deg 66.7 / 68.3 / 69.7 | 50.5 / 56.0 / 37.0 %, 10 deg: town 206 breaks (ATE 18 m, the
    # headings left to the positions alone). 7 deg scored a little higher, 5 keeps a margin from the breakdown.
    # With the edge-orientation heading (localizer.structure_heading, the shipped weights' in the sixth session)
    # the same towns read 68.3 / 57.3 / 100 | 52.5 / 61.0 / 61.5 | 100 / 100 / 100 % at 5 deg, 70.7 / 56.0 / 97.7 |
    # 65.0 / 65.0 / 100 | 98.0 / 100 / 7.0 % at 2 deg and 70.0 / 57.0 / 100 | 54.0 / 64.0 / 76.5 | 100 / 100 / 82.0 %
    # at 3 deg (its heading is biased on some stretches: -1.7 deg along town 207): 5 deg kept.
    # With the heading aligned in place (localizer.edge_alignment, the shipped weights' since the seventh session;
    # calibrated sigma 0.48 deg) the same towns, 204 | 206 | 207 (fused lateral / longitudinal within 1 m, yaw
    # within 1 deg, ATE): 5 deg 70.0 / 66.3 / 100, 1.27 m | 67.0 / 81.5 / 53.0, 1.19 m | 100 / 100 / 100, 0.33 m;
    # 2 deg 70.0 / 65.3 / 100, 1.26 | 82.0 / 82.0 / 100, 1.04 | 100 / 100 / 100, 0.42; 1 deg 70.0 / 63.3 / 100, 1.24
    # | 88.5 / 83.0 / 100, 0.89 | 100 / 100 / 100, 0.32; 0.5 deg: town 206 breaks (ATE 18 m). 2 deg taken, four
    # times the breakdown's. None: the floor of the heading the registrations take (HEADING_FLOOR_DEG).
    min_heading_sigma_deg: float | None = None
    # per-frame: every keyframe's tile through the extractors, as the paper does per pair (and as the shipped
    # weights were trained). per-area: the satellite features of a GeoTIFF map computed once per block of the
    # map and shared by the frames whose tiles overlap it (each tile centre snapped to the feature lattice,
    # <= half a cell): 54-56 % of the per-pair cost (benchmarks/registration.py), but the shipped weights
    # learnt their satellite features on single tiles with zero padding, and features with the real context
    # around them register worse (an earlier shipped model, not re-measured with the tenth session's; town 203,
    # 500 frames, per-frame -> per-area: single-frame lateral within
    # 1 / 3 m 55.4 / 90.4 -> 39.4 / 75.6 %, fused lateral / longitudinal within 1 m 100 / 99.4 -> 80.6 / 83.2 %).
    # Tile-folder maps (cross-view tiles, one per frame) are always per-frame.
    satellite_features: str = "per-frame"
    # The measurement factors' covariance (fusion.graph.GraphConfig): core (a right registration's scatter; GNC
    # rules out the wrong ones) or calibrated (the tail-widened single Gaussian whose NEES averages 3). Chosen on
    # validation towns 204 / 206 / 207 (fused lateral / longitudinal within 1 m; shipped weights and calibration):
    # core 66.0 / 68.3 | 49.5 / 55.0 | 100 / 100 %, calibrated 86.0 / 100 | 24.5 / 3.0 | 100 / 0.0 % (town 207's
    # longitudinal error 1-3 m on every frame: the right registrations' tight longitudinal information is spread
    # out with the wrong ones'). The calibrated covariance is what measurements.jsonl's `cov` holds.
    factor_covariance: str = "core"
    # The registrations' heading: None (the checkpoint's LocalizerConfig.heading), "regressor" (the paper's
    # rotation stage), "structure" (edge orientations, localizer.structure_heading) or "edges" (those aligned in
    # place, localizer.edge_alignment).
    heading: str | None = None

    def graph(self) -> GraphConfig:
        return GraphConfig(robust_kernel=self.robust_kernel, odometry_noise=self.odometry_noise,
                           factor_covariance=self.factor_covariance)


@dataclass(frozen=True)
class RefineInputs:
    log: KittiRawLog
    satellite: SatelliteMap
    localizer: Localizer
    calibration: Calibration
    checkpoint: Path
    frames: int  # how many frames of the log are refined
    keyframes: list[int]  # the frames to register: every k-th whose tile lies inside the map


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


# 1. Inputs ---------------------------------------------------------------------------------------------

def open_map(path: Path, log_: KittiRawLog) -> SatelliteMap:
    """A GeoTIFF orthophoto, or a cross-view tile folder (``satmap/`` root) for this log."""
    path = Path(path)
    if path.is_file():
        return GeoTiffMap(path, log_.local_frame)
    if path.is_dir():
        from sequences.cross_view import tile_map_for_log

        return tile_map_for_log(path, log_)
    raise DataError(path, "map not found: expected a GeoTIFF file or a cross-view satmap/ folder")


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _identity(log_dir: Path, map_path: Path, checkpoint: Path, config: RefineConfig) -> dict:
    ckpt_file = checkpoint / CHECKPOINT_NAME if checkpoint.is_dir() else checkpoint
    return {"log": str(Path(log_dir).resolve()), "map": str(Path(map_path).resolve()),
            "checkpoint": str(checkpoint.resolve()), "checkpoint_sha256": _file_digest(ckpt_file), "config": asdict(config)}


def prepare_output(out: Path, identity: dict) -> None:
    """Create ``out`` with its config, or check that the config already there is this one (nothing is overwritten)."""
    out = Path(out)
    path = out / CONFIG_NAME
    if path.is_file():
        stored = json.loads(path.read_text())
        different = sorted(k for k in set(stored) | set(identity) if stored.get(k) != identity.get(k))
        if different:
            raise ValueError(f"{out}: holds results of a different refinement ({', '.join(different)} differ); "
                             "pick another --out or remove it")
        return
    if out.exists() and any(p.name not in (REGISTRATIONS_DIR, ODOMETRY_CACHE) for p in out.iterdir()):
        raise ValueError(f"{out}: exists and is not a g2s refine output folder; pick another --out")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(identity, indent=2) + "\n")


def open_inputs(log_dir: Path, map_path: Path, checkpoint: Path | None, config: RefineConfig) -> RefineInputs:
    checkpoint = default_checkpoint(checkpoint)
    localizer = Localizer.from_checkpoint(checkpoint, heading=config.heading)
    calibration = load_calibration(checkpoint)
    g = localizer.config.geometry
    prior = config.prior
    if prior == "auto":
        prior = "file" if (Path(log_dir) / NOISY_OXTS).is_dir() else "gps"
    log_ = KittiRawLog(Path(log_dir), KittiRawOptions(image_size_wh=tuple(g.ground_size_wh), prior=prior, prior_seed=config.prior_seed))
    if config.odometry == "kiss-icp" and not log_.has_lidar:
        raise DataError(log_.drive_dir, "--odometry kiss-icp needs velodyne_points/, which this log lacks; "
                                        "use --odometry oxts or a trajectory file")
    satellite = open_map(map_path, log_)
    n = len(log_) if config.max_frames is None else min(len(log_), config.max_frames)
    priors = log_.prior_poses()
    if priors is None:
        raise DataError(log_.drive_dir, "no prior poses (GPS/compass) to refine")
    keyframes = list(range(0, n, config.keyframe_every))
    inside = [i for i in keyframes if satellite.covers(TileGrid(tuple(priors[i, :2]), (g.satellite_px,) * 2, g.satellite_mpp))]
    if not inside:
        raise DataError(Path(map_path), f"does not cover the drive: no keyframe's {g.satellite_px}-px tile at "
                                        f"{g.satellite_mpp} m/px lies inside it ({log_.drive_dir.name}, {len(keyframes)} keyframes)")
    if len(inside) < len(keyframes):
        log.warning("%d of %d keyframes have tiles reaching outside %s: they get no registration (odometry carries them)",
                    len(keyframes) - len(inside), len(keyframes), Path(map_path).name)
    return RefineInputs(log_, satellite, localizer, calibration, checkpoint, n, inside)


# 2. Registrations, cached --------------------------------------------------------------------------------

def _cache_path(out: Path, frame: int) -> Path:
    return Path(out) / REGISTRATIONS_DIR / f"frame_{frame:06d}.npz"


def save_registration(path: Path, reg: Registration) -> None:
    g = reg.grid
    arrays = {
        "frame": np.array(reg.frame_index), "similarity": reg.similarity,
        "grid": np.array([g.size_hw[0], g.size_hw[1], g.crop_row, g.crop_col, g.metres_per_cell], dtype=np.float64),
        "tile_centre_en": np.array(reg.tile_centre_en), "prior": reg.prior.as_array(), "yaw": np.array(reg.yaw_rad),
        "regressor_pose": np.full(3, np.nan) if reg.regressor_pose is None else reg.regressor_pose.as_array(),
        "pose": reg.pose.as_array(),
    }
    if reg.views is not None:
        arrays.update(confidence=reg.views.confidence.astype(np.float16), overhead=reg.views.overhead.astype(np.float16),
                      overhead_mask=reg.views.overhead_mask)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_views(path: Path) -> RegistrationViews | None:
    """The inspection images of a cached registration (None where it was stored without them)."""
    with np.load(path) as z:
        if "confidence" not in z:
            return None
        return RegistrationViews(z["confidence"].astype(np.float32), z["overhead"].astype(np.float32), z["overhead_mask"])


def load_registration(path: Path, views: bool = True) -> Registration:
    """A cached registration; ``views=False`` leaves its inspection images on disk (:func:`load_views`)."""
    with np.load(path) as z:
        h, w, r, c, mpc = z["grid"]
        return Registration(
            frame_index=int(z["frame"]), similarity=z["similarity"], grid=CorrelationGrid((int(h), int(w)), int(r), int(c), float(mpc)),
            tile_centre_en=(float(z["tile_centre_en"][0]), float(z["tile_centre_en"][1])),
            prior=PlanarPose.from_array(z["prior"]), yaw_rad=float(z["yaw"]),
            regressor_pose=None if np.isnan(z["regressor_pose"]).any() else PlanarPose.from_array(z["regressor_pose"]),
            pose=PlanarPose.from_array(z["pose"]),
            views=load_views(path) if views else None,
        )


SATELLITE_FEATURES = ("per-area", "per-frame")


def _per_area(inputs: RefineInputs, config: RefineConfig) -> bool:
    return config.satellite_features == "per-area" and isinstance(inputs.satellite, GeoTiffMap)


@dataclass(frozen=True)
class SimilarityMaps:
    """Every keyframe's similarity map in one array (allocated once: held per frame, small arrays would
    fragment the heap of a long log), with each map's metric grid."""

    frames: np.ndarray  # (K,) frame index of each map
    maps: np.ndarray  # (K, h, w) float32 NCC
    tile_centre_en: np.ndarray  # (K, 2) local east/north of each map's tile centre
    grid: CorrelationGrid  # cell -> offset from the tile centre (the same for every map)


@dataclass(frozen=True)
class RegisteredFrames:
    """What the pipeline keeps of a log's registrations (the registrations themselves stay in the cache)."""

    maps: SimilarityMaps
    measurements: list[PoseMeasurement]
    computed: int  # registrations computed in this run (the rest came from the cache)


def registrations(inputs: RefineInputs, out: Path, keyframes: list[int], progress: Progress | None = None,
                  per_area: bool = False) -> Iterator[tuple[Registration, bool]]:
    """Each keyframe's registration, from the cache where it is there, else registered and cached at once;
    -> (registration without its inspection images, whether it was computed now).

    ``per_area``: satellite features computed once per map block (``localizer.area_features``) instead of per tile.
    The inspection images stay in the cache files (:func:`load_views`).
    """
    g = inputs.localizer.config.geometry
    area = inputs.localizer.area_features(inputs.satellite) if per_area else None
    for done, i in enumerate(keyframes, start=1):
        path = _cache_path(out, i)
        reg = None
        if path.is_file():
            try:
                reg = load_registration(path, views=False)
            except (OSError, ValueError, KeyError) as e:  # a damaged cache entry is registered again
                log.warning("%s: unreadable cached registration (%s); registering again", path, e)
        computed = reg is None
        if computed:
            frame = inputs.log[i]
            p = frame.prior
            if area is None:
                tile = inputs.satellite.cut_tile((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp)
                reg = inputs.localizer.register(frame, tile, keep_views=True, detail_tile=inputs.localizer.detail_tile(inputs.satellite, tile))
            else:
                features = area.tile((p.x_m, p.y_m), rotation=inputs.localizer.config.heading == "regressor")
                tile = None  # the no-learning headings read the tile's pixels: cut at the features' lattice point
                if inputs.localizer.config.heading in HEADINGS_FROM_TILE_PIXELS:
                    tile = inputs.satellite.cut_tile(features.centre_en, g.satellite_px, g.satellite_mpp)
                reg = inputs.localizer.register(frame, tile, keep_views=True, features=features,
                                                detail_tile=None if tile is None else inputs.localizer.detail_tile(inputs.satellite, tile))
            save_registration(path, reg)
            reg = replace(reg, views=None)
        yield reg, computed
        if progress is not None:
            progress("register", done, len(keyframes))


def register_frames(inputs: RefineInputs, out: Path, keyframes: list[int], rules: MeasurementRules, times_s: np.ndarray,
                    progress: Progress | None = None, per_area: bool = False) -> RegisteredFrames:
    """Register (or read from the cache) every keyframe and turn each into its measurement as it comes:
    memory stays flat with the log's length but for one similarity map and one measurement per keyframe."""
    geometry = inputs.localizer.config.geometry
    grid = inputs.localizer.translation.grid
    k = len(keyframes)
    maps = np.empty((k,) + grid.size_hw, np.float32)
    centres = np.empty((k, 2))
    measurements, computed = [], 0
    for j, (reg, now) in enumerate(registrations(inputs, out, keyframes, progress, per_area)):
        if reg.similarity.shape != maps.shape[1:]:
            raise ValueError(f"{_cache_path(out, reg.frame_index)}: a {reg.similarity.shape} similarity map; this model's "
                             f"{geometry.satellite_px}-px tiles give {maps.shape[1:]} (a cache of another checkpoint?)")
        maps[j], centres[j] = reg.similarity, reg.tile_centre_en
        measurements.append(measurement_from_registration(reg, float(times_s[reg.frame_index]), rules))
        computed += now
    return RegisteredFrames(SimilarityMaps(np.asarray(keyframes), maps, centres, grid), measurements, computed)


# 3. Measurements ----------------------------------------------------------------------------------------

def measurement_records(measurements: list[PoseMeasurement]) -> list[MeasurementRecord]:
    return [MeasurementRecord(m.frame, m.t_s, np.array([m.x_m, m.y_m, m.yaw_rad]), m.cov,
                              {"peak_ratio": m.peak_ratio, "entropy": m.entropy, "mode_mass": m.mode_mass, "inlier": m.inlier},
                              m.core_cov)
            for m in measurements]


# 4. Odometry --------------------------------------------------------------------------------------------

def odometry_for(inputs: RefineInputs, config: RefineConfig) -> Odometry:
    """The configured odometry over the refined frames (N poses)."""
    log_, n = inputs.log, inputs.frames
    if config.odometry == "kiss-icp":
        odo = kiss_icp_odometry(log_, ground_band_m=config.kiss_icp_ground_band_m, frames=n)
    elif config.odometry == "oxts":
        odo = oxts_dead_reckoning(log_)
    else:
        odo = read_odometry_file(Path(config.odometry))
    if len(odo.poses) < n:
        raise DataError(Path(config.odometry) if config.odometry not in ("kiss-icp", "oxts") else log_.drive_dir,
                        f"odometry has {len(odo.poses)} poses for the log's {n} frames")
    return Odometry(odo.poses[:n], None if odo.timestamps_s is None else odo.timestamps_s[:n])


ODOMETRY_CACHE = "odometry.tum"


def cached_odometry(out: Path, inputs: RefineInputs, config: RefineConfig, progress: Progress | None = None) -> Odometry:
    """The odometry, from ``DIR/odometry.tum`` when an earlier run of this config wrote it (KISS-ICP is slow)."""
    path = Path(out) / ODOMETRY_CACHE
    if path.is_file():
        cached = read_odometry_file(path)
        if len(cached.poses) == inputs.frames:
            return cached
    if progress is not None:
        progress("odometry", 0, 1)
    odo = odometry_for(inputs, config)
    times = odo.timestamps_s if odo.timestamps_s is not None else inputs.log.timestamps_s[: inputs.frames]
    write_tum_trajectory(path, planar_to_poses(odo.poses), times)
    if progress is not None:
        progress("odometry", 1, 1)
    return read_odometry_file(path)  # as a later run will read it, so runs agree to the last digit


# 6. Outputs ---------------------------------------------------------------------------------------------

FRAME_COLUMNS = (
    "frame", "t", "prior_x", "prior_y", "prior_yaw", "per_frame_x", "per_frame_y", "per_frame_yaw",
    "fused_x", "fused_y", "fused_yaw", "fused_cov_xx", "fused_cov_xy", "fused_cov_yy", "fused_cov_yawyaw",
    "meas_cov_xx", "meas_cov_xy", "meas_cov_yy", "meas_cov_yawyaw", "peak_ratio", "entropy", "mode_mass", "inlier",
    "gt_x", "gt_y", "gt_yaw",
)


def write_frames_csv(path: Path, times_s: np.ndarray, priors: np.ndarray, fused: FusionResult,
                     measurements: dict[int, PoseMeasurement], gt: np.ndarray | None) -> Path:
    """One row per frame: prior, per-frame estimate (keyframes), fused pose, covariances, quality, inlier flag."""
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(FRAME_COLUMNS)
    nan4 = ["", "", "", ""]
    for i in range(len(fused.poses)):
        m = measurements.get(i)
        c = fused.covariances[i]
        row = [i, f"{times_s[i]:.6f}", *(f"{v:.4f}" for v in priors[i]),
               *((f"{m.x_m:.4f}", f"{m.y_m:.4f}", f"{m.yaw_rad:.6f}") if m else ("", "", "")),
               *(f"{v:.4f}" for v in fused.poses[i]), *(f"{v:.6g}" for v in (c[0, 0], c[0, 1], c[1, 1], c[2, 2])),
               *((f"{v:.6g}" for v in (m.cov[0, 0], m.cov[0, 1], m.cov[1, 1], m.cov[2, 2])) if m else nan4),
               *((f"{m.peak_ratio:.4g}", f"{m.entropy:.4f}", f"{m.mode_mass:.4f}", int(m.inlier)) if m else nan4),
               *((f"{v:.4f}" for v in gt[i]) if gt is not None else ("", "", ""))]
        writer.writerow(row)
    return atomic_write_text(path, buffer.getvalue())


def write_similarity_maps(path: Path, maps: SimilarityMaps) -> Path:
    """All similarity maps of the log in one ``.npz``: ``maps`` (K, h, w), ``frames``, and each map's metric grid
    (``tile_centre_en`` (K, 2), ``crop_rc`` (2,), ``metres_per_cell``): cell (r, c) is the body at
    tile centre + ((c - crop_c) * m, -(r - crop_r) * m)."""
    g = maps.grid

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # straight to the file: no second copy of the maps in memory
            np.savez_compressed(f, maps=maps.maps, frames=maps.frames, tile_centre_en=maps.tile_centre_en,
                                crop_rc=np.array([g.crop_row, g.crop_col]), metres_per_cell=np.array(g.metres_per_cell))

    return atomic_write(path, write)


def write_trajectories(out: Path, poses: np.ndarray, times_s: np.ndarray) -> None:
    write_tum_trajectory(out / "fused.tum", planar_to_poses(poses), times_s)
    write_kitti_trajectory(out / "fused.kitti", planar_to_kitti_camera_poses(poses))


def write_covariances(path: Path, covariances: np.ndarray) -> Path:
    buffer = io.BytesIO()
    np.save(buffer, covariances)
    return atomic_write_bytes(path, buffer.getvalue())


# The pipeline -------------------------------------------------------------------------------------------

def refine(
    log_dir: Path, map_path: Path, out: Path, checkpoint: Path | None = None, config: RefineConfig = RefineConfig(),
    progress: Progress | None = None, recorder=None,
) -> RefineResult:
    """Refine one drive log against a satellite map; see the module's table of contents.

    ``recorder``: a ``fusion.viz`` recorder (rerun) or None.
    """
    if config.keyframe_every < 1:
        raise ValueError(f"keyframe_every must be >= 1, got {config.keyframe_every}")
    if config.satellite_features not in SATELLITE_FEATURES:
        raise ValueError(f"satellite_features must be one of {SATELLITE_FEATURES}, got {config.satellite_features!r}")
    if config.factor_covariance not in FACTOR_COVARIANCES:
        raise ValueError(f"factor_covariance must be one of {FACTOR_COVARIANCES}, got {config.factor_covariance!r}")
    out = Path(out)
    inputs = open_inputs(log_dir, map_path, checkpoint, config)
    prepare_output(out, _identity(log_dir, map_path, inputs.checkpoint, config))
    n, log_ = inputs.frames, inputs.log
    times = log_.timestamps_s[:n]
    rules = inputs.calibration.rules(MeasurementRules())
    floor_deg = config.min_heading_sigma_deg
    if floor_deg is None:
        floor_deg = HEADING_FLOOR_DEG[inputs.localizer.config.heading]
    rules = replace(rules, yaw_sigma_rad=max(rules.yaw_sigma_rad, math.radians(floor_deg)))
    registered = register_frames(inputs, out, inputs.keyframes, rules, times, progress, per_area=_per_area(inputs, config))
    measurements, computed = registered.measurements, registered.computed
    write_measurements(out / "measurements.jsonl", measurement_records(measurements),
                       (log_.local_frame.origin_lat_deg, log_.local_frame.origin_lon_deg))
    write_similarity_maps(out / "similarity_maps.npz", registered.maps)
    odo = cached_odometry(out, inputs, config, progress)
    relative = relative_poses(odo.poses)
    which = config.factor_covariance
    accepted = {m.frame: (np.array([m.x_m, m.y_m, m.yaw_rad]), m.factor_cov(which)) for m in measurements if m.inlier}
    if not accepted:
        log.warning("no registration passed the inlier rule; the trajectory is anchored by all of them (robust kernel)")
        accepted = {m.frame: (np.array([m.x_m, m.y_m, m.yaw_rad]), m.factor_cov(which)) for m in measurements}
    priors = log_.prior_poses()[:n]
    gps = [(i, priors[i], GPS_COVARIANCE) for i in range(n)] if config.use_gps else None
    fused = fuse(relative, accepted, config.graph(), extra=gps)
    gt = None if log_.ground_truth_poses() is None else log_.ground_truth_poses()[:n]
    write_trajectories(out, fused.poses, times)
    write_covariances(out / "covariances.npy", fused.covariances)
    by_frame = {m.frame: m for m in measurements}
    write_frames_csv(out / "frames.csv", times, priors, fused, by_frame, gt)
    metrics = None
    per_frame = np.full((n, 3), np.nan)
    for m in measurements:
        per_frame[m.frame] = (m.x_m, m.y_m, m.yaw_rad)
    gps_only = gps_odometry_poses(relative, priors, config.graph())
    estimates = {"odometry": _anchored(priors[0], relative), "gps_odometry": gps_only, "per_frame": per_frame, "fused": fused.poses}
    if gt is not None:
        metrics = comparison_rows(estimates, gt, fused.covariances)
        metrics["fused"].update({"measurements": float(len(measurements)), "measurements_inlier": float(len(accepted)),
                                 "keyframes_outside_map": float(len(range(0, n, config.keyframe_every)) - len(inputs.keyframes)),
                                 **_measurement_nees(measurements, gt)})
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
        atomic_write_text(out / "table.txt", format_table(metrics) + "\n")
        write_error_curves(out / "errors.png", estimates, gt)
    write_trajectory_plot(out / "trajectories.png", inputs.satellite, {"ground_truth": gt, "gps_prior": priors,
                          "per_frame": per_frame, "fused": fused.poses})
    recording = None
    if recorder is not None:
        keyframes = set(inputs.keyframes)
        recording = recorder.log_refinement(log_, inputs.satellite, inputs.localizer.config.geometry,
                                            lambda i: load_registration(_cache_path(out, i)) if i in keyframes else None,
                                            measurements, estimates, fused.covariances, gt, progress)
    return RefineResult(out, fused.poses, fused.covariances, measurements, metrics, computed, recording)


def _measurement_nees(measurements: list[PoseMeasurement], gt: np.ndarray) -> dict[str, float]:
    """Mean and median 3-DoF NEES of the inlier measurements' calibrated covariances against the ground truth."""
    nees = [measurement_nees(m, gt[m.frame])[2] for m in measurements if m.inlier]
    if not nees:
        return {}
    return {"measurement_nees_mean": float(np.mean(nees)), "measurement_nees_median": float(np.median(nees))}


def _anchored(start: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Odometry alone, started at the first prior."""
    return compose_relative(np.asarray(start, float), relative)
