"""Calibration of the measurement covariance: fit the softmax temperature and the heading variance on
validation frames so that the normalised estimation error squared (NEES) of the measurements averages
the number of dimensions (2 for the position, 1 for the heading, 3 together).

Table of contents:
1. ``measurement_nees``: one frame's NEES split into its position and heading parts.
2. ``fit_calibration``: the heading sigma is the RMS heading error of the inlier frames (so its NEES
   averages 1); the temperature is the one, on a log grid refined by bisection, whose inlier frames'
   position NEES averages 2 (a larger temperature flattens the softmax and widens the covariance).
3. ``save_calibration`` / ``load_calibration``: ``calibration.json`` beside the checkpoint it belongs to.

NEES is averaged over the frames the rules accept as inliers: the rejected ones get no factor (or a
robust one), and a mean over gross failures would be one number for the outliers, not a calibration.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from fusion.measurement import MeasurementRules, PoseMeasurement, measurement_from_registration
from localizer.registration import Registration
from sequences.files import atomic_write_text
from sequences.geometry import wrap_angle_rad

CALIBRATION_NAME = "calibration.json"
TARGET_POSITION_NEES = 2.0


@dataclass(frozen=True)
class Calibration:
    temperature: float
    yaw_sigma_rad: float
    frames: int  # validation frames fitted on
    inliers: int  # of them accepted by the rules after calibration
    nees_before: float  # mean 3-DoF NEES of the inliers under the uncalibrated rules
    nees_after: float
    nees_median_after: float
    source: str = ""  # what it was fitted on

    def rules(self, base: MeasurementRules = MeasurementRules()) -> MeasurementRules:
        return replace(base, temperature=self.temperature, yaw_sigma_rad=self.yaw_sigma_rad)


def measurement_nees(m: PoseMeasurement, truth_xyyaw: np.ndarray) -> tuple[float, float]:
    """(position NEES, heading NEES) of one measurement against the true pose (x, y, yaw)."""
    e = np.array([m.x_m - truth_xyyaw[0], m.y_m - truth_xyyaw[1]])
    pos = float(e @ np.linalg.solve(m.cov[:2, :2], e))
    dyaw = float(wrap_angle_rad(m.yaw_rad - truth_xyyaw[2]))
    return pos, dyaw * dyaw / float(m.cov[2, 2])


def _inlier_nees(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: inlier flag, position NEES, heading error (rad) under ``rules``."""
    flags, pos, yaw_err = [], [], []
    for reg, truth in zip(registrations, truths):
        m = measurement_from_registration(reg, 0.0, rules)
        p, _ = measurement_nees(m, truth)
        flags.append(m.inlier)
        pos.append(p)
        yaw_err.append(float(wrap_angle_rad(m.yaw_rad - truth[2])))
    return np.array(flags, bool), np.array(pos), np.array(yaw_err)


def mean_nees(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> tuple[float, float, int]:
    """(mean, median) 3-DoF NEES over the inlier frames under ``rules``, and how many inliers there were."""
    flags, pos, yaw_err = _inlier_nees(registrations, truths, rules)
    if not flags.any():
        return math.nan, math.nan, 0
    total = pos[flags] + yaw_err[flags] ** 2 / rules.yaw_sigma_rad**2
    return float(total.mean()), float(np.median(total)), int(flags.sum())


def fit_calibration(
    registrations: list[Registration], truths: np.ndarray, base: MeasurementRules = MeasurementRules(),
    temperature_range: tuple[float, float] = (1e-3, 1.0), source: str = "",
) -> Calibration:
    """Fit temperature and heading sigma on registered validation frames with their true poses (N, 3)."""
    truths = np.asarray(truths, float)
    if len(registrations) != len(truths) or not registrations:
        raise ValueError(f"calibration needs one true pose per registration; got {len(registrations)} and {len(truths)}")
    before, _, _ = mean_nees(registrations, truths, base)

    def position_nees(log_t: float) -> float:
        flags, pos, _ = _inlier_nees(registrations, truths, replace(base, temperature=math.exp(log_t)))
        return float(pos[flags].mean()) if flags.any() else 0.0

    lo, hi = (math.log(t) for t in temperature_range)
    grid = np.linspace(lo, hi, 13)
    values = [position_nees(g) for g in grid]
    # NEES falls as the temperature rises; take the bracket around the target and bisect in it.
    above = [i for i, v in enumerate(values) if v >= TARGET_POSITION_NEES]
    if not above:
        log_t = lo
    elif above[-1] == len(grid) - 1:
        log_t = hi
    else:
        a, b = grid[above[-1]], grid[above[-1] + 1]
        for _ in range(12):
            mid = 0.5 * (a + b)
            a, b = (mid, b) if position_nees(mid) >= TARGET_POSITION_NEES else (a, mid)
        log_t = 0.5 * (a + b)
    rules = replace(base, temperature=math.exp(log_t))
    flags, _, yaw_err = _inlier_nees(registrations, truths, rules)
    chosen = yaw_err[flags] if flags.any() else yaw_err
    yaw_sigma = max(float(np.sqrt(np.mean(chosen**2))), math.radians(0.05))
    rules = replace(rules, yaw_sigma_rad=yaw_sigma)
    after, median_after, inliers = mean_nees(registrations, truths, rules)
    return Calibration(rules.temperature, yaw_sigma, len(registrations), inliers, before, after, median_after, source)


def _run_folder(run: Path) -> Path:
    """A run folder, or the folder of a checkpoint file."""
    run = Path(run)
    return run.parent if run.is_file() else run


def save_calibration(run: Path, calibration: Calibration) -> Path:
    """Write ``calibration.json`` into a run folder (or beside a checkpoint file)."""
    return atomic_write_text(_run_folder(run) / CALIBRATION_NAME, json.dumps(asdict(calibration), indent=2) + "\n")


def load_calibration(run: Path) -> Calibration:
    """The calibration stored with a checkpoint; a clear error where there is none."""
    path = _run_folder(run) / CALIBRATION_NAME
    if not path.is_file():
        raise FileNotFoundError(
            f"{run}: the checkpoint has no {CALIBRATION_NAME}; fit one with `g2s calibrate --checkpoint {run} --data VALIDATION_TOWN`"
        )
    try:
        data = json.loads(path.read_text())
        return Calibration(**data)
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{path}: not a calibration file ({e})") from None


def calibrate_checkpoint(
    checkpoint: Path, data: list[Path], every: int = 1, prior: str = "uniform", prior_seed: int = 0,
    max_frames: int | None = None, base: MeasurementRules = MeasurementRules(), progress=None,
) -> Calibration:
    """Register validation frames of ``data`` (towns not trained on) and fit the calibration of ``checkpoint``."""
    from localizer.evaluate import frames_with_tiles
    from localizer.registration import Localizer

    localizer = Localizer.from_checkpoint(Path(checkpoint))
    regs, truths = [], []
    for _, frame, tile in frames_with_tiles(data, localizer.config.geometry, every, prior, prior_seed, max_frames,
                                            progress, label="calibrate"):
        regs.append(localizer.register(frame, tile))
        truths.append(frame.ground_truth.as_array())
    if not regs:
        raise ValueError(f"no frame of {[str(d) for d in data]} has ground truth and a tile inside its map")
    source = f"{', '.join(str(d) for d in data)}; every {every}; prior {prior} (seed {prior_seed})"
    return fit_calibration(regs, np.stack(truths), base, source=source)
