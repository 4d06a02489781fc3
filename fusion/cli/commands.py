"""The ``g2s`` commands. Each checks its arguments and files before any long work, runs one function callable
from Python, and turns a bad input into one line naming the file, frame or field (exit 2), never a traceback."""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from fusion.calibration import TAIL_BINS
from fusion.cli.options import (
    ODOMETRY_METAVAR,
    CameraHeight,
    CameraInfoTopic,
    CameraTopic,
    CorrelatedErrors,
    EvaluationPrior,
    FactorCovariance,
    GnssTopic,
    Heading,
    ImuTopic,
    LidarTopic,
    LocalizerPreset,
    MapOffsetOption,
    MapOffsetSigma,
    PoseSource,
    Preset,
    RayAddress,
    RefinePrior,
    RobustKernel,
    SatelliteFeatures,
    Solver,
    Stage,
    StampGap,
    TrainingPrior,
    Workers,
    bag_options,
    east_north_m,
    odometry_source,
)
from fusion.cli.progress import progress_reporter
from fusion.graph import GraphConfig
from fusion.pipeline.demo import DEMO_FRAMES, DEMO_SEED
from fusion.pipeline.refine import RefineConfig
from fusion.simulate import RegistrationErrorModel

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
    help="Satellite-registered trajectory refinement.",
)
log = logging.getLogger("g2s")

_REFINE, _GRAPH, _SIMULATED = RefineConfig(), GraphConfig(), RegistrationErrorModel()
ISAM2_ROBUST_KERNEL = "cauchy"  # the incremental solver's default kernel (GNC is a batch method)


def _version(value: bool) -> None:
    if value:
        from fusion import __version__

        typer.echo(f"g2s-refine {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    ctx: typer.Context,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages (and the traceback of an error).")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from localizer.allocator import tune_from_environment

    # Freed tensor memory is reused, not faulted in again (G2S_MALLOC_TUNING=0: off); training's batch
    # temporaries are larger than 32 MB, so it keeps every block.
    tune_from_environment(every_block=ctx.invoked_subcommand == "train")


