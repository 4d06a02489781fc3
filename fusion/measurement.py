"""From a registration's similarity map to a pose measurement with a covariance and quality figures.

The map is turned into a distribution over the body's position by a temperature-scaled softmax,
p(cell) ~ exp(S(cell) / T). Its dominant mode is the connected region of cells whose similarity lies within
``mode_delta_ncc`` of the peak (8-connected, containing the peak, at most ``mode_radius_m`` from it): on a
straight road that region is the ridge along it, so the mode's mean and 2x2 covariance are elongated along
the road as far as the map is ambiguous (a fixed disc around the peak would cut the ridge short and claim
a longitudinal accuracy the map does not have; measured on validation drives, that bias is what held the
fused longitudinal error back); a calibrated ``covariance_scale`` multiplies it where the mode is narrower than
the errors. That is the core covariance (``PoseMeasurement.core_cov``): how a right registration scatters.
The calibrated covariance (``PoseMeasurement.cov``) adds the heavy tail, a variance along and across the
heading per bin of the peak ratio: a single frame's peak lands on another stretch of similar road often
enough that the errors are a mixture, and a single Gaussian with NEES 3 has to be long along the road.
The heading's variance is a constant of the calibration, and so is the heading lever that correlates the
position with the heading (:func:`with_heading_coupling`), and so is the maps' world offset, subtracted from
the mean. Quality: the peak ratio (the peak's probability over the best one outside the mode), the normalised entropy of the
distribution, and the mode's probability mass, all at a fixed ``quality_temperature`` so the inlier rule
does not move when the covariance's ``temperature`` and the heading variance are fitted on validation frames
(``fusion.calibration``). A flat map, or one with a second peak as high as the first, is flagged an outlier
(``MeasurementRules``); the graph's robust kernel (GNC by default in ``g2s refine``) handles the rest.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import cv2
import numpy as np

from fusion.measurement_io import factor_covariance
from localizer.registration import Registration


@dataclass(frozen=True)
class MeasurementRules:
    temperature: float = 0.02  # softmax temperature of the mean and covariance, in NCC units (calibrated)
    quality_temperature: float = 0.02  # softmax temperature of the quality figures and the inlier rule (fixed)
    yaw_sigma_rad: float = np.deg2rad(1.0)  # standard deviation of the heading estimate
    mode_delta_ncc: float = 0.02  # cells connected to the peak and within this much of its NCC form the mode
    mode_radius_m: float = 40.0  # and at most this far from the peak
    # The position covariance is the mode's, times this (calibrated): where the mode is narrower than the
    # errors (the temperature cannot widen a mode beyond its own cells), the calibration scales it up.
    covariance_scale: float = 1.0
    # The map was computed at the estimated heading, and its peak moves across the road by this many metres
    # per radian of heading error, the other way (the ground features turn about the camera; what it sees lies
    # about this far ahead). Calibrated (``fusion.calibration``); 0 treats position and heading as independent.
    heading_lever_m: float = 0.0
    # Where the map puts the body relative to where it is, in the world (east, north metres), at the true heading:
    # the network's features sit a fraction of a cell off the tile's pixel grid (raw pixels correlated the same
    # way do not), much the same on every town. Calibrated; subtracted from the mean.
    map_offset_en_m: tuple[float, float] = (0.0, 0.0)
    # Variance added along and across the estimated heading (m^2): the registration's error beyond its map's
    # dominant mode. A single frame's peak lands on another stretch of similar road ahead or behind often
    # enough (a heavy tail of longitudinal errors, 10-25 m on validation towns) that no mode width covers it,
    # and more often the less the peak stands out: one (along, across) pair per bin of the peak ratio, the
    # bins split at ``tail_peak_ratio_edges`` (ascending; no edges: one pair for every frame). Calibrated so
    # that the mean NEES along and across the heading is 1 in every bin (``fusion.calibration``).
    tail_peak_ratio_edges: tuple[float, ...] = ()
    along_heading_var_m2: tuple[float, ...] = (0.0,)
    across_heading_var_m2: tuple[float, ...] = (0.0,)
    # Variance added to the heading's (rad^2) in the calibrated covariance: the heading estimate's own heavy
    # tail (the edge-orientation heading, localizer.structure_heading, is off by several degrees on about one
    # frame in ten). Calibrated so that the inliers' mean heading NEES is 1; the core covariance keeps
    # ``yaw_sigma_rad`` alone.
    heading_tail_var_rad2: float = 0.0
    min_peak_ratio: float = 1.05  # the peak at least this many times as probable as any cell outside the mode
    max_entropy: float = 0.98  # a map flatter than this (normalised entropy) localises nothing

    def __post_init__(self) -> None:
        n = len(self.tail_peak_ratio_edges) + 1
        if len(self.along_heading_var_m2) != n or len(self.across_heading_var_m2) != n:
            raise ValueError(
                f"MeasurementRules: {n - 1} peak-ratio edges need {n} along- and across-heading variances, "
                f"got {len(self.along_heading_var_m2)} and {len(self.across_heading_var_m2)}"
            )
        if not self.heading_tail_var_rad2 >= 0.0:
            raise ValueError(f"MeasurementRules: heading_tail_var_rad2 must be >= 0, got {self.heading_tail_var_rad2}")
        if list(self.tail_peak_ratio_edges) != sorted(self.tail_peak_ratio_edges):
            raise ValueError(f"MeasurementRules: tail_peak_ratio_edges must ascend, got {self.tail_peak_ratio_edges}")

    def tail_variance_m2(self, peak_ratio: float) -> tuple[float, float]:
        """(along, across) heading-frame variance of a registration with this peak ratio."""
        b = bisect.bisect_right(self.tail_peak_ratio_edges, peak_ratio)
        return self.along_heading_var_m2[b], self.across_heading_var_m2[b]


@dataclass(frozen=True)
class PoseMeasurement:
    frame: int
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    cov: np.ndarray  # (3, 3) world frame, order x, y, yaw: calibrated, the heavy tail included (NEES about 3)
    peak_ratio: float
    entropy: float  # 0 (one cell) to 1 (flat)
    mode_mass: float
    inlier: bool
    # (3, 3) the same without the tail: how a right registration scatters (its map's mode). The factor graph's
    # robust factor uses this one by default (``fusion.pipeline.refine.RefineConfig.factor_covariance``), its robust
    # kernel standing for the tail; None where it is not known (a measurement file without it).
    core_cov: np.ndarray | None = None

    def factor_cov(self, which: str) -> np.ndarray:
        """The covariance of this measurement's pose factor: ``core`` (where known, else ``cov``) or ``calibrated``."""
        return factor_covariance(self.cov, self.core_cov, which)


