"""The ``g2s`` command: one typer app; each command is a thin wrapper over a function callable from Python."""

from __future__ import annotations

import logging
import math
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Satellite-registered trajectory refinement.")


class PoseSource(str, Enum):
    gt = "gt"
    prior = "prior"


class Preset(str, Enum):
    cpu = "cpu"
    kitti = "kitti"


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


class _ProgressBars:
    """One terminal progress bar per named step, fed by ``update(step, done, total)`` callbacks."""

    def __init__(self) -> None:
        self._bars: dict = {}

    def update(self, step: str, done: int, total: int) -> None:
        bar = self._bars.get(step)
        if bar is None:
            bar = self._bars[step] = typer.progressbar(length=total, label=step)
        bar.update(done - bar.pos)
        if done >= total:
            bar.render_finish()


def _fail(error: Exception) -> None:
    typer.secho(f"error: {error}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.command()
def info(
    log: Annotated[Path, typer.Argument(help="A KITTI raw drive folder (<date>/<date>_drive_XXXX_sync), or a folder of drives.")],
    trajectory: Annotated[Path | None, typer.Option(help="Write the log's poses in the local frame to this TUM file.")] = None,
    source: Annotated[PoseSource, typer.Option(help="Which poses --trajectory writes.")] = PoseSource.gt,
) -> None:
    """What a drive log holds: frames, time span, sensors, the local frame's origin."""
    from sequences.errors import DataError
    from sequences.info import describe_log, write_log_trajectory
    from sequences.kitti_raw import KittiRawLog, find_drives

    try:
        drives = find_drives(log)
        if not drives:
            raise DataError(log, "no KITTI raw drive found (expected <date>/<date>_drive_XXXX_sync with oxts/)")
        if trajectory is not None and len(drives) > 1:
            raise DataError(log, f"{len(drives)} drives found; give one drive folder with --trajectory")
        for drive in drives:
            drive_log = KittiRawLog(drive)
            typer.echo(describe_log(drive_log))
            if trajectory is not None:
                path = write_log_trajectory(drive_log, trajectory, source.value)
                typer.echo(f"wrote {source.value} trajectory ({len(drive_log)} poses) to {path}")
    except DataError as e:
        _fail(e)


@app.command()
def synth(
    out: Annotated[Path, typer.Option(help="Output folder for the town (created).")] = Path("out/town"),
    seed: Annotated[int, typer.Option(help="Town seed: layout, palette, drives and noise.")] = 0,
    frames: Annotated[int, typer.Option(min=1, help="Frames per drive (10 Hz).")] = 100,
    drives: Annotated[int, typer.Option(min=1, help="Number of drives through the town.")] = 1,
    preset: Annotated[Preset, typer.Option(help="cpu: small images and scans; kitti: 256x1024 images, full scans.")] = Preset.cpu,
    tiles: Annotated[bool, typer.Option(help="Also write cross-view KITTI per-frame tiles and split files.")] = False,
    labels: Annotated[bool, typer.Option(help="Also write the class of every camera pixel (semantic_02/).")] = False,
) -> None:
    """Make a synthetic town: a GeoTIFF orthophoto and drives through it in the KITTI raw layout."""
    from sequences.errors import DataError
    from sequences.synthetic.synth import synthesize

    try:
        summary = synthesize(
            out, seed=seed, frames=frames, drives=drives, preset=preset.value, cross_view_tiles=tiles,
            write_labels=labels, progress=_ProgressBars().update,
        )
    except (DataError, FileExistsError) as e:
        _fail(e)
    typer.echo(summary.describe())


class Stage(str, Enum):
    rotation = "rotation"
    translation = "translation"


class LocalizerPreset(str, Enum):
    cpu = "cpu"
    paper = "paper"


@app.command("train")
def train_command(
    stage: Annotated[Stage, typer.Argument(help="rotation (self-supervised) or translation (weakly supervised).")],
    data: Annotated[list[Path], typer.Option("--data", help="A town folder written by g2s synth; repeat for more.")],
    out: Annotated[Path, typer.Option(help="Run folder: config, checkpoints; resumed if it holds this run.")],
    config: Annotated[Path | None, typer.Option(help="A JSON localizer config (as a run folder's config.json holds).")] = None,
    preset: Annotated[LocalizerPreset, typer.Option(help="Config preset when --config is not given.")] = LocalizerPreset.cpu,
    rotation: Annotated[Path | None, typer.Option(help="The rotation stage's run folder (translation stage only).")] = None,
    steps: Annotated[int | None, typer.Option(help="Override the number of training steps.")] = None,
    seed: Annotated[int | None, typer.Option(help="Override the training seed.")] = None,
) -> None:
    """Train one stage of the localizer on synthetic towns (noisy priors only; no ground truth is read)."""
    import dataclasses
    import json

    from localizer.config import PRESETS, LocalizerConfig
    from localizer.train import train

    cfg = PRESETS[preset.value]()
    if config is not None:
        raw = json.loads(config.read_text())
        cfg = LocalizerConfig.from_dict(raw.get("config", raw))
    overrides = {k: v for k, v in (("steps", steps), ("seed", seed)) if v is not None}
    if overrides:
        cfg = dataclasses.replace(cfg, training=dataclasses.replace(cfg.training, **overrides))
    typer.echo(json.dumps(cfg.to_dict(), indent=1))
    try:
        result = train(stage.value, data, out, cfg, rotation_run=rotation, progress=_ProgressBars().update)
    except (ValueError, FileNotFoundError) as e:
        _fail(e)
    typer.echo(f"{stage.value}: {result.steps} steps, last loss {result.losses[-1]:.4f}; run in {result.run_dir}")


@app.command()
def evaluate(
    data: Annotated[list[Path], typer.Option("--data", help="A town folder written by g2s synth; repeat for more.")],
    out: Annotated[Path, typer.Option(help="Where to write metrics.json.")],
    checkpoint: Annotated[Path | None, typer.Option(help="A translation-stage run folder (default: the shipped weights).")] = None,
    every: Annotated[int, typer.Option(min=1, help="Register every k-th frame.")] = 1,
    max_frames: Annotated[int | None, typer.Option(help="Stop after this many frames.")] = None,
    prior: Annotated[str, typer.Option(help="uniform: the paper's +-20 m / +-10 deg protocol; file: the log's noisy GPS.")] = "uniform",
    prior_seed: Annotated[int, typer.Option(help="Seed of the uniform prior.")] = 0,
) -> None:
    """The paper's table (prior, raw-pixel baseline, regressor, method) on held-out frames."""
    from localizer.evaluate import evaluate as run_evaluation
    from localizer.evaluate import format_table, write_metrics

    from localizer.checkpoint import default_checkpoint

    try:
        rows = run_evaluation(
            data, default_checkpoint(checkpoint), max_frames=max_frames, every=every, prior=prior, prior_seed=prior_seed,
            progress=_ProgressBars().update,
        )
    except (ValueError, FileNotFoundError) as e:
        _fail(e)
    typer.echo(format_table(rows))
    typer.echo(f"wrote {write_metrics(out, rows)}")


@app.command()
def calibrate(
    data: Annotated[list[Path], typer.Option("--data", help="A validation town (not trained on); repeat for more.")],
    checkpoint: Annotated[Path, typer.Option(help="The translation-stage run folder to calibrate; calibration.json is written there.")],
    every: Annotated[int, typer.Option(min=1, help="Register every k-th frame.")] = 1,
    max_frames: Annotated[int | None, typer.Option(help="Stop after this many frames.")] = None,
    prior: Annotated[str, typer.Option(help="uniform: +-20 m / +-10 deg; file: the log's noisy GPS.")] = "uniform",
    prior_seed: Annotated[int, typer.Option(help="Seed of the uniform prior.")] = 0,
) -> None:
    """Fit the measurement temperature and heading variance so the measurements' NEES averages 3."""
    from fusion.calibration import calibrate_checkpoint, save_calibration

    try:
        cal = calibrate_checkpoint(checkpoint, data, every, prior, prior_seed, max_frames, progress=_ProgressBars().update)
    except (ValueError, FileNotFoundError) as e:
        _fail(e)
    typer.echo(f"temperature {cal.temperature:.4g}, heading sigma {math.degrees(cal.yaw_sigma_rad):.3f} deg "
               f"({cal.inliers} inliers of {cal.frames} frames)")
    typer.echo(f"mean NEES of the inliers: before {cal.nees_before:.2f}, after {cal.nees_after:.2f} "
               f"(median {cal.nees_median_after:.2f}; 3 is calibrated)")
    typer.echo(f"wrote {save_calibration(checkpoint, cal)}")


@app.command("fuse")
def fuse_command(
    odometry: Annotated[Path, typer.Option(help="Odometry trajectory (KITTI format in the camera convention, or .tum).")],
    measurements: Annotated[Path, typer.Option(help="Measurements, JSON Lines (frame, t, x, y, yaw, cov).")],
    out: Annotated[Path, typer.Option(help="Output folder: fused.tum, fused.kitti, covariances.npy, metrics.json.")],
    gt: Annotated[Path | None, typer.Option(help="Ground truth (same format as --odometry): adds the comparison table.")] = None,
    robust: Annotated[str, typer.Option(help="Robust kernel on the measurement factors: cauchy, huber, none, or gnc (graduated non-convexity, lm only).")] = "cauchy",
    seed: Annotated[int, typer.Option(help="Seed of the simulated GPS for the gps_odometry row.")] = 0,
    times: Annotated[Path | None, typer.Option(help="Timestamps of the odometry poses, one per line (KITTI odometry).")] = None,
    solver: Annotated[str, typer.Option(help="lm: batch Levenberg-Marquardt; isam2: incremental, one pose per update.")] = "lm",
) -> None:
    """Fuse odometry with per-frame measurements in a GTSAM factor graph."""
    from fusion.fuse import fuse_files, format_table
    from fusion.graph import GraphConfig
    from sequences.errors import DataError

    try:
        result = fuse_files(odometry, measurements, out, gt, GraphConfig(robust_kernel=robust), seed, times, solver)
    except (DataError, ValueError) as e:
        _fail(e)
    if result.metrics is not None:
        typer.echo(format_table(result.metrics))
        fused = result.metrics["fused"]
        if "outliers" in fused:
            typer.echo(f"measurements rejected {int(fused['measurements_rejected'])} of {int(fused['measurements'])}: "
                       f"{int(fused['outliers_rejected'])} of {int(fused['outliers'])} outliers, {int(fused['inliers_lost'])} inliers lost")
    typer.echo(f"wrote fused.tum, fused.kitti, covariances.npy{', metrics.json' if result.metrics else ''} to {result.out}")


@app.command("simulate-registrations")
def simulate_command(
    gt: Annotated[Path, typer.Option(help="Ground-truth trajectory (KITTI camera convention, or .tum).")],
    out: Annotated[Path, typer.Option(help="Where to write the measurements (JSON Lines).")],
    seed: Annotated[int, typer.Option()] = 0,
    outlier_rate: Annotated[float, typer.Option(help="Share of frames wrong by up to --outlier-max-m.")] = 0.10,
    outlier_max_m: Annotated[float, typer.Option()] = 20.0,
    every: Annotated[int, typer.Option(min=1, help="Simulate every k-th frame.")] = 1,
) -> None:
    """Registrations simulated from ground truth (lateral 1 m, longitudinal 5 m, yaw 0.5 deg, outliers)."""
    from fusion.simulate import RegistrationErrorModel, write_simulated_measurements

    model = RegistrationErrorModel(outlier_rate=outlier_rate, outlier_max_m=outlier_max_m)
    typer.echo(f"wrote {write_simulated_measurements(gt, out, model, seed, every)}")


if __name__ == "__main__":
    app()