def _fail(error: BaseException | str) -> None:
    typer.secho(f"error: {error}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


#: What a bad input raises below the CLI; each becomes one line and exit code 2.
_INPUT_ERRORS = (ValueError, FileNotFoundError, FileExistsError, OSError)


def _clear_errors(interrupted: Callable[..., str] | None = None):
    """Run a command so that bad input is one line (exit 2) and Ctrl-C says what was kept (exit 130)."""

    def wrap(command):
        @functools.wraps(command)
        def run(*args, **kwargs):
            try:
                return command(*args, **kwargs)
            except _INPUT_ERRORS as e:
                log.debug("traceback of the error", exc_info=True)
                _fail(e)
            except KeyboardInterrupt:
                message = interrupted(**kwargs) if interrupted is not None else "nothing half-written was left behind"
                typer.secho(f"interrupted: {message}", fg=typer.colors.YELLOW, err=True)
                raise typer.Exit(code=130) from None
            except (typer.Exit, typer.Abort, SystemExit):
                raise
            except Exception as e:  # noqa: BLE001 - a bug: one line for the user, the traceback with -v
                log.debug("traceback of the error", exc_info=True)
                typer.secho(
                    f"error: internal error ({type(e).__name__}: {e}); run with -v for the traceback and report it",
                    fg=typer.colors.RED,
                    err=True,
                )
                raise typer.Exit(code=1) from None

        return run

    return wrap


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether option ``name`` was given on the command line (not its default)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP")


@app.command()
@_clear_errors()
def info(
    log: Annotated[
        Path,
        typer.Argument(
            help="A KITTI raw drive folder (<date>/<date>_drive_XXXX_sync), a folder of drives, or a ROS bag "
            "(.bag, .mcap, or a ROS 2 bag folder)."
        ),
    ],
    trajectory: Annotated[
        Path | None, typer.Option(help="Write the log's poses in the local frame to this TUM file (with NAME.local_frame.json beside it).")
    ] = None,
    source: Annotated[PoseSource, typer.Option(help="Which poses --trajectory writes.")] = PoseSource.gt,
    camera_topic: CameraTopic = None,
    camera_info_topic: CameraInfoTopic = None,
    gnss_topic: GnssTopic = None,
    imu_topic: ImuTopic = None,
    lidar_topic: LidarTopic = None,
    camera_height_m: CameraHeight = None,
    max_stamp_gap_s: StampGap = 0.05,
) -> None:
    """What a drive log holds: frames, time span, sensors, the local frame's origin."""
    from sequences.errors import DataError
    from sequences.info import describe_log, write_log_trajectory
    from sequences.kitti_raw import find_drives
    from sequences.logs import open_log
    from sequences.ros_bag import is_ros_bag

    bag = bag_options(camera_topic, camera_info_topic, gnss_topic, imu_topic, lidar_topic, camera_height_m, max_stamp_gap_s)
    drives = [log] if is_ros_bag(log) else find_drives(log)
    if not drives:
        raise DataError(log, "no drive log found (expected a ROS bag, or <date>/<date>_drive_XXXX_sync with oxts/)")
    if trajectory is not None and len(drives) > 1:
        raise DataError(log, f"{len(drives)} drives found; give one drive folder with --trajectory")
    for drive in drives:
        drive_log = open_log(drive, bag=bag)
        typer.echo(describe_log(drive_log))
        if trajectory is not None:
            path = write_log_trajectory(drive_log, trajectory, source.value)
            typer.echo(f"wrote {source.value} trajectory ({len(drive_log)} poses) to {path}, its local frame beside it")


@app.command()
@_clear_errors(lambda **_: "the town was staged in a temporary folder and nothing was left behind")
def synth(
    out: Annotated[Path, typer.Option(help="Output folder for the town (created).")] = Path("out/town"),
    seed: Annotated[int, typer.Option(help="Town seed: layout, palette, drives and noise.")] = 0,
    frames: Annotated[int, typer.Option(min=1, help="Frames per drive (10 Hz).")] = 100,
    drives: Annotated[int, typer.Option(min=1, help="Number of drives through the town.")] = 1,
    preset: Annotated[Preset, typer.Option(help="cpu: small images and scans; kitti: 1024x256 images, full scans.")] = Preset.cpu,
    tiles: Annotated[
        bool,
        typer.Option(
            help="Write the cross-view KITTI root instead: raw_data/, satmap/ tiles (1280 px, zoom 18), splits/ (train, test1, test2)."
        ),
    ] = False,
    labels: Annotated[bool, typer.Option(help="Also write the class of every camera pixel (semantic_02/).")] = False,
    gps_max_error_m: Annotated[
        float | None,
        typer.Option(min=0.0, help="Bound the noisy GPS (oxts_noisy/) to this many metres from the truth (labels 'within d m')."),
    ] = None,
    ground_appearance: Annotated[
        bool,
        typer.Option(
            help="Let each drive's camera see the ground's materials in its own light and season, unlike the orthophoto "
            "(--no-ground-appearance: the orthophoto's albedo, generator version 1's look)."
        ),
    ] = True,
    map_offset_m: MapOffsetOption = "0,0",
    generator_version: Annotated[
        int,
        typer.Option(
            help="2: the towns the shipped weights were trained and measured on; 3: adds an off-nadir satellite of another day, "
            "a real car's camera, vehicles close ahead, street furniture, the body's pitch and roll, hills and kerbs, roads that "
            "change along their length (docs/results.md, 'Generator version 3')."
        ),
    ] = 2,
    without: Annotated[
        list[str] | None,
        typer.Option(
            help="Switch one of version 3's effects off (ablation): relief, satellite_day, real_camera, occluders, street_furniture, "
            "suspension, terrain, road_variety; repeat for more."
        ),
    ] = None,
) -> None:
    """Make a synthetic town: a GeoTIFF orthophoto and drives through it in the KITTI raw layout."""
    from sequences.synthetic.ground_appearance import GroundAppearanceConfig
    from sequences.synthetic.synth import synthesize

    summary = synthesize(
        out,
        seed=seed,
        frames=frames,
        drives=drives,
        preset=preset.value,
        cross_view_tiles=tiles,
        write_labels=labels,
        progress=progress_reporter(),
        gps_max_error_m=gps_max_error_m,
        ground_appearance=GroundAppearanceConfig() if ground_appearance else None,
        map_offset_m=east_north_m(map_offset_m),
        generator_version=generator_version,
        without=tuple(without or ()),
    )
    typer.echo(summary.describe())


def _training_interrupted(out: Path, **_: Any) -> str:
    return f"the run in {out} resumes from its last checkpoint when the same command is run again"


@app.command("train")
@_clear_errors(_training_interrupted)
def train_command(
    ctx: typer.Context,
    stage: Annotated[Stage, typer.Argument(help="rotation (self-supervised) or translation (weakly supervised).")],
    data: Annotated[
        list[Path],
        typer.Option("--data", help="A town folder written by g2s synth, or a KITTI root (raw_data/, satmap/); repeat for more."),
    ],
    out: Annotated[Path, typer.Option(help="Run folder: config, checkpoints; resumed if it holds this run.")],
    config: Annotated[Path | None, typer.Option(help="A JSON localizer config (as a run folder's config.json holds).")] = None,
    preset: Annotated[LocalizerPreset, typer.Option(help="Config preset when --config is not given.")] = LocalizerPreset.cpu,
    rotation: Annotated[Path | None, typer.Option(help="The rotation stage's run folder (translation stage only).")] = None,
    steps: Annotated[int | None, typer.Option(min=1, help="Override the number of training steps.")] = None,
    seed: Annotated[int | None, typer.Option(help="Override the training seed.")] = None,
    prior: Annotated[
        TrainingPrior | None,
        typer.Option(
            help="The training priors (tile centres, noisy labels): uniform-per-sample (+-20 m / +-10 deg drawn anew for "
            "every sample, the papers' loaders), uniform-fixed (drawn once per frame), file (the logs' oxts_noisy/); "
            "default: the config's (auto: file where the logs have oxts_noisy/, else uniform-per-sample)."
        ),
    ] = None,
    split: Annotated[
        str | None, typer.Option(help="Only the frames of a cross-view split: a file, or train|test1|test2 under the root (--data).")
    ] = None,
    splits_dir: Annotated[
        Path | None, typer.Option(help="Where --split train|test1|test2 is looked for (default: the root, root/splits).")
    ] = None,
) -> None:
    """Train one stage of the localizer on synthetic towns or KITTI (noisy priors only; no ground truth is read)."""
    import dataclasses
    import json

    from localizer.config import PRESETS, LocalizerConfig
    from localizer.train import train
    from sequences.cross_view import resolve_split

    if config is not None and _given(ctx, "preset"):
        raise ValueError("--preset and --config both name a config; give one")
    cfg = LocalizerConfig.load(config) if config is not None else PRESETS[preset.value]()
    overrides = {k: v for k, v in (("steps", steps), ("seed", seed), ("prior_source", prior and prior.value)) if v is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, **overrides))
    split_file = None
    if split is not None:
        if len(data) != 1:
            raise ValueError(f"--split names the frames of one KITTI root; {len(data)} --data folders given")
        split_file = resolve_split(split, data[0], splits_dir)
    typer.echo(json.dumps(cfg.to_dict(), indent=1))
    result = train(stage.value, data, out, cfg, rotation_run=rotation, progress=progress_reporter(), split=split_file)
    typer.echo(f"{stage.value}: {result.steps} steps, last loss {result.losses[-1]:.4f}; run in {result.run_dir}")


