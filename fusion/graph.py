"""The factor graph: GTSAM Pose2 poses, odometry between them, a pose factor per accepted measurement.

Read like GTSAM's own examples: noise models, then factors, then the optimizer, then marginals. GTSAM's
Pose2 error lives in the pose's own (body) frame, so a world-frame covariance is rotated into it,
Sigma_body = J Sigma_world J^T with J = blockdiag(R(yaw)^T, 1), and marginals are rotated back.

By default each sequence is solved twice (``fuse_correlated``): a robust solve of independent factors picks the
inliers, whose shared errors are then estimated (``fusion.error_model``) and modelled in the final solve.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from fusion.error_model import CorrelatedErrors, estimate_correlated_errors, road_frame_sigmas
from fusion.odometry import OdometryNoise, compose_relative
from sequences.geometry import wrap_angle_rad

ROBUST_KERNELS = ("gnc", "cauchy", "huber", "none")
CORRELATED_ERRORS = ("bias-states", "inflate", "none")


@dataclass(frozen=True)
class GraphConfig:
    """The factor graph's noise models and robust kernel (how the defaults were chosen: docs/results.md)."""

    robust_kernel: str = "gnc"  # gnc (graduated non-convexity, batch only) | cauchy | huber | none
    robust_k: float = 2.5  # cauchy / huber width, in standard deviations of the whitened error
    odometry_noise: OdometryNoise = OdometryNoise()
    # A measurement factor's covariance: core (a right registration's scatter, where the measurement has it; the
    # robust kernel stands for the wrong ones) or calibrated (the tail-widened Gaussian whose NEES averages 3).
    factor_covariance: str = "core"
    gps_sigma_m: float = 3.0  # GPS/compass prior factors (refine --gps, the gps_odometry row): sigma per axis
    gps_yaw_sigma_deg: float = 3.0
    # Registration errors shared from frame to frame (fusion/error_model.py), estimated from each drive: modelled by
    # inflating each factor's covariance ("inflate"), by Gauss-Markov bias states ("bias-states"), or ignored
    # ("none"). Inflation measured as well or better on every drive tried (docs/results.md, "Correlated registration errors").
    correlated_errors: str = "inflate"
    correlation_max_lag: int = 40  # frames of the structure function the correlation is fitted over

    def __post_init__(self) -> None:
        if self.correlated_errors not in CORRELATED_ERRORS:
            raise ValueError(f"GraphConfig.correlated_errors: {self.correlated_errors!r}; expected one of {', '.join(CORRELATED_ERRORS)}")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"GraphConfig.robust_kernel: {self.robust_kernel!r}; expected one of {', '.join(ROBUST_KERNELS)}")
        if self.factor_covariance not in ("core", "calibrated"):
            raise ValueError(f"GraphConfig.factor_covariance: {self.factor_covariance!r}; expected core or calibrated")
        if not self.robust_k > 0 or not self.gps_sigma_m > 0 or not self.gps_yaw_sigma_deg > 0:
            raise ValueError("GraphConfig: robust_k, gps_sigma_m and gps_yaw_sigma_deg must be positive")

    def gps_covariance(self) -> np.ndarray:
        """(3, 3) world covariance of a GPS/compass prior factor (x, y in metres, yaw in radians)."""
        return np.diag([self.gps_sigma_m**2, self.gps_sigma_m**2, np.deg2rad(self.gps_yaw_sigma_deg) ** 2])


@dataclass(frozen=True)
class FusionResult:
    poses: np.ndarray  # (N, 3)
    covariances: np.ndarray  # (N, 3, 3) world frame (x, y, yaw)
    correlation: CorrelatedErrors | None = None  # the registrations' error persistence estimated for this drive
    inliers: tuple[int, ...] | None = None  # the measured frames the final solve kept (None: all, robustly weighted)


def _to_body(cov_world: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    J = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # R^T on the position block
    return J @ cov_world @ J.T


def _to_world(cov_body: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return J @ cov_body @ J.T


def _robust(base: gtsam.noiseModel.Base, config: GraphConfig) -> gtsam.noiseModel.Base:
    if config.robust_kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_k), base)
    if config.robust_kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(config.robust_k), base)
    if config.robust_kernel in ("none", "gnc"):  # GNC weighs plain Gaussian factors itself
        return base
    raise ValueError(f"unknown robust kernel {config.robust_kernel!r}; expected one of {', '.join(ROBUST_KERNELS)}")


