"""``g2s fuse``: odometry + measurements files -> refined trajectory, covariances, and the comparison table.

Table of contents of :func:`fuse_files`: read odometry -> read measurements -> fuse in the factor graph
-> write ``fused.tum``, ``fused.kitti``, ``covariances.npy`` -> with ground truth, the comparison rows
(``odometry`` anchored at the first measurement, ``gps_odometry`` with priors from the realistic GPS model,
``per_frame`` measurements alone, ``fused``) into ``metrics.json``.
"""

from __future__ import annotations

import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fusion.geo_export import write_geo_outputs
from fusion.graph import (
    FusionResult,
    GraphConfig,
    correlation_figures,
    fuse_incremental,
    fuse_joint,
    fuse_sequences,
    gps_odometry_poses,
    map_offset_figures,
)
from fusion.measurement_io import FACTOR_COVARIANCES, factor_covariance, read_measurements
from fusion.metrics import comparison_rows
from fusion.odometry import compose_relative, read_odometry_file, relative_poses
from fusion.viz.plots import write_consistency_plot
from sequences.errors import DataError
from sequences.files import atomic_write_bytes, atomic_write_text
from sequences.geometry import wrap_angle_rad
from sequences.local_frame import LocalFrame, local_frame_beside, write_local_frame
from sequences.priors import GpsNoiseModel, gps_prior
from sequences.trajectory_io import planar_to_kitti_camera_poses, planar_to_poses, write_kitti_trajectory, write_tum_trajectory

ROWS = ("odometry", "gps_odometry", "per_frame", "fused")


@dataclass(frozen=True)
class FuseOutputs:
    out: Path
    metrics: dict[str, dict[str, float]] | None


def _gps_row(relative: np.ndarray, gt: np.ndarray, times_s: np.ndarray, config: GraphConfig, seed: int) -> np.ndarray:
    """For logs without GPS: priors drawn from the realistic GPS model around the ground truth."""
    return gps_odometry_poses(relative, gps_prior(gt, times_s, GpsNoiseModel(), np.random.default_rng(seed)), config)


TIME_TOLERANCE_S = 0.05  # a measurement's t and its odometry pose's timestamp may differ by this much
REJECT_CHI2_3DOF = 11.34  # 99 % quantile of chi-square with 3 degrees of freedom


def _rejections(records: list, poses: np.ndarray, covariances: np.ndarray) -> dict[str, float]:
    """How many measurements the fused trajectory disagrees with (Mahalanobis distance under the measurement's
    and the fused pose's covariance above the 99 % chi-square bound), and, where the file says which were
    simulated outliers, how many outliers were rejected and how many inliers were lost."""
    rejected, outliers, caught, lost = 0, 0, 0, 0
    for r in records:
        e = r.pose - poses[r.frame]
        e[2] = wrap_angle_rad(e[2])
        d2 = float(e @ np.linalg.solve(r.cov + covariances[r.frame], e))
        is_rejected = d2 > REJECT_CHI2_3DOF
        rejected += is_rejected
        if r.quality.get("simulated_outlier") is True:
            outliers += 1
            caught += is_rejected
        elif is_rejected:
            lost += 1
    out = {"measurements": float(len(records)), "measurements_rejected": float(rejected)}
    if outliers:
        out.update({"outliers": float(outliers), "outliers_rejected": float(caught), "inliers_lost": float(lost)})
    return out


@dataclass(frozen=True)
class SequenceFiles:
    """One sequence's inputs to ``g2s fuse``."""

    odometry: Path
    measurements: Path
    ground_truth: Path | None = None
    times: Path | None = None


@dataclass(frozen=True)
class _Sequence:
    files: SequenceFiles
    relative: np.ndarray
    records: list
    accepted: dict
    times_s: np.ndarray
    gt: np.ndarray | None
    local_frame: LocalFrame | None  # the frame the measurements (and so the fused poses) are in, where known


ORIGIN_TOLERANCE_DEG = 1e-9  # two local frames whose origins differ by more are different frames


def _local_frame(files: SequenceFiles, origin: tuple[float, float] | None) -> LocalFrame | None:
    """The sequence's local frame: the measurements' origin line, which the trajectories' ``local_frame.json``
    (where they have one) must agree with; a DataError naming both files where they do not."""
    frame = LocalFrame(*origin) if origin is not None else None
    for path in (files.odometry, files.ground_truth):
        beside = local_frame_beside(path) if path is not None else None
        if beside is None:
            continue
        if frame is None:
            frame = beside
        elif (
            max(abs(beside.origin_lat_deg - frame.origin_lat_deg), abs(beside.origin_lon_deg - frame.origin_lon_deg)) > ORIGIN_TOLERANCE_DEG
        ):
            raise DataError(
                files.measurements,
                f"measurements in the local frame at lat {frame.origin_lat_deg:.9f}, lon "
                f"{frame.origin_lon_deg:.9f}, but {path} is in the one at lat "
                f"{beside.origin_lat_deg:.9f}, lon {beside.origin_lon_deg:.9f}: "
                "both must be in the same local frame",
            )
    return frame