@app.command()
@_clear_errors()
def evaluate(
    data: Annotated[
        list[Path], typer.Option("--data", help="A town folder written by g2s synth, or KITTI raw with cross-view tiles; repeat for more.")
    ],
    out: Annotated[Path, typer.Option(dir_okay=False, help="The metrics JSON file to write (the paper's rows).")],
    checkpoint: Annotated[Path | None, typer.Option(help="A translation-stage run folder (default: the shipped weights).")] = None,
    every: Annotated[int, typer.Option(min=1, help="Register every k-th frame.")] = 1,
    max_frames: Annotated[int | None, typer.Option(min=1, help="Stop after this many frames.")] = None,
    prior: Annotated[
        EvaluationPrior, typer.Option(help="uniform: the paper's +-20 m / +-10 deg protocol; file: the log's noisy GPS.")
    ] = EvaluationPrior.uniform,
    prior_seed: Annotated[int, typer.Option(help="Seed of the uniform prior.")] = 0,
    heading: Annotated[
        Heading | None,
        typer.Option(
            help="The method's heading: regressor (the paper's rotation stage), structure "
            "(edge orientations) or edges (those aligned in place); default: the checkpoint's."
        ),
    ] = None,
    split: Annotated[
        list[str] | None,
        typer.Option(
            help="The KITTI protocol: only the frames of this split file (or train|test1|test2 under the root), with its "
            "lines' fixed offsets as the prior; repeat for the paper's Test1 and Test2 columns."
        ),
    ] = None,
    splits_dir: Annotated[
        Path | None, typer.Option(help="Where --split train|test1|test2 is looked for (default: the root, root/splits).")
    ] = None,
) -> None:
    """The paper's table (prior, raw-pixel baseline, regressor, method) on held-out frames."""
    from localizer.checkpoint import default_checkpoint
    from localizer.evaluate import evaluate as run_evaluation
    from localizer.evaluate import evaluate_splits, format_split_table, format_table, write_metrics
    from sequences.cross_view import resolve_split

    frames = dict(
        max_frames=max_frames,
        every=every,
        prior=prior.value,
        prior_seed=prior_seed,
        progress=progress_reporter(),
        heading=heading.value if heading else None,
    )
    if split:
        if len(data) != 1:
            raise ValueError(f"--split names the frames of one KITTI root; {len(data)} --data folders given")
        files = {Path(name).stem.removesuffix("_files"): resolve_split(name, data[0], splits_dir) for name in split}
        result = evaluate_splits(data[0], files, default_checkpoint(checkpoint), **frames)
        typer.echo(format_split_table(result))
        typer.echo(f"wrote {write_metrics(out, result)}")
        return
    rows = run_evaluation(data, default_checkpoint(checkpoint), **frames)
    typer.echo(format_table(rows))
    typer.echo(f"wrote {write_metrics(out, rows)}")