def odometry_factor(i: int, step: np.ndarray, config: GraphConfig) -> gtsam.BetweenFactorPose2:
    """Pose i -> i + 1 by a relative pose (3,), its noise growing with the step."""
    dx, dy, dyaw = (float(v) for v in step)
    cov = config.odometry_noise.covariance(float(np.hypot(dx, dy)), dyaw)
    return gtsam.BetweenFactorPose2(X(i), X(i + 1), gtsam.Pose2(dx, dy, dyaw), gtsam.noiseModel.Gaussian.Covariance(cov))


def measurement_factor(i: int, pose: np.ndarray, cov_world: np.ndarray, config: GraphConfig) -> gtsam.PriorFactorPose2:
    """A pose factor with the measurement's full covariance (rotated into the body frame), robust by config."""
    base = gtsam.noiseModel.Gaussian.Covariance(_to_body(cov_world, float(pose[2])))
    return gtsam.PriorFactorPose2(X(i), gtsam.Pose2(*pose), _robust(base, config))


def align_se2(source_xy: np.ndarray, target_xy: np.ndarray, iterations: int = 3) -> tuple[float, np.ndarray]:
    """Rigid 2-D fit target ~ R(theta) source + t, trimming the worst 20 % each round -> (theta, t)."""
    keep = np.ones(len(source_xy), dtype=bool)
    theta, t = 0.0, np.zeros(2)
    for _ in range(iterations):
        a, b = source_xy[keep], target_xy[keep]
        ca, cb = a.mean(0), b.mean(0)
        H = (a - ca).T @ (b - cb)
        theta = float(np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1]))
        c, s = np.cos(theta), np.sin(theta)
        R = np.array([[c, -s], [s, c]])
        t = cb - R @ ca
        residual = np.hypot(*(source_xy @ R.T + t - target_xy).T)
        keep = residual <= np.quantile(residual, 0.8)
    return theta, t


def fuse(
    relative: np.ndarray,
    measured: dict[int, tuple[np.ndarray, np.ndarray]],
    config: GraphConfig,
    extra: list[tuple[int, np.ndarray, np.ndarray]] | None = None,
) -> FusionResult:
    """Odometry (N - 1, 3) relative poses and {frame: (pose (3,), world covariance (3, 3))} -> fused poses.

    ``extra``: more pose factors (frame, pose, world covariance), e.g. GPS/compass priors, robust like the
    measurements. The initial guess is the odometry chain rigidly aligned to the measurements.
    """
    return fuse_sequences([(relative, measured, extra or [])], config)[0]


def fuse_sequences(sequences: list[tuple], config: GraphConfig) -> list[FusionResult]:
    """Several sequences (each: relative poses, measurements[, extra pose factors]), each solved as its own graph.

    With ``config.correlated_errors`` other than "none", each sequence is solved twice: first with independent
    factors (robust, as configured), whose inliers give the drive's error persistence
    (:func:`fusion.error_model.estimate_correlated_errors`); then again on those inliers with that persistence
    modelled (:func:`fuse_correlated`)."""
    if config.correlated_errors == "none":
        return _fuse_independent(sequences, config)
    return [fuse_correlated(sequence, config) for sequence in sequences]