def _read_sequence(files: SequenceFiles, factor_cov: str = "core") -> _Sequence:
    """Read and check one sequence before anything is solved or written."""
    odo = read_odometry_file(files.odometry, timestamps=files.times)
    records, origin = read_measurements(files.measurements)
    if not records:
        raise DataError(files.measurements, "no measurements (expected one JSON object per line with frame, t, x, y, yaw, cov)")
    local_frame = _local_frame(files, origin)
    n = len(odo.poses)
    bad = [r.frame for r in records if not 0 <= r.frame < n]
    if bad:
        raise DataError(files.measurements, f"frames {bad[:5]} are not in the odometry's {n} poses ({files.odometry})")
    times = odo.timestamps_s if odo.timestamps_s is not None else 0.1 * np.arange(n, dtype=float)
    off = [(r.frame, r.t_s, times[r.frame]) for r in records if abs(r.t_s - times[r.frame]) > TIME_TOLERANCE_S]
    if off:
        f, t, t_odo = off[0]
        raise DataError(
            files.measurements,
            f"{len(off)} measurements disagree with the odometry's timestamps by more than "
            f"{TIME_TOLERANCE_S} s (first: frame {f} at t = {t:.3f} s, odometry pose {f} at "
            f"{t_odo:.3f} s); frames are matched by index, so both files must describe the same poses",
        )
    accepted = {r.frame: (r.pose, factor_covariance(r.cov, r.cov_core, factor_cov)) for r in records if r.quality.get("inlier", True)}
    gt = None
    if files.ground_truth is not None:
        gt = read_odometry_file(files.ground_truth).poses
        if len(gt) != n:
            raise DataError(files.ground_truth, f"{len(gt)} ground-truth poses for {n} odometry poses in {files.odometry}")
    return _Sequence(files, relative_poses(odo.poses), records, accepted, times, gt, local_frame)


def _config_doc(files: SequenceFiles, config: GraphConfig, seed: int, solver: str) -> dict:
    """What a fusion ran on and with (inputs, graph config, solver, the gps_odometry row's seed), as JSON has it."""
    from fusion import __version__

    inputs = {k: (None if v is None else str(Path(v).resolve())) for k, v in asdict(files).items()}
    doc = {"g2s_version": __version__, "inputs": inputs, "graph": asdict(config), "solver": solver, "seed": seed}
    return json.loads(json.dumps(doc))


def _check_output_folder(out: Path, doc: dict) -> None:
    """``out`` is new, or holds this same fusion (its ``config.json``): another run's results are never overwritten."""
    from fusion.pipeline.registration_cache import describe_differences, differing_keys

    path = Path(out) / "config.json"
    if not path.is_file():
        return
    try:
        stored = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(path, f"unreadable ({e}); pick another --out or remove the file") from None
    keys = [k for k in differing_keys(stored, doc) if k != "g2s_version"]
    if keys:
        raise DataError(out, "holds the results of another run (" + describe_differences(stored, doc, keys) + "); pick another --out")


def _write_config(out: Path, seq: _Sequence, config: GraphConfig, seed: int, solver: str) -> None:
    atomic_write_text(out / "config.json", json.dumps(_config_doc(seq.files, config, seed, solver), indent=2) + "\n")


