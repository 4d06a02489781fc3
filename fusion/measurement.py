"""From a registration's similarity map to a pose measurement with a covariance and quality figures.

The map is turned into a distribution over the body's position by a temperature-scaled softmax,
p(cell) ~ exp(S(cell) / T). Its dominant mode (the cells within ``mode_radius_m`` of the peak) gives the
mean and the 2x2 position covariance: elongated along the road where the map is. The heading's variance
is a constant of the calibration. Quality: the peak ratio (the dominant mode's peak over the best peak
outside it, in probability), the normalised entropy of the distribution, and the probability mass of
the mode. A frame whose map is flat or multi-modal is flagged an outlier by rule (see ``MeasurementRules``).
The quality figures are taken at a fixed ``quality_temperature``, so the inlier rule does not move when
the covariance's ``temperature`` and the heading variance are fitted on validation frames
(``fusion.calibration``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from localizer.registration import Registration


@dataclass(frozen=True)
class MeasurementRules:
    temperature: float = 0.02  # softmax temperature of the mean and covariance, in NCC units (calibrated)
    quality_temperature: float = 0.02  # softmax temperature of the quality figures and the inlier rule (fixed)
    yaw_sigma_rad: float = np.deg2rad(1.0)  # standard deviation of the heading estimate
    mode_radius_m: float = 6.0  # cells this close to the peak form the dominant mode
    min_peak_ratio: float = 3.0  # the mode's peak at least this many times any other peak's probability
    min_mode_mass: float = 0.5  # and at least this share of the probability


@dataclass(frozen=True)
class PoseMeasurement:
    frame: int
    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    cov: np.ndarray  # (3, 3) world frame, order x, y, yaw
    peak_ratio: float
    entropy: float  # 0 (one cell) to 1 (flat)
    mode_mass: float
    inlier: bool


def _softmax(sim: np.ndarray, temperature: float) -> np.ndarray:
    p = np.exp((sim - sim.max()) / temperature)
    return p / p.sum()


def measurement_from_registration(reg: Registration, t_s: float, rules: MeasurementRules) -> PoseMeasurement:
    sim = reg.similarity.astype(np.float64)
    east, north = reg.cell_centres_en()
    peak = np.unravel_index(np.argmax(sim), sim.shape)
    mode = np.hypot(east - east[peak], north - north[peak]) <= rules.mode_radius_m
    # Quality at the fixed temperature: how dominant the mode is.
    q = _softmax(sim, rules.quality_temperature)
    mass = float(q[mode].sum())
    outside = q[~mode]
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
    cov_xy += quantisation * np.eye(2)
    cov = np.zeros((3, 3))
    cov[:2, :2] = cov_xy
    cov[2, 2] = rules.yaw_sigma_rad**2
    inlier = peak_ratio >= rules.min_peak_ratio and mass >= rules.min_mode_mass
    return PoseMeasurement(reg.frame_index, float(t_s), float(mean[0]), float(mean[1]), float(reg.yaw_rad), cov,
                           peak_ratio, entropy, mass, bool(inlier))