def _fuse_independent(sequences: list[tuple], config: GraphConfig) -> list[FusionResult]:
    """Sequences solved in one graph and one call with independent factors; the poses of sequence k get keys
    X(offset_k + i). Sequences share no factor, so each result equals its own solution (GNC, whose schedule runs
    over the whole graph, solves each sequence on its own for that reason)."""
    if config.robust_kernel == "gnc" and len(sequences) > 1:
        return [_fuse_independent([sequence], config)[0] for sequence in sequences]
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    odometry_factor_indices: list[int] = []
    offsets, offset = [], 0
    for k, sequence in enumerate(sequences):
        relative, measured = sequence[0], sequence[1]
        extra = sequence[2] if len(sequence) > 2 else []
        n = len(relative) + 1
        if not measured:
            raise ValueError(f"fuse: no measurements to anchor the trajectory (sequence {k})")
        offsets.append(offset)
        for i, step in enumerate(relative):
            odometry_factor_indices.append(graph.size())
            graph.add(odometry_factor(offset + i, step, config))
        # Measurements: a pose factor each, robust against wrong registrations.
        for i, (pose, cov_world) in measured.items():
            graph.add(measurement_factor(offset + i, pose, cov_world, config))
        for i, pose, cov_world in extra:
            graph.add(measurement_factor(offset + i, pose, cov_world, config))
        # Initial guess: the odometry chain, aligned to the measurements.
        chain = compose_relative(np.zeros(3), relative)
        frames = np.array(sorted(measured))
        target = np.stack([measured[i][0][:2] for i in frames])
        theta, t = align_se2(chain[frames, :2], target)
        c, s = np.cos(theta), np.sin(theta)
        for i, (x, y, yaw) in enumerate(chain):
            initial.insert(X(offset + i), gtsam.Pose2(c * x - s * y + t[0], s * x + c * y + t[1], yaw + theta))
        offset += n
    if config.robust_kernel == "gnc":
        result = _optimize_gnc(graph, initial, odometry_factor_indices)
    else:
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    marginals = gtsam.Marginals(graph, result)
    out = []
    for sequence, start in zip(sequences, offsets):
        n = len(sequence[0]) + 1
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(start + i)) for i in range(n))])
        covs = np.stack([_to_world(marginals.marginalCovariance(X(start + i)), poses[i, 2]) for i in range(n)])
        out.append(FusionResult(poses, covs))
    return out


def correlation_figures(result: FusionResult) -> dict[str, float]:
    """The drive's estimated error persistence as flat ``metrics.json`` figures (none when it was not estimated)."""
    if result.correlation is None:
        return {}
    c = result.correlation
    out = {}
    for k, axis in enumerate(("along", "across", "yaw")):
        out[f"error_rho_{axis}"] = float(c.rho[k])
        out[f"error_slow_share_{axis}"] = float(c.slow_share[k])
        out[f"error_variance_scale_{axis}"] = float(c.variance_scale[k])
        out[f"error_inflation_{axis}"] = float(c.inflation()[k])
    out["measurements_kept"] = float(len(result.inliers or ()))
    return out


def gps_odometry_poses(relative: np.ndarray, gps_poses: np.ndarray, config: GraphConfig) -> np.ndarray:
    """The usual alternative without a satellite: a GPS/compass prior factor on every pose, with odometry -> (N, 3)."""
    cov = config.gps_covariance()
    return fuse(relative, {i: (p, cov) for i, p in enumerate(gps_poses)}, dataclasses.replace(config, correlated_errors="none")).poses


INLIER_CHI2_3DOF = 11.345  # 99 % quantile of chi-square with 3 degrees of freedom


def inlier_frames(poses: np.ndarray, measured: dict[int, tuple[np.ndarray, np.ndarray]]) -> list[int]:
    """The measured frames whose measurement lies inside the 99 % region of its own covariance about ``poses``."""
    keep = []
    for i, (z, cov) in measured.items():
        d = np.asarray(z, dtype=np.float64) - poses[i]
        d[2] = wrap_angle_rad(d[2])
        if float(d @ np.linalg.solve(cov, d)) <= INLIER_CHI2_3DOF:
            keep.append(i)
    return sorted(keep)


