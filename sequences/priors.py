"""Noisy pose priors: the paper's uniform protocol, and a realistic GPS/compass model.

Both take ground-truth planar poses (N, 3) [x_m, y_m, yaw_rad] and a seeded generator, and return
noisy poses of the same shape. They are used by the synthetic towns (to write ``oxts_noisy``) and by the
readers of logs that have only an accurate (RTK) pose, such as KITTI raw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sequences.geometry import wrap_angle_rad


@dataclass(frozen=True)
class UniformPriorModel:
    """The paper's protocol: per frame, independent uniform offsets along and across the heading."""

    max_longitudinal_m: float = 20.0
    max_lateral_m: float = 20.0
    max_yaw_deg: float = 10.0


@dataclass(frozen=True)
class GpsNoiseModel:
    """A consumer GNSS receiver with a compass.

    Position error = a bias that wanders (first-order Gauss-Markov per axis, standard deviation
    ``bias_sigma_m``, correlation time ``bias_tau_s``) + white noise (``white_sigma_m``) + occasional jumps
    (multipath: with rate ``jump_rate_hz`` an offset of ``jump_min_m``..``jump_max_m`` in a random direction
    that decays with ``jump_tau_s``). Heading error = a wandering bias + white noise.
    """

    bias_sigma_m: float = 2.5
    bias_tau_s: float = 60.0
    white_sigma_m: float = 0.6
    jump_rate_hz: float = 0.01
    jump_min_m: float = 5.0
    jump_max_m: float = 15.0
    jump_tau_s: float = 8.0
    yaw_bias_sigma_deg: float = 2.0
    yaw_bias_tau_s: float = 120.0
    yaw_white_sigma_deg: float = 1.0
    # A receiver whose position error never exceeds this: longer errors are shortened to it, their direction
    # kept (the paper's lambda = 1 labels "within d metres"). None: unbounded.
    max_error_m: float | None = None

    def __post_init__(self) -> None:
        if self.max_error_m is not None and not self.max_error_m > 0:
            raise ValueError(f"GpsNoiseModel.max_error_m: {self.max_error_m}; expected a positive number of metres or None")


def uniform_prior(ground_truth: np.ndarray, model: UniformPriorModel, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) poses -> (N, 3) poses shifted uniformly in the heading frame and rotated uniformly."""
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    n = len(gt)
    lon = rng.uniform(-model.max_longitudinal_m, model.max_longitudinal_m, n)
    lat = rng.uniform(-model.max_lateral_m, model.max_lateral_m, n)
    dyaw = np.deg2rad(rng.uniform(-model.max_yaw_deg, model.max_yaw_deg, n))
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    out = gt.copy()
    out[:, 0] += c * lon - s * lat
    out[:, 1] += s * lon + c * lat
    out[:, 2] = wrap_angle_rad(gt[:, 2] + dyaw)
    return out


def _gauss_markov(times_s: np.ndarray, sigma: float, tau_s: float, rng: np.random.Generator, dims: int) -> np.ndarray:
    """(N,) times -> (N, dims) stationary first-order Gauss-Markov process with standard deviation ``sigma``."""
    n = len(times_s)
    out = np.empty((n, dims))
    if n == 0:
        return out
    out[0] = rng.normal(0.0, sigma, dims)
    dt = np.diff(times_s, prepend=times_s[0])
    for i in range(1, n):
        a = np.exp(-max(dt[i], 0.0) / tau_s)
        out[i] = a * out[i - 1] + rng.normal(0.0, sigma * np.sqrt(1.0 - a * a), dims)
    return out


def gps_prior(ground_truth: np.ndarray, times_s: np.ndarray, model: GpsNoiseModel, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) poses at (N,) times -> (N, 3) poses as a GPS/compass would report them."""
    gt = np.asarray(ground_truth, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if len(t) != len(gt):
        raise ValueError(f"gps_prior: {len(gt)} poses but {len(t)} timestamps")
    n = len(gt)
    error = _gauss_markov(t, model.bias_sigma_m, model.bias_tau_s, rng, 2)
    error += rng.normal(0.0, model.white_sigma_m, (n, 2))
    # Multipath jumps: a Poisson process of offsets that decay back to zero.
    jump = np.zeros(2)
    dt = np.diff(t, prepend=t[0] if n else 0.0)
    for i in range(n):
        jump *= np.exp(-max(dt[i], 0.0) / model.jump_tau_s)
        if rng.random() < 1.0 - np.exp(-model.jump_rate_hz * max(dt[i], 0.0)):
            angle = rng.uniform(0.0, 2.0 * np.pi)
            jump = rng.uniform(model.jump_min_m, model.jump_max_m) * np.array([np.cos(angle), np.sin(angle)])
        error[i] += jump
    if model.max_error_m is not None:  # after every draw: the same generator state whatever the bound
        length = np.hypot(error[:, 0], error[:, 1])
        error *= np.minimum(1.0, model.max_error_m / np.maximum(length, 1e-12))[:, None]
    yaw_error = _gauss_markov(t, np.deg2rad(model.yaw_bias_sigma_deg), model.yaw_bias_tau_s, rng, 1)[:, 0]
    yaw_error += rng.normal(0.0, np.deg2rad(model.yaw_white_sigma_deg), n)
    out = gt.copy()
    out[:, :2] += error
    out[:, 2] = wrap_angle_rad(gt[:, 2] + yaw_error)
    return out


def simulated_prior(
    source: str, ground_truth: np.ndarray, times_s: np.ndarray, gps_model: GpsNoiseModel, uniform_model: UniformPriorModel, seed: int
) -> tuple[np.ndarray | None, str]:
    """A log's prior simulated from its ground truth: ``gps`` (the GPS/compass model), ``uniform`` (the paper's
    protocol) or ``none`` -> ((N, 3) poses or None, where they came from in words)."""
    rng = np.random.default_rng(seed)
    if source == "gps":
        return gps_prior(ground_truth, times_s, gps_model, rng), "simulated GPS model"
    if source == "uniform":
        return uniform_prior(ground_truth, uniform_model, rng), "simulated uniform (paper protocol)"
    return None, "none"
