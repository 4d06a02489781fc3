"""Calibration of the measurement covariance: fit the softmax temperature and the heading variance on
validation frames so that the normalised estimation error squared (NEES) of the measurements averages
the number of dimensions (2 for the position, 1 for the heading, 3 together).

Table of contents:
1. ``measurement_nees``: one frame's NEES, its position and heading parts and the joint one.
2. ``fit_calibration``: robustly, on the core of the distribution, because many registrations that pass the
   inlier rule are still gross failures (the peak on the wrong stretch of road, position NEES in the thousands; the factor graph's robust kernel is what handles those, and it can
   only if the covariance of the right ones stays tight). The core is the frames whose position NEES lies
   within the chi-square 99.9 % bound. The temperature is the one, on a log grid refined by bisection, whose
   core median position NEES is the median of a chi-square with 2 DoF (a larger temperature flattens the
   softmax and widens the covariance); where no temperature reaches it (the dominant mode is narrower than the
   errors, and a temperature only reweights the mode's cells), the position covariance is scaled by the factor
   that does (``covariance_scale``). The heading sigma is median |heading error| / 0.6745 over the inliers
   (the median of a chi-square with 1 DoF is then matched). The heading lever (how far the peak moves across
   the road per radian of heading, ``fusion.measurement.with_heading_coupling``) is the median of the right
   registrations' own, each measured by re-projecting at +-2 deg (``fit_heading_lever``), and the maps' world
   offset the median error of the right registrations with the heading's share removed (``fit_map_offset``);
   both are fitted before the temperature, which then calibrates what they leave. Last, the heavy tail
   (``fit_heading_frame_tails``): per bin of the peak ratio, the variance added along and across the heading
   that makes the mean NEES of each axis 1, so the calibrated covariance covers the registrations on another
   stretch of road too (the core covariance, without it, stays what a right registration scatters by, and is
   what the factor graph's robust factor takes by default). Reported: the mean and median 3-DoF NEES before
   and after, and the mean after without the gross failures (NEES above the chi-square 99.9 % bound, counted).
   The errors are a mixture (right registrations and ones on another stretch of road), so with the tail the
   mean NEES is 3 while the median stays below a Gaussian's 2.37.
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
from localizer.metrics import heading_frame_errors
from localizer.registration import Registration
from sequences.files import atomic_write_text
from sequences.geometry import wrap_angle_rad

CALIBRATION_NAME = "calibration.json"
CHI2_MEDIAN = {1: 0.4549, 2: 1.3863, 3: 2.3660}  # medians of chi-square with 1, 2, 3 DoF
GROSS_NEES_3DOF = 16.27  # 99.9 % quantile of chi-square with 3 DoF
GROSS_NEES_2DOF = 13.82  # and with 2 DoF
HEADING_STEP_DEG = 2.0  # the heading lever is measured by re-projecting the ground features at +-this
TAIL_BINS = 4  # peak-ratio bins of the heading-frame tail variances (how it was chosen: docs/results.md)


@dataclass(frozen=True)
class Calibration:
    temperature: float
    yaw_sigma_rad: float
    mode_delta_ncc: float  # the dominant mode's depth the fit was made with (see fusion.measurement)
    frames: int  # validation frames fitted on
    inliers: int  # of them accepted by the rules after calibration
    nees_before: float  # mean 3-DoF NEES of the inliers under the uncalibrated rules
    nees_after: float  # the same under the calibrated rules
    nees_median_before: float
    nees_median_after: float
    nees_after_without_gross: float  # mean after, without the inliers whose NEES exceeds the 99.9 % bound
    gross_after: int  # how many those are
    source: str = ""  # what it was fitted on
    covariance_scale: float = 1.0  # the position covariance's factor (1: the temperature alone calibrates it)
    heading_lever_m: float = 0.0  # lateral peak shift per radian of heading (0: position and heading independent)
    map_offset_en_m: tuple[float, float] = (0.0, 0.0)  # the maps' world offset at the true heading, subtracted
    # Variance added along and across the heading per bin of the peak ratio (fusion.measurement.MeasurementRules):
    # the heavy tail of the errors (mostly along the road) that the mode's covariance does not cover.
    tail_peak_ratio_edges: tuple[float, ...] = ()
    along_heading_var_m2: tuple[float, ...] = (0.0,)
    across_heading_var_m2: tuple[float, ...] = (0.0,)
    heading_tail_var_rad2: float = 0.0  # variance added to the heading's in the calibrated covariance

    def __post_init__(self) -> None:
        for name in ("map_offset_en_m", "tail_peak_ratio_edges", "along_heading_var_m2", "across_heading_var_m2"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))  # JSON gives lists

    def rules(self, base: MeasurementRules = MeasurementRules()) -> MeasurementRules:
        return replace(
            base,
            temperature=self.temperature,
            yaw_sigma_rad=self.yaw_sigma_rad,
            mode_delta_ncc=self.mode_delta_ncc,
            covariance_scale=self.covariance_scale,
            heading_lever_m=self.heading_lever_m,
            map_offset_en_m=self.map_offset_en_m,
            tail_peak_ratio_edges=self.tail_peak_ratio_edges,
            along_heading_var_m2=self.along_heading_var_m2,
            across_heading_var_m2=self.across_heading_var_m2,
            heading_tail_var_rad2=self.heading_tail_var_rad2,
        )


def measurement_nees(m: PoseMeasurement, truth_xyyaw: np.ndarray) -> tuple[float, float, float]:
    """(position NEES, heading NEES, joint 3-DoF NEES) of one measurement against the true pose (x, y, yaw).

    The position part uses the position's marginal covariance; the joint one the full covariance (which
    correlates position and heading through the heading lever).
    """
    e = np.array([m.x_m - truth_xyyaw[0], m.y_m - truth_xyyaw[1], float(wrap_angle_rad(m.yaw_rad - truth_xyyaw[2]))])
    pos = float(e[:2] @ np.linalg.solve(m.cov[:2, :2], e[:2]))
    joint = float(e @ np.linalg.solve(m.cov, e))
    return pos, e[2] * e[2] / float(m.cov[2, 2]), joint


def _inlier_nees(
    registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: inlier flag, position NEES, heading error (rad) and joint 3-DoF NEES under ``rules``."""
    flags, pos, yaw_err, joint = [], [], [], []
    for reg, truth in zip(registrations, truths):
        m = measurement_from_registration(reg, 0.0, rules)
        p, _, j = measurement_nees(m, truth)
        flags.append(m.inlier)
        pos.append(p)
        joint.append(j)
        yaw_err.append(float(wrap_angle_rad(m.yaw_rad - truth[2])))
    return np.array(flags, bool), np.array(pos), np.array(yaw_err), np.array(joint)