def _road_rotation(yaw: float) -> np.ndarray:
    """(3, 3) road frame (along, across, yaw) -> world (x, y, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _scaled_in_road_frame(cov_world: np.ndarray, yaw: float, scale: np.ndarray) -> np.ndarray:
    """``cov_world`` with its road-frame standard deviations multiplied by ``scale`` (3,), correlations kept."""
    R = _road_rotation(yaw)
    S = np.diag(scale)
    return R @ (S @ (R.T @ cov_world @ R) @ S) @ R.T


BIAS_ROTATION_VARIANCE = 1e-10  # rad^2: a bias state is a translation; its rotation is held at zero
BIAS_PINNED_VARIANCE_M2 = 1e-6  # an axis without a slow part keeps its bias at zero (1 mm)


def _bias_covariance(sd_road: np.ndarray, yaw: float, variance_share: np.ndarray) -> gtsam.noiseModel.Base:
    """A bias state's (world x, y) covariance: ``variance_share`` (2,) of the road-frame variances, rotated."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    cov = np.zeros((3, 3))
    cov[:2, :2] = R @ np.diag(np.maximum(variance_share * sd_road[:2] ** 2, BIAS_PINNED_VARIANCE_M2)) @ R.T
    cov[2, 2] = BIAS_ROTATION_VARIANCE
    return gtsam.noiseModel.Gaussian.Covariance(cov)


def _add_bias_states(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, measured: dict, frames: list[int], corr: CorrelatedErrors
) -> None:
    """Measurement factors on inlier ``frames`` through Gauss-Markov translation bias states.

    Measurement k (frame i) reads X_i = V_k o z_i: the pose is the measurement moved by a world-frame translation
    V_k (a BetweenFactorPose2 from V_k to X_i with the white part of the covariance). Along and across the road the
    slow part of the error is V_k, a stationary AR(1) over the measured frames (coefficient rho^gap), variances at
    the estimated scale (never below the stated ones). Its density
    p(v_1) prod_k N(v_k+1 - a_k v_k; 0, (1 - a_k^2) P) is exactly a sum of native factors: a between factor
    per pair with variance (1 - a^2) P / a, and a prior on each state with information 1 / ((1 + a_k-1) P) -
    a_k / ((1 + a_k) P) (1 / P and the edge terms at the ends), all non-negative. Yaw keeps no state: its
    persistence inflates the white yaw variance instead."""
    f = np.asarray(corr.slow_share, dtype=np.float64)
    rho = np.asarray(corr.rho, dtype=np.float64)
    scale = np.maximum(1.0, np.asarray(corr.variance_scale, dtype=np.float64))  # never tighter than stated
    white = np.array([np.sqrt(scale[0] * (1.0 - f[0])), np.sqrt(scale[1] * (1.0 - f[1])), np.sqrt(corr.inflation()[2])])
    for k, i in enumerate(frames):
        z, cov = measured[i]
        sd = road_frame_sigmas(z, cov) * np.sqrt(scale)
        body = _to_body(_scaled_in_road_frame(cov, float(z[2]), white), float(z[2]))
        graph.add(gtsam.BetweenFactorPose2(B(k), X(i), gtsam.Pose2(*z), gtsam.noiseModel.Gaussian.Covariance(body)))
        initial.insert(B(k), gtsam.Pose2(0.0, 0.0, 0.0))
        a_prev = rho[:2] ** (i - frames[k - 1]) if k > 0 else None
        a_next = rho[:2] ** (frames[k + 1] - i) if k + 1 < len(frames) else None
        info = np.ones(2) if a_prev is None else 1.0 / (1.0 + a_prev)
        if a_next is not None:
            info = info - a_next / (1.0 + a_next)
            linked = (a_next > 1e-6) & (f[:2] > 0)
            if np.any(linked):
                share = np.where(linked, f[:2] * (1.0 - a_next**2) / np.maximum(a_next, 1e-6), 1e6)
                graph.add(gtsam.BetweenFactorPose2(B(k), B(k + 1), gtsam.Pose2(0.0, 0.0, 0.0), _bias_covariance(sd, float(z[2]), share)))
        share = f[:2] / np.maximum(info, 1e-9)
        graph.add(gtsam.PriorFactorPose2(B(k), gtsam.Pose2(0.0, 0.0, 0.0), _bias_covariance(sd, float(z[2]), np.maximum(share, 1e-12))))