@app.command()
@_clear_errors()
def calibrate(
    data: Annotated[list[Path], typer.Option("--data", help="A validation town (not trained on); repeat for more.")],
    checkpoint: Annotated[Path, typer.Option(help="The translation-stage run folder to calibrate; calibration.json is written there.")],
    every: Annotated[int, typer.Option(min=1, help="Register every k-th frame.")] = 1,
    max_frames: Annotated[int | None, typer.Option(min=1, help="Stop after this many frames.")] = None,
    prior: Annotated[
        EvaluationPrior, typer.Option(help="uniform: +-20 m / +-10 deg; file: the log's noisy GPS.")
    ] = EvaluationPrior.uniform,
    prior_seed: Annotated[int, typer.Option(help="Seed of the uniform prior.")] = 0,
    scale_covariance: Annotated[
        bool,
        typer.Option(
            help="Also scale the position covariance where no temperature calibrates it (calibrates the NEES; hurts the fused accuracy)."
        ),
    ] = False,
    tail_bins: Annotated[
        int,
        typer.Option(min=0, help="Peak-ratio bins of the variances added along and across the heading (the errors' heavy tail); 0: none."),
    ] = TAIL_BINS,
    force: Annotated[bool, typer.Option(help="Replace an existing calibration.json (the previous one is kept beside it).")] = False,
) -> None:
    """Fit the measurement model on validation frames so the measurements' NEES averages 3."""
    from fusion.calibration import calibrate_checkpoint, check_calibration_target, save_calibration

    check_calibration_target(checkpoint, force)
    cal = calibrate_checkpoint(
        checkpoint,
        data,
        every,
        prior.value,
        prior_seed,
        max_frames,
        progress=progress_reporter(),
        scale_covariance=scale_covariance,
        tail_bins=tail_bins,
    )
    tails = ", ".join(f"{math.sqrt(a):.2f} / {math.sqrt(c):.2f}" for a, c in zip(cal.along_heading_var_m2, cal.across_heading_var_m2))
    edges = ", ".join(f"{e:.3g}" for e in cal.tail_peak_ratio_edges) or "none"
    typer.echo(
        f"heading lever {cal.heading_lever_m:.2f} m, map offset ({cal.map_offset_en_m[0]:.2f}, {cal.map_offset_en_m[1]:.2f}) m; "
        f"added sigma along / across the heading per peak-ratio bin (edges {edges}): {tails} m"
    )
    typer.echo(
        f"temperature {cal.temperature:.4g}, covariance scale {cal.covariance_scale:.3g}, mode depth {cal.mode_delta_ncc:g} NCC, "
        f"heading sigma {math.degrees(cal.yaw_sigma_rad):.3f} deg (+ {math.degrees(math.sqrt(cal.heading_tail_var_rad2)):.2f} deg "
        f"added in the calibrated covariance; {cal.inliers} inliers of {cal.frames} frames)"
    )
    typer.echo(
        f"3-DoF NEES of the inliers: mean {cal.nees_before:.2f} -> {cal.nees_after:.2f}, median "
        f"{cal.nees_median_before:.2f} -> {cal.nees_median_after:.2f} (a calibrated Gaussian: mean 3, median 2.37); without the {cal.gross_after} "
        f"gross failures (NEES > 16.3) the mean after is {cal.nees_after_without_gross:.2f} (calibrated: about 3)"
    )
    path, previous = save_calibration(checkpoint, cal, force=force)
    typer.echo(f"wrote {path}" + (f" (the previous calibration is now {previous})" if previous else ""))