def _write_sequence(seq: _Sequence, result: FusionResult, out: Path, config: GraphConfig, seed: int, solver: str = "lm") -> FuseOutputs:
    _write_config(out, seq, config, seed, solver)
    write_tum_trajectory(out / "fused.tum", planar_to_poses(result.poses), seq.times_s)
    write_kitti_trajectory(out / "fused.kitti", planar_to_kitti_camera_poses(result.poses))
    buffer = io.BytesIO()
    np.save(buffer, result.covariances)
    atomic_write_bytes(out / "covariances.npy", buffer.getvalue())
    if seq.local_frame is not None:
        write_local_frame(out / "local_frame.json", seq.local_frame)
        write_geo_outputs(out, seq.times_s, result.poses, result.covariances, seq.local_frame)
    if seq.gt is None:
        return FuseOutputs(out, None)
    n, relative = len(seq.gt), seq.relative
    first = min(seq.accepted)
    anchored = compose_relative(seq.accepted[first][0], relative[first:])
    odometry_only = np.vstack([np.full((first, 3), np.nan), anchored]) if first else anchored
    per_frame = np.full((n, 3), np.nan)
    for r in seq.records:
        per_frame[r.frame] = r.pose
    estimates = {
        "odometry": odometry_only,
        "gps_odometry": _gps_row(relative, seq.gt, seq.times_s, config, seed),
        "per_frame": per_frame,
        "fused": result.poses,
    }
    rows = comparison_rows(estimates, seq.gt, result.covariances)
    rows["fused"].update(_rejections(seq.records, result.poses, result.covariances))
    rows["fused"].update(correlation_figures(result))
    rows["fused"].update(map_offset_figures(result))
    atomic_write_text(out / "metrics.json", json.dumps(rows, indent=2) + "\n")
    write_consistency_plot(out / "consistency.png", result.poses, result.covariances, seq.gt)
    return FuseOutputs(out, rows)


JOINT_NAME = "joint.json"


def write_joint_summary(path: Path, inputs: dict[str, str], results: list[FusionResult]) -> Path:
    """``joint.json``: what was fused together and the map offset the drives estimated (the georeference error,
    stated minus true, east and north metres, and its covariance); None where no drive kept enough registrations."""
    offset = next((r.map_offset for r in results if r.map_offset is not None), None)
    doc = {
        "inputs": inputs,
        "map_offset_m": None if offset is None else [float(v) for v in offset.offset_m],
        "map_offset_covariance_m2": None if offset is None else np.asarray(offset.covariance_m2).tolist(),
        "drives_in_graph": int(sum(r.map_offset is not None for r in results)),
    }
    atomic_write_text(Path(path), json.dumps(doc, indent=2) + "\n")
    return Path(path)


def fuse_files(
    odometry: Path,
    measurements: Path,
    out: Path,
    ground_truth: Path | None = None,
    config: GraphConfig = GraphConfig(),
    seed: int = 0,
    times: Path | None = None,
    solver: str = "lm",
) -> FuseOutputs:
    """Write the fused trajectory into ``out``; with ``ground_truth``, also the comparison rows.

    ``times``: one timestamp per odometry pose (KITTI odometry keeps them in a separate file); without it
    the poses are taken as 0.1 s apart (10 Hz) for the GPS model of the ``gps_odometry`` row.
    """
    return fuse_sequence_files([SequenceFiles(odometry, measurements, ground_truth, times)], [Path(out)], config, seed, solver)[0]


def fuse_sequence_files(
    sequences: list[SequenceFiles],
    outs: list[Path],
    config: GraphConfig = GraphConfig(),
    seed: int = 0,
    solver: str = "lm",
    joint: bool = False,
    joint_out: Path | None = None,
) -> list[FuseOutputs]:
    """Several sequences in one call: all are read and checked first, then solved (batch: in one graph;
    iSAM2: one after another), then each is written into its own folder of ``outs``. ``joint``: the sequences
    were registered against one map and share its offset state (``fusion.graph.fuse_joint``); the estimate is
    written to ``joint_out`` (``joint.json``)."""
    if solver not in ("lm", "isam2"):
        raise ValueError(f"unknown solver {solver!r}; expected lm or isam2")
    if solver == "isam2" and config.robust_kernel == "gnc":
        raise ValueError("--solver isam2 takes --robust cauchy, huber or none (GNC is a batch method)")
    if config.factor_covariance not in FACTOR_COVARIANCES:
        raise ValueError(f"factor_covariance must be one of {FACTOR_COVARIANCES}, got {config.factor_covariance!r}")
    if len(outs) != len(sequences):
        raise ValueError(f"{len(sequences)} sequences for {len(outs)} output folders")
    read = [_read_sequence(f, config.factor_covariance) for f in sequences]
    for files, out in zip(sequences, outs):
        _check_output_folder(Path(out), _config_doc(files, config, seed, solver))
    if joint and solver != "lm":
        raise ValueError("--joint solves the sequences in one batch graph; it takes --solver lm")
    if joint:
        results = fuse_joint([(r.relative, r.accepted) for r in read], config)
        if joint_out is not None:
            write_joint_summary(joint_out, {Path(o).name: str(f.measurements) for f, o in zip(sequences, outs)}, results)
    elif solver == "lm":
        results = fuse_sequences([(r.relative, r.accepted) for r in read], config)
    else:
        results = [fuse_incremental(r.relative, r.accepted, config) for r in read]
    return [_write_sequence(r, res, Path(o), config, seed, solver) for r, res, o in zip(read, results, outs)]