def fuse_correlated(sequence: tuple, config: GraphConfig) -> FusionResult:
    """One sequence (relative poses, measurements[, extra pose factors]) fused with its registrations' shared errors
    modelled: a first independent solve picks the inliers and the drive's error persistence is estimated from
    them; the final solve keeps the inliers only, through bias states or inflated covariances (``config``)."""
    relative, measured = sequence[0], sequence[1]
    extra = sequence[2] if len(sequence) > 2 else []
    first = _fuse_independent([sequence], config)[0]
    frames = inlier_frames(first.poses, measured)
    if len(frames) < 3:
        return first
    corr = estimate_correlated_errors(relative, measured, frames, config.correlation_max_lag, config.odometry_noise)
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    for i, step in enumerate(relative):
        graph.add(odometry_factor(i, step, config))
    for i, pose in enumerate(first.poses):
        initial.insert(X(i), gtsam.Pose2(*pose))
    plain = dataclasses.replace(config, robust_kernel="none")
    if config.correlated_errors == "bias-states":
        _add_bias_states(graph, initial, measured, frames, corr)
    else:
        scale = np.sqrt(corr.inflation())
        for i in frames:
            z, cov = measured[i]
            graph.add(measurement_factor(i, z, _scaled_in_road_frame(cov, float(z[2]), scale), plain))
    for i, pose, cov_world in extra:
        graph.add(measurement_factor(i, pose, cov_world, plain if config.robust_kernel == "gnc" else config))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    marginals = gtsam.Marginals(graph, result)
    n = len(relative) + 1
    poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(i)) for i in range(n))])
    covs = np.stack([_to_world(marginals.marginalCovariance(X(i)), poses[i, 2]) for i in range(n)])
    return FusionResult(poses, covs, corr, tuple(frames))


GNC_INLIER_PROBABILITY = 0.99  # a measurement factor counts as inlier below this chi-square quantile (3 DoF)


def _optimize_gnc(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, odometry_factors: list[int]) -> gtsam.Values:
    """Graduated non-convexity with the truncated-least-squares loss; the odometry factors (their indices in the
    graph) are known inliers. Measurement factors GNC rules out get weight zero."""
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(odometry_factors)
    optimizer = gtsam.GncLMOptimizer(graph, initial, params)
    optimizer.setInlierCostThresholdsAtProbability(GNC_INLIER_PROBABILITY)
    return optimizer.optimize()


def fuse_incremental(
    relative: np.ndarray,
    measured: dict[int, tuple[np.ndarray, np.ndarray]],
    config: GraphConfig,
    relinearize_threshold: float = 0.01,
) -> FusionResult:
    """The same graph solved incrementally with iSAM2, one pose per update (as on a running car).

    The first pose starts at its measurement (or the first measurement, with the odometry before it
    folded in); each new pose starts at the previous estimate moved by its odometry.
    """
    n = len(relative) + 1
    if not measured:
        raise ValueError("fuse_incremental: no measurements to anchor the trajectory")
    if config.robust_kernel == "gnc":
        raise ValueError("GNC is a batch method; with iSAM2 use the cauchy or huber kernel")
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    isam = gtsam.ISAM2(params)
    first = min(measured)
    start = compose_relative(np.zeros(3), relative)
    # Place pose 0 so that the odometry chain meets the first measurement.
    m0 = measured[first][0]
    dx, dy, dyaw = start[first]
    yaw0 = m0[2] - dyaw
    c, s = np.cos(yaw0), np.sin(yaw0)
    estimate = np.array([m0[0] - (c * dx - s * dy), m0[1] - (s * dx + c * dy), yaw0])
    for i in range(n):
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if i > 0:
            graph.add(odometry_factor(i - 1, relative[i - 1], config))
            prev = isam.calculateEstimatePose2(X(i - 1))
            estimate = compose_relative(np.array([prev.x(), prev.y(), prev.theta()]), relative[i - 1 : i])[1]
        if i in measured:
            graph.add(measurement_factor(i, *measured[i], config))
        elif i < first:
            # Before the first measurement the pose is held only by odometry: a weak prior keeps the system solvable.
            graph.add(gtsam.PriorFactorPose2(X(i), gtsam.Pose2(*estimate), gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, 1.0]))))
        values.insert(X(i), gtsam.Pose2(*estimate))
        isam.update(graph, values)
    result = isam.calculateEstimate()
    poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(i)) for i in range(n))])
    covs = np.stack([_to_world(isam.marginalCovariance(X(i)), poses[i, 2]) for i in range(n)])
    return FusionResult(poses, covs)