def nees_summary(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> dict[str, float]:
    """3-DoF NEES of the inlier frames under ``rules``: mean, median, mean without gross failures, their count."""
    flags, _, _, joint = _inlier_nees(registrations, truths, rules)
    if not flags.any():
        return {"mean": math.nan, "median": math.nan, "mean_without_gross": math.nan, "gross": 0, "inliers": 0}
    total = joint[flags]
    ok = total <= GROSS_NEES_3DOF
    return {
        "mean": float(total.mean()),
        "median": float(np.median(total)),
        "mean_without_gross": float(total[ok].mean()) if ok.any() else math.nan,
        "gross": int((~ok).sum()),
        "inliers": int(flags.sum()),
    }


def mean_nees(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> tuple[float, float, int]:
    """(mean, median) 3-DoF NEES over the inlier frames under ``rules``, and how many inliers there were."""
    s = nees_summary(registrations, truths, rules)
    return s["mean"], s["median"], s["inliers"]


def core_median(position_nees: np.ndarray) -> float:
    """Median position NEES of the frames within the chi-square (2 DoF) 99.9 % bound: the registrations that
    are right. Most validation frames that pass the inlier rule are, but a share are gross failures (the
    peak on the wrong stretch of road) whose NEES in the thousands would otherwise set the median."""
    core = position_nees[position_nees <= GROSS_NEES_2DOF]
    return float(np.median(core)) if core.size else math.inf


def core_scale(position_nees: np.ndarray, iterations: int = 50) -> float:
    """The covariance factor s whose scaled NEES (NEES / s) has :func:`core_median` on the chi-square median.

    A fixed point: the core is re-drawn at every step, since a larger s lets more frames into it.
    """
    s = 1.0
    for _ in range(iterations):
        m = core_median(position_nees / s)
        if not math.isfinite(m):
            s *= 10.0
            continue
        new = s * m / CHI2_MEDIAN[2]
        if abs(new - s) <= 1e-6 * s:
            break
        s = new
    return s


def fit_calibration(
    registrations: list[Registration],
    truths: np.ndarray,
    base: MeasurementRules = MeasurementRules(),
    temperature_range: tuple[float, float] = (1e-3, 10.0),
    source: str = "",
    scale_covariance: bool = False,
    tail_bins: int = TAIL_BINS,
) -> Calibration:
    """Fit temperature and heading sigma on registered validation frames with their true poses (N, 3).

    ``scale_covariance``: also fit ``covariance_scale`` where the temperature cannot reach the target. Off by
    default: it calibrates the right registrations' NEES but the wider covariances let the robust kernel accept
    more wrong ones, and the fused trajectory gets worse (docs/results.md).
    ``tail_bins``: the number of peak-ratio bins of the heading-frame tail variances (:func:`fit_heading_frame_tails`);
    0 fits none (the covariance is the mode's alone).
    """
    truths = np.asarray(truths, float)
    if len(registrations) != len(truths) or not registrations:
        raise ValueError(f"calibration needs one true pose per registration; got {len(registrations)} and {len(truths)}")
    before = nees_summary(registrations, truths, base)
    # The heading sigma and the heading lever first: neither depends on the temperature (the inlier rule's
    # quality figures have their own, fixed one), and the position covariance includes the lever's share.
    flags, _, yaw_err, _ = _inlier_nees(registrations, truths, base)
    chosen = np.abs(yaw_err[flags] if flags.any() else yaw_err)
    yaw_sigma = max(float(np.median(chosen)) / math.sqrt(CHI2_MEDIAN[1]), math.radians(0.05))
    lever = fit_heading_lever(registrations, truths, base)
    rules = replace(
        base, yaw_sigma_rad=yaw_sigma, heading_lever_m=lever, map_offset_en_m=fit_map_offset(registrations, truths, base, lever)
    )

    def position_nees(log_t: float) -> float:
        flags, pos, _, _ = _inlier_nees(registrations, truths, replace(rules, temperature=math.exp(log_t)))
        return core_median(pos[flags])

    target = CHI2_MEDIAN[2]
    lo, hi = (math.log(t) for t in temperature_range)
    grid = np.linspace(lo, hi, 17)
    values = [position_nees(g) for g in grid]
    # NEES falls as the temperature rises; take the bracket around the target and bisect in it.
    above = [i for i, v in enumerate(values) if v >= target]
    if not above:
        log_t = lo
    elif above[-1] == len(grid) - 1:
        log_t = hi
    else:
        a, b = grid[above[-1]], grid[above[-1] + 1]
        for _ in range(12):
            mid = 0.5 * (a + b)
            a, b = (mid, b) if position_nees(mid) >= target else (a, mid)
        log_t = 0.5 * (a + b)
    rules = replace(rules, temperature=math.exp(log_t))
    flags, pos, _, _ = _inlier_nees(registrations, truths, rules)
    # Where the temperature cannot reach the target (the mode is narrower than the errors), scale the
    # covariance: a position NEES scales as 1 / scale.
    if scale_covariance and flags.any():
        scale = core_scale(pos[flags])
        if abs(scale - 1.0) > 0.05:
            rules = replace(rules, covariance_scale=base.covariance_scale * scale)
    if tail_bins > 0:
        rules = fit_heading_frame_tails(registrations, truths, rules, tail_bins)
        rules = fit_heading_tail(registrations, truths, rules)
    after = nees_summary(registrations, truths, rules)
    return Calibration(
        rules.temperature,
        yaw_sigma,
        rules.mode_delta_ncc,
        len(registrations),
        after["inliers"],
        before["mean"],
        after["mean"],
        before["median"],
        after["median"],
        after["mean_without_gross"],
        after["gross"],
        source,
        rules.covariance_scale,
        rules.heading_lever_m,
        rules.map_offset_en_m,
        rules.tail_peak_ratio_edges,
        rules.along_heading_var_m2,
        rules.across_heading_var_m2,
        rules.heading_tail_var_rad2,
    )


def _added_variance(residual_m: np.ndarray, own_var_m2: np.ndarray) -> float:
    """The variance v >= 0 with mean(residual^2 / (own + v)) = 1 (0 where the own variances already cover the
    residuals): bisection, the mean falls as v grows."""

    def excess(v: float) -> float:
        return float(np.mean(residual_m**2 / (own_var_m2 + v))) - 1.0

    if residual_m.size == 0 or excess(0.0) <= 0.0:
        return 0.0
    lo, hi = 0.0, 1.0
    while excess(hi) > 0.0:
        hi *= 4.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0.0 else (lo, mid)
    return 0.5 * (lo + hi)


def fit_heading_frame_tails(
    registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules, bins: int = 4, min_per_bin: int = 20
) -> MeasurementRules:
    """``rules`` with the variances added along and across the heading fitted, one pair per bin of the peak ratio.

    The right registrations' errors are about their mode's width, but a single frame's peak lands on another
    stretch of similar road often (on the validation towns, a sizeable share of the inliers more than 15 m along
    the road), and more often the less the peak stands out. So the inliers are
    split into ``bins`` equal shares by their peak ratio (fewer bins where a bin would hold fewer than
    ``min_per_bin``), and in each the variance along the heading and the one across it are the ones that make
    the mean squared error over the variance 1 on each axis: the error is the position's given the measured
    heading (the heading lever's share removed, as the factor graph sees it once it has the heading), the own
    variance the mode's covariance (conditional on the heading) along that axis.
    """
    rules = replace(rules, tail_peak_ratio_edges=(), along_heading_var_m2=(0.0,), across_heading_var_m2=(0.0,))
    ratios, along, across, own_along, own_across = [], [], [], [], []
    for reg, truth in zip(registrations, truths):
        m = measurement_from_registration(reg, 0.0, rules)
        if not m.inlier or not math.isfinite(m.peak_ratio):
            continue
        e = np.array([m.x_m - truth[0], m.y_m - truth[1]])
        gain = m.cov[:2, 2] / m.cov[2, 2]  # the position's conditional mean moves by this per radian of heading
        e = e - gain * float(wrap_angle_rad(m.yaw_rad - truth[2]))
        own = m.cov[:2, :2] - np.outer(m.cov[:2, 2], m.cov[:2, 2]) / m.cov[2, 2]
        u_along = np.array([math.cos(m.yaw_rad), math.sin(m.yaw_rad)])
        u_across = np.array([-u_along[1], u_along[0]])
        ratios.append(m.peak_ratio)
        along.append(e @ u_along)
        across.append(e @ u_across)
        own_along.append(u_along @ own @ u_along)
        own_across.append(u_across @ own @ u_across)
    if not ratios:
        return rules
    ratios, along, across = np.array(ratios), np.array(along), np.array(across)
    own_along, own_across = np.array(own_along), np.array(own_across)
    bins = max(1, min(bins, len(ratios) // min_per_bin))
    edges = tuple(float(q) for q in np.quantile(ratios, np.arange(1, bins) / bins))
    which = np.searchsorted(np.array(edges), ratios, side="right")  # the bin MeasurementRules.tail_variance_m2 picks
    v_along = tuple(_added_variance(along[which == b], own_along[which == b]) for b in range(bins))
    v_across = tuple(_added_variance(across[which == b], own_across[which == b]) for b in range(bins))
    return replace(rules, tail_peak_ratio_edges=edges, along_heading_var_m2=v_along, across_heading_var_m2=v_across)


def fit_heading_tail(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> MeasurementRules:
    """``rules`` with the variance added to the heading's fitted: the one that makes the inliers' mean
    heading NEES 1 (0 where the heading sigma already covers the errors). The heading sigma itself is fitted
    on the median and stays what a right heading scatters by (the core covariance)."""
    rules = replace(rules, heading_tail_var_rad2=0.0)
    flags, _, yaw_err, _ = _inlier_nees(registrations, truths, rules)
    errors = yaw_err[flags]
    return replace(rules, heading_tail_var_rad2=_added_variance(errors, np.full(errors.shape, rules.yaw_sigma_rad**2)))


def fit_heading_lever(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules) -> float:
    """The median heading lever (``Registration.heading_lever_m``) of the right registrations: the inliers
    whose peak lies within 3 m across and 5 m along the true heading (one on another stretch of road moves
    with the heading in its own way). 0 where no registration measured its lever."""
    levers = [reg.heading_lever_m for reg, _, _, _ in _right_registrations(registrations, truths, rules) if reg.heading_lever_m is not None]
    return float(np.median(levers)) if levers else 0.0


def _right_registrations(
    registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules
) -> list[tuple[Registration, np.ndarray, float, float]]:
    """(registration, truth, lateral error m, longitudinal error m) of the inliers whose peak lies within 3 m
    across and 5 m along the true heading: the ones on the right stretch of road."""
    errors = heading_frame_errors(np.array([r.pose.as_array() for r in registrations]), truths)
    right = []
    for reg, truth, lateral, longitudinal in zip(registrations, truths, errors["lateral_m"], errors["longitudinal_m"]):
        if abs(lateral) <= 3.0 and abs(longitudinal) <= 5.0 and measurement_from_registration(reg, 0.0, rules).inlier:
            right.append((reg, truth, float(lateral), float(longitudinal)))
    return right


def fit_map_offset(registrations: list[Registration], truths: np.ndarray, rules: MeasurementRules, lever_m: float) -> tuple[float, float]:
    """Where the maps put the body, off the truth, in the world: the network's features lie a fraction of a cell
    off the tile's pixel grid, so its peaks sit a constant few tenths of a metre off the truth on every town, while
    raw pixels correlated the same way are unbiased (docs/results.md).

    The world (east, north) offset of the right registrations' peaks from the truth, with each one's heading
    error's share removed from its lateral part (``lever_m`` times the error): the median east and the median
    north error of the registrations within 3 m across and along the true heading. (0, 0) with fewer than 10."""
    errors = []
    for reg, truth, lateral, longitudinal in _right_registrations(registrations, truths, rules):
        if abs(longitudinal) > 3.0:
            continue
        lateral += lever_m * float(wrap_angle_rad(reg.yaw_rad - truth[2]))
        c, s = math.cos(truth[2]), math.sin(truth[2])
        errors.append((c * longitudinal - s * lateral, s * longitudinal + c * lateral))
    if len(errors) < 10:
        return 0.0, 0.0
    east, north = np.median(np.asarray(errors), axis=0)
    return float(east), float(north)


def _run_folder(run: Path) -> Path:
    """A run folder, or the folder of a checkpoint file."""
    run = Path(run)
    return run.parent if run.is_file() else run


def check_calibration_target(run: Path, force: bool = False) -> None:
    """Before a long fit: refuse a run folder that already has a calibration unless ``force`` (nothing is overwritten)."""
    path = _run_folder(run) / CALIBRATION_NAME
    if not Path(run).exists():
        raise FileNotFoundError(f"{run}: no such checkpoint or run folder")
    if path.is_file() and not force:
        raise FileExistsError(
            f"{path}: a calibration is already there; pass --force to replace it (the previous one is kept "
            f"beside it as {PREVIOUS_PREFIX}N.json)"
        )


PREVIOUS_PREFIX = "calibration.previous."


def _previous_path(folder: Path) -> Path:
    """The first free ``calibration.previous.N.json`` in ``folder``."""
    n = 1
    while (folder / f"{PREVIOUS_PREFIX}{n}.json").exists():
        n += 1
    return folder / f"{PREVIOUS_PREFIX}{n}.json"


def save_calibration(run: Path, calibration: Calibration, force: bool = False) -> tuple[Path, Path | None]:
    """Write ``calibration.json`` into a run folder (or beside a checkpoint file) -> (its path, where the previous one
    was kept or None). An existing calibration is replaced only with ``force``, and kept as ``calibration.previous.N.json``."""
    folder = _run_folder(run)
    path = folder / CALIBRATION_NAME
    previous = None
    if path.is_file():
        check_calibration_target(run, force)
        previous = _previous_path(folder)
        previous.write_bytes(path.read_bytes())
    return atomic_write_text(path, json.dumps(asdict(calibration), indent=2) + "\n"), previous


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
    checkpoint: Path,
    data: list[Path],
    every: int = 1,
    prior: str = "uniform",
    prior_seed: int = 0,
    max_frames: int | None = None,
    base: MeasurementRules = MeasurementRules(),
    progress=None,
    scale_covariance: bool = False,
    tail_bins: int = TAIL_BINS,
) -> Calibration:
    """Register validation frames of ``data`` (towns not trained on) and fit the calibration of ``checkpoint``."""
    from localizer.evaluate import frames_with_tiles
    from localizer.registration import Localizer

    localizer = Localizer.from_checkpoint(Path(checkpoint))
    regs, truths = [], []
    for item, frame, tile in frames_with_tiles(
        data, localizer.config.geometry, every, prior, prior_seed, max_frames, progress, label="calibrate"
    ):
        regs.append(
            localizer.register(
                frame, tile, heading_step_deg=HEADING_STEP_DEG, detail_tile=localizer.detail_tile(item.map_for(frame.index), tile)
            )
        )
        truths.append(frame.ground_truth.as_array())
    if not regs:
        raise ValueError(f"no frame of {[str(d) for d in data]} has ground truth and a tile inside its map")
    # The data folders by name: where they lie on the fitting machine is no part of the weights' record.
    source = (
        f"{', '.join(Path(d).name for d in data)}; every {every}; prior {prior} (seed {prior_seed}); heading {localizer.config.heading}"
    )
    return fit_calibration(regs, np.stack(truths), base, source=source, scale_covariance=scale_covariance, tail_bins=tail_bins)