@app.command("fuse")
@_clear_errors()
def fuse_command(
    odometry: Annotated[
        list[Path], typer.Option(help="Odometry trajectory (KITTI format in the camera convention, or .tum); repeat for several sequences.")
    ],
    measurements: Annotated[list[Path], typer.Option(help="Measurements, JSON Lines (frame, t, x, y, yaw, cov); one per --odometry.")],
    out: Annotated[
        Path,
        typer.Option(
            help="Output folder: fused.tum, fused.kitti, covariances.npy, metrics.json (one subfolder per sequence when there are several)."
        ),
    ],
    gt: Annotated[
        list[Path] | None, typer.Option(help="Ground truth (same format as --odometry), one per sequence: adds the comparison table.")
    ] = None,
    robust: Annotated[
        RobustKernel | None,
        typer.Option(
            help=f"Robust kernel on the measurement factors; default: {_GRAPH.robust_kernel} with lm, "
            f"{ISAM2_ROBUST_KERNEL} with isam2 (GNC is batch only)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the simulated GPS for the gps_odometry row.")] = 0,
    times: Annotated[
        list[Path] | None, typer.Option(help="Timestamps of the odometry poses, one per line (KITTI odometry); one per sequence.")
    ] = None,
    solver: Annotated[Solver, typer.Option(help="lm: batch Levenberg-Marquardt; isam2: incremental, one pose per update.")] = Solver.lm,
    factor_covariance: Annotated[
        FactorCovariance,
        typer.Option(
            help="core: a measurement line's cov_core where it has one (under the robust kernel), else its cov; calibrated: always cov."
        ),
    ] = FactorCovariance(_GRAPH.factor_covariance),
    correlated_errors: Annotated[
        CorrelatedErrors,
        typer.Option(
            help="Registration errors shared from frame to frame, estimated from each sequence: inflate each factor's covariance, "
            "model them with bias states, or none (independent factors; iSAM2 always)."
        ),
    ] = CorrelatedErrors(_GRAPH.correlated_errors),
    odometry_sigma_scale: Annotated[
        float, typer.Option(min=1e-6, help="Multiply the odometry noise model's standard deviations (S-PTAM on KITTI 00: 2).")
    ] = 1.0,
    map_offset_sigma_m: MapOffsetSigma = _GRAPH.map_offset_sigma_m,
    joint: Annotated[
        bool,
        typer.Option(
            help="The sequences were registered against one map: solve them in one graph sharing its offset state "
            "(written to OUT/joint.json). Without it each sequence is solved on its own."
        ),
    ] = False,
) -> None:
    """Fuse odometry with per-frame measurements in a GTSAM factor graph (several sequences in one call)."""
    from fusion.metrics import format_table
    from fusion.pipeline.fuse_files import SequenceFiles, fuse_sequence_files

    k = len(odometry)
    gt, times = gt or [], times or []
    for name, given in (("--measurements", measurements), ("--gt", gt), ("--times", times)):
        if given and len(given) != k:
            raise ValueError(f"{len(given)} {name} for {k} --odometry; give one per sequence")
    seqs = [SequenceFiles(odometry[i], measurements[i], gt[i] if gt else None, times[i] if times else None) for i in range(k)]
    names = [p.stem for p in odometry]
    if len(set(names)) < k:
        names = [f"{i:02d}_{n}" for i, n in enumerate(names)]
    outs = [out] if k == 1 else [out / n for n in names]
    kernel = robust.value if robust is not None else (ISAM2_ROBUST_KERNEL if solver == Solver.isam2 else _GRAPH.robust_kernel)
    config = GraphConfig(
        robust_kernel=kernel,
        factor_covariance=factor_covariance.value,
        correlated_errors=correlated_errors.value,
        odometry_noise=_GRAPH.odometry_noise.scaled(odometry_sigma_scale),
        map_offset_sigma_m=map_offset_sigma_m,
    )
    if joint and k < 2:
        raise ValueError("--joint fuses several sequences in one graph; give two or more --odometry/--measurements")
    results = fuse_sequence_files(seqs, outs, config, seed, solver.value, joint, out / "joint.json" if joint else None)
    for name, result in zip(names, results):
        if k > 1:
            typer.echo(f"== {name}")
        if result.metrics is not None:
            typer.echo(format_table(result.metrics))
            fused = result.metrics["fused"]
            if "outliers" in fused:
                typer.echo(
                    f"measurements rejected {int(fused['measurements_rejected'])} of {int(fused['measurements'])}: "
                    f"{int(fused['outliers_rejected'])} of {int(fused['outliers'])} outliers, {int(fused['inliers_lost'])} inliers lost"
                )
        typer.echo(
            f"wrote fused.tum, fused.kitti, covariances.npy, config.json{', metrics.json' if result.metrics else ''} "
            f"(and local_frame.json, fused_wgs84.csv, fused.geojson where the input states its local frame) to {result.out}"
        )
    if joint:
        typer.echo(f"the sequences' shared map offset: {out / 'joint.json'}")


def _recorder(rrd: Path | None, spawn: bool, serve: bool):
    from fusion.viz.rerun import NullRecorder, RerunRecorder

    if serve and rrd is not None:
        raise ValueError("--serve streams the recording live; leave out --rrd (or use --spawn with --rrd)")
    if rrd is None and not spawn and not serve:
        return NullRecorder()
    return RerunRecorder(save=rrd, spawn=spawn, serve=serve)


def _recorders(rrd: Path | None, spawn: bool, serve: bool, names: list[str]) -> list:
    """One recorder per log: with several logs, ``--rrd FILE`` writes FILE_<log name>.rrd for each."""
    if len(names) == 1:
        return [_recorder(rrd, spawn, serve)]
    if spawn or serve:
        raise ValueError("--spawn and --serve stream one log; with several logs save recordings with --rrd and open each with g2s view")
    return [_recorder(None if rrd is None else rrd.with_name(f"{rrd.stem}_{name}{rrd.suffix or '.rrd'}"), False, False) for name in names]