def with_heading_coupling(cov: np.ndarray, yaw_rad: float, lever_m: float) -> np.ndarray:
    """A (3, 3) world covariance (x, y, yaw) with the heading error's effect on the position added.

    The position is measured at the estimated heading; a heading error e moves it by J e with
    J = -lever * (-sin yaw, cos yaw) (across the heading). So position and heading errors are correlated:
    cov_xy += J J^T var_yaw, cov_(xy, yaw) = J var_yaw. Given the heading the factor graph settles on, the
    position's conditional covariance is the map's own again, and its conditional mean is corrected by
    J (yaw_fused - yaw_measured): a heading bias (the compass's, which the measurement's heading inherits)
    no longer shifts the positions across the road.
    """
    if lever_m == 0.0:
        return cov
    J = -lever_m * np.array([-np.sin(yaw_rad), np.cos(yaw_rad)])
    var = float(cov[2, 2])
    out = cov.copy()
    out[:2, :2] += var * np.outer(J, J)
    out[:2, 2] = out[2, :2] = var * J
    return out


def with_heading_frame_variance(cov_xy: np.ndarray, yaw_rad: float, along_m2: float, across_m2: float) -> np.ndarray:
    """A (2, 2) world position covariance with ``along_m2`` added along the heading ``yaw_rad`` and
    ``across_m2`` across it (R diag(along, across) R^T, R the heading's rotation)."""
    if along_m2 == 0.0 and across_m2 == 0.0:
        return cov_xy
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.array([[c, -s], [s, c]])
    return cov_xy + R @ np.diag([along_m2, across_m2]) @ R.T


def dominant_mode(sim: np.ndarray, peak: tuple[int, int], delta: float) -> np.ndarray:
    """(h, w) bool: the 8-connected region of cells with ``sim >= max - delta`` that contains ``peak``."""
    above = (sim >= sim[peak] - delta).astype(np.uint8)
    _, labels = cv2.connectedComponents(above, connectivity=8)
    return labels == labels[peak]


def _dilate(mask: np.ndarray) -> np.ndarray:
    """The mask grown by one cell: its rim belongs to the mode's slope, not to another peak."""
    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _softmax(sim: np.ndarray, temperature: float) -> np.ndarray:
    p = np.exp((sim - sim.max()) / temperature)
    return p / p.sum()


def measurement_from_registration(reg: Registration, t_s: float, rules: MeasurementRules) -> PoseMeasurement:
    sim = reg.similarity.astype(np.float64)
    east, north = reg.cell_centres_en()
    peak = np.unravel_index(np.argmax(sim), sim.shape)
    mode = dominant_mode(sim, peak, rules.mode_delta_ncc) & (np.hypot(east - east[peak], north - north[peak]) <= rules.mode_radius_m)
    # Quality at the fixed temperature: how dominant the mode is.
    q = _softmax(sim, rules.quality_temperature)
    mass = float(q[mode].sum())
    outside = q[~_dilate(mode)]
    peak_ratio = float(q[peak] / outside.max()) if outside.size else float("inf")
    entropy = float(-(q * np.log(np.clip(q, 1e-300, None))).sum() / np.log(q.size))
    # Mean and covariance of the dominant mode at the calibrated temperature.
    p = _softmax(sim, rules.temperature) * mode
    w = p / p.sum()
    mean = np.array([np.sum(w * east), np.sum(w * north)])
    de, dn = east - mean[0], north - mean[1]
    cell = reg.grid.metres_per_cell
    quantisation = cell * cell / 12.0  # a cell's own extent
    cov_xy = np.array([[np.sum(w * de * de), np.sum(w * de * dn)], [np.sum(w * de * dn), np.sum(w * dn * dn)]])
    cov_xy = rules.covariance_scale * (cov_xy + quantisation * np.eye(2))
    mean -= np.asarray(rules.map_offset_en_m, float)

    def pose_covariance(position: np.ndarray, heading_tail_rad2: float) -> np.ndarray:
        cov = np.zeros((3, 3))
        cov[:2, :2] = position
        cov[2, 2] = rules.yaw_sigma_rad**2 + heading_tail_rad2
        return with_heading_coupling(cov, float(reg.yaw_rad), rules.heading_lever_m)

    tail = with_heading_frame_variance(cov_xy, float(reg.yaw_rad), *rules.tail_variance_m2(peak_ratio))
    inlier = peak_ratio >= rules.min_peak_ratio and entropy <= rules.max_entropy
    return PoseMeasurement(
        reg.frame_index,
        float(t_s),
        float(mean[0]),
        float(mean[1]),
        float(reg.yaw_rad),
        pose_covariance(tail, rules.heading_tail_var_rad2),
        peak_ratio,
        entropy,
        mass,
        bool(inlier),
        pose_covariance(cov_xy, 0.0),
    )