def _print_refine_result(result) -> None:
    if result.table is not None:
        typer.echo(result.table)
    fused = result.metrics["fused"] if result.metrics else None
    if fused is not None:
        typer.echo(
            f"({int(fused['frames'])} frames; {int(fused['measurements_inlier'])} of {int(fused['measurements'])} registrations accepted)"
        )
        if "along_resolved_share" in fused:
            typer.echo(
                f"along the road the registrations resolved {100 * fused['along_resolved_share']:.0f} % of the frames; "
                "the others follow the GPS there (along_resolved in frames.csv)"
            )
        if "map_offset_east_m" in fused:
            typer.echo(
                f"map offset (the map's georeference error, stated minus true): east {fused['map_offset_east_m']:+.2f} "
                f"+- {fused['map_offset_sd_east_m']:.2f} m, north {fused['map_offset_north_m']:+.2f} +- {fused['map_offset_sd_north_m']:.2f} m"
            )
        if "measurement_nees_mean" in fused:
            typer.echo(
                f"measurement NEES of the accepted registrations (calibrated covariance, 3 DoF): mean "
                f"{fused['measurement_nees_mean']:.2f}, median {fused['measurement_nees_median']:.2f} (a calibrated Gaussian: 3, 2.37)"
            )
    typer.echo(f"registered {result.registered_now} frames now, {len(result.measurements) - result.registered_now} from the cache")
    typer.echo(
        f"wrote fused.tum, fused.kitti, local_frame.json, fused_wgs84.csv, fused.geojson, covariances.npy, frames.csv, "
        f"measurements.jsonl, similarity_maps.npz, "
        f"trajectories.png, similarity.png, config.json{', metrics.json, table.txt, errors.png, consistency.png, nees.png' if fused else ''} "
        f"to {result.out}"
    )
    if result.recording is not None:
        typer.echo(f"rerun recording: {result.recording} (open it with: g2s view {result.recording})")


def _refine_interrupted(out: Path, log: list[Path] | None = None, **_: Any) -> str:
    from fusion.pipeline.refine import log_names
    from fusion.pipeline.registration_cache import cached_frames

    folders = [out] if not log or len(log) == 1 else [out / name for name in log_names(log)]
    where = out / "registrations" if len(folders) == 1 else out / "*" / "registrations"
    return (
        f"{sum(cached_frames(f) for f in folders)} registrations are cached in {where}; "
        "run the same command again to resume (nothing is registered twice)"
    )


#: g2s refine's options that set a RefineConfig field: (option name, field, how the option's value becomes the field's).
_REFINE_FIELDS: tuple[tuple[str, str, Callable[[Any], Any]], ...] = (
    ("odometry", "odometry", str),
    ("every", "keyframe_every", int),
    ("robust", "robust_kernel", lambda v: v.value),
    ("max_frames", "max_frames", lambda v: v),
    ("prior_seed", "prior_seed", int),
    ("prior", "prior", lambda v: v.value),
    ("gps", "use_gps", bool),
    ("satellite_features", "satellite_features", lambda v: v.value),
    ("factor_covariance", "factor_covariance", lambda v: v.value),
    ("heading", "heading", lambda v: v.value if v else None),
    ("correlated_errors", "correlated_errors", lambda v: v.value),
    ("map_offset_sigma_m", "map_offset_sigma_m", float),
)


def refine_config(ctx: typer.Context, file: Path | None, values: dict[str, Any]) -> RefineConfig:
    """The refinement's config: ``--config FILE`` (or the defaults), with the options given on the command line over it."""
    import dataclasses

    base = RefineConfig.load(file) if file is not None else RefineConfig()
    changes = {f: convert(values[o]) for o, f, convert in _REFINE_FIELDS if file is None or _given(ctx, o)}
    return dataclasses.replace(base, **changes)


def _scaling(workers: int | None, ray_address: str | None) -> dict[str, Any]:
    """``refine``'s workers and Ray address; without Ray installed, one process and a line saying how to scale."""
    from fusion.pipeline.ray_registration import NO_RAY, distributed, ray_available

    if distributed(workers, ray_address) and not ray_available():
        typer.secho(NO_RAY, fg=typer.colors.YELLOW, err=True)
        return {"workers": 1, "ray_address": None}
    return {"workers": 1 if workers is None and ray_address is None else workers, "ray_address": ray_address}


@app.command()
@_clear_errors(_refine_interrupted)
def refine(
    ctx: typer.Context,
    log: Annotated[
        list[Path],
        typer.Argument(
            help="A drive folder in the KITTI raw layout (what g2s synth writes, or a real one), or a ROS bag "
            "(.bag, .mcap, or a ROS 2 bag folder: sqlite3 or MCAP); several: each refined into OUT/<log name>/."
        ),
    ],
    map: Annotated[Path, typer.Option("--map", help="A GeoTIFF orthophoto, or a cross-view satmap/ folder.")],
    out: Annotated[Path, typer.Option(help="Output folder (resumed if it holds this refinement's registrations).")],
    joint: Annotated[
        bool,
        typer.Option(
            help="Several logs through the same map in one factor graph: they share the map's georeference error "
            "(one offset state, written to OUT/joint.json). Without it each log is refined on its own."
        ),
    ] = False,
    config: Annotated[
        Path | None,
        typer.Option(
            help="A refine config (JSON: RefineConfig fields, or a run folder's config.json, whose refine section is read); options given here override it."
        ),
    ] = None,
    odometry: Annotated[
        str,
        typer.Option(
            metavar=ODOMETRY_METAVAR,
            parser=odometry_source,
            help="kiss-icp (the log's lidar), oxts (dead reckoning), or a trajectory file.",
        ),
    ] = _REFINE.odometry,
    checkpoint: Annotated[Path | None, typer.Option(help="A calibrated translation-stage run (default: the shipped weights).")] = None,
    every: Annotated[
        int, typer.Option(min=1, help="Register every k-th frame (keyframes); odometry carries the rest.")
    ] = _REFINE.keyframe_every,
    robust: Annotated[RobustKernel, typer.Option(help="Robust kernel on the registrations (gnc: graduated non-convexity).")] = RobustKernel(
        _REFINE.robust_kernel
    ),
    max_frames: Annotated[int | None, typer.Option(min=1, help="Refine only the first N frames.")] = _REFINE.max_frames,
    prior: Annotated[
        RefinePrior, typer.Option(help="auto: oxts_noisy/ where present, else the GPS model; file; gps; uniform.")
    ] = RefinePrior(_REFINE.prior),
    prior_seed: Annotated[int, typer.Option(help="Seed of a simulated prior (--prior gps or uniform).")] = _REFINE.prior_seed,
    gps: Annotated[
        bool,
        typer.Option(
            help="The log's GPS positions in the graph as a track whose error wanders (Gauss-Markov bias); "
            "--no-gps: registrations and odometry only."
        ),
    ] = _REFINE.use_gps,
    satellite_features: Annotated[
        SatelliteFeatures,
        typer.Option(
            help="per-frame: each tile through the extractors (the paper's, per pair); "
            "per-area: once per map block, shared by the frames (faster; less accurate "
            "with the shipped weights)."
        ),
    ] = SatelliteFeatures(_REFINE.satellite_features),
    factor_covariance: Annotated[
        FactorCovariance,
        typer.Option(help="core: a right registration's covariance under the robust kernel; calibrated: the tail-widened one (NEES 3)."),
    ] = FactorCovariance(_REFINE.factor_covariance),
    heading: Annotated[
        Heading | None,
        typer.Option(
            help="The registrations' heading: regressor (the paper's rotation stage), structure "
            "(edge orientations) or edges (those aligned in place); default: the checkpoint's."
        ),
    ] = None,
    correlated_errors: Annotated[
        CorrelatedErrors,
        typer.Option(
            help="Registration errors shared from frame to frame, estimated from the drive: inflate each factor's covariance, "
            "model them with bias states, or none (independent factors)."
        ),
    ] = CorrelatedErrors(_REFINE.correlated_errors),
    map_offset_sigma_m: MapOffsetSigma = _GRAPH.map_offset_sigma_m,
    rrd: Annotated[Path | None, typer.Option(help="Save a rerun recording to this .rrd file.")] = None,
    spawn: Annotated[bool, typer.Option(help="Spawn a rerun viewer and stream to it.")] = False,
    serve: Annotated[bool, typer.Option(help="Serve the recording to rerun's web viewer.")] = False,
    camera_topic: CameraTopic = None,
    camera_info_topic: CameraInfoTopic = None,
    gnss_topic: GnssTopic = None,
    imu_topic: ImuTopic = None,
    lidar_topic: LidarTopic = None,
    camera_height_m: CameraHeight = None,
    max_stamp_gap_s: StampGap = 0.05,
    workers: Workers = 1,
    ray_address: RayAddress = None,
) -> None:
    """Refine a drive log against a satellite map: registrations, calibrated measurements, odometry, factor graph."""
    from fusion.pipeline.refine import refine as run_refine

    values = dict(
        odometry=odometry,
        every=every,
        robust=robust,
        max_frames=max_frames,
        prior=prior,
        prior_seed=prior_seed,
        gps=gps,
        satellite_features=satellite_features,
        factor_covariance=factor_covariance,
        heading=heading,
        correlated_errors=correlated_errors,
        map_offset_sigma_m=map_offset_sigma_m,
    )
    from fusion.pipeline.refine import log_names, refine_logs

    cfg = refine_config(ctx, config, values)
    bag = bag_options(camera_topic, camera_info_topic, gnss_topic, imu_topic, lidar_topic, camera_height_m, max_stamp_gap_s)
    if joint and len(log) < 2:
        raise ValueError("--joint fuses several logs in one graph; give two or more")
    names = log_names(log)
    recorders = _recorders(rrd, spawn, serve, names)
    scale = _scaling(workers if _given(ctx, "workers") else None, ray_address)
    if len(log) == 1:
        result = run_refine(log[0], map, out, checkpoint, cfg, progress=progress_reporter(), recorder=recorders[0], bag=bag, **scale)
        _print_refine_result(result)
        return
    results = refine_logs(log, map, out, checkpoint, cfg, progress_reporter(), recorders, bag, joint, **scale)
    for name, result in zip(names, results):
        typer.echo(f"== {name}")
        _print_refine_result(result)
    if joint:
        typer.echo(f"the drives' shared map offset: {out / 'joint.json'}")


@app.command()
@_clear_errors(lambda out, **_: f"the demo's registrations are cached under {out}; run it again to resume")
def demo(
    out: Annotated[Path, typer.Option(help="Where the demo writes its town, outputs and recording.")] = Path("g2s-demo"),
    frames: Annotated[int, typer.Option(min=20, help="Frames of the demo drive.")] = DEMO_FRAMES,
    seed: Annotated[int, typer.Option(help="Seed of the demo town (never trained on).")] = DEMO_SEED,
    record: Annotated[bool, typer.Option(help="Write a rerun recording (OUT/demo.rrd).")] = True,
) -> None:
    """The main job on an embedded default: a held-out synthetic town drive, the shipped weights, KISS-ICP, fusion."""
    from fusion.pipeline.demo import run_demo

    result = run_demo(out, frames=frames, seed=seed, record=record, progress=progress_reporter())
    _print_refine_result(result.refined)
    typer.echo(
        f"demo took {result.seconds:.0f} s (town {result.town_seconds:.0f} s, refinement {result.seconds - result.town_seconds:.0f} s)"
    )


@app.command()
@_clear_errors()
def view(
    ctx: typer.Context,
    recording: Annotated[Path, typer.Argument(help="A .rrd recording written by g2s refine or g2s demo.")],
    png: Annotated[Path | None, typer.Option(help="Render one frame of the recording to this PNG instead of opening a viewer.")] = None,
    frame: Annotated[int, typer.Option(min=0, help="The frame --png renders.")] = 0,
) -> None:
    """Open a rerun recording in the rerun viewer (or render one frame of it to a PNG, headless)."""
    import shutil
    import subprocess
    import sys

    from sequences.errors import DataError

    if not recording.is_file():
        raise DataError(recording, "no such recording")
    if png is None and _given(ctx, "frame"):
        raise ValueError("--frame chooses the frame --png renders; the viewer shows them all (give --png OUT.png)")
    if png is not None:
        from fusion.viz.render_recording import write_frame_png

        typer.echo(f"wrote {write_frame_png(recording, frame, png)}")
        return
    viewer = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    raise typer.Exit(subprocess.call([viewer, str(recording)]))


@app.command("simulate-registrations")
@_clear_errors()
def simulate_command(
    gt: Annotated[Path, typer.Option(help="Ground-truth trajectory (KITTI camera convention, or .tum).")],
    out: Annotated[Path, typer.Option(help="Where to write the measurements (JSON Lines).")],
    seed: Annotated[int, typer.Option(help="Seed of the simulated errors.")] = 0,
    outlier_rate: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of frames wrong by up to --outlier-max-m (0 to 1).")
    ] = _SIMULATED.outlier_rate,
    outlier_max_m: Annotated[float, typer.Option(min=0.0, help="Largest outlier error, metres.")] = _SIMULATED.outlier_max_m,
    every: Annotated[int, typer.Option(min=1, help="Simulate every k-th frame.")] = 1,
    times: Annotated[Path | None, typer.Option(help="Timestamps of the ground-truth poses, one per line (KITTI odometry).")] = None,
    lateral_sigma_m: Annotated[
        float, typer.Option(min=0.0, help="Standard deviation of the error across the road.")
    ] = _SIMULATED.lateral_sigma_m,
    longitudinal_sigma_m: Annotated[
        float, typer.Option(min=0.0, help="Standard deviation of the error along the road.")
    ] = _SIMULATED.longitudinal_sigma_m,
    yaw_sigma_deg: Annotated[float, typer.Option(min=0.0, help="Standard deviation of the heading error.")] = _SIMULATED.yaw_sigma_deg,
    lateral_correlation: Annotated[
        float, typer.Option(min=0.0, max=0.999999, help="Frame-to-frame AR(1) coefficient of the lateral error (0: independent).")
    ] = 0.0,
    longitudinal_correlation: Annotated[
        float, typer.Option(min=0.0, max=0.999999, help="Frame-to-frame AR(1) coefficient of the longitudinal error.")
    ] = 0.0,
    yaw_correlation: Annotated[
        float, typer.Option(min=0.0, max=0.999999, help="Frame-to-frame AR(1) coefficient of the heading error.")
    ] = 0.0,
) -> None:
    """Registrations simulated from ground truth (lateral 1 m, longitudinal 5 m, yaw 0.5 deg, outliers; errors
    independent frame to frame unless given correlations)."""
    from fusion.simulate import RegistrationErrorModel, write_simulated_measurements

    model = RegistrationErrorModel(
        lateral_sigma_m=lateral_sigma_m,
        longitudinal_sigma_m=longitudinal_sigma_m,
        yaw_sigma_deg=yaw_sigma_deg,
        outlier_rate=outlier_rate,
        outlier_max_m=outlier_max_m,
        lateral_correlation=lateral_correlation,
        longitudinal_correlation=longitudinal_correlation,
        yaw_correlation=yaw_correlation,
    )
    typer.echo(f"wrote {write_simulated_measurements(gt, out, model, seed, every, times)}")


if __name__ == "__main__":
    app()
