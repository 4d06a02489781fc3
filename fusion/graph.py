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
from gtsam.symbol_shorthand import B, G, M, X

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
    gps_sigma_m: float = 3.0  # GPS/compass prior factors as independent ones (the gps_odometry row): sigma per axis
    gps_yaw_sigma_deg: float = 3.0
    # A GPS track in the graph (GpsTrack): its position error a bias that wanders (first-order Gauss-Markov,
    # a receiver's datasheet figures for consumer GNSS) plus white noise; its heading is not used.
    gps_bias_sigma_m: float = 2.5
    gps_bias_tau_s: float = 60.0
    gps_white_sigma_m: float = 0.6
    gps_bias_knot_s: float = 1.0  # one bias state per this many seconds of the track (the fixes between share it)
    # The error every registration of a drive shares (the map's georeference, the registrations' own bias): one
    # offset state per map (east, north sigma) in the final solve of "inflate". 0.15 m: the spread of the drives'
    # mean registration error on validation towns (docs/results.md); a real orthophoto's stated accuracy adds to it.
    map_offset_sigma_m: float = 0.15
    # Registration errors shared from frame to frame (fusion/error_model.py), estimated from each drive: modelled by
    # inflating each factor's covariance ("inflate"), by Gauss-Markov bias states ("bias-states"), or ignored
    # ("none"). Inflation measured as well or better on every drive tried (docs/results.md, "Correlated registration errors").
    correlated_errors: str = "inflate"
    correlation_max_lag: int = 40  # frames of the structure function the correlation is fitted over
    # GNC's schedule: the factor its control parameter moves by per outer iteration (GTSAM's default 1.4). 3: as
    # accurate on simulated KITTI 00 registrations (seeds 11, 12; docs/benchmarks.md) in 2-3x fewer iterations.
    gnc_step: float = 3.0

    def __post_init__(self) -> None:
        if self.correlated_errors not in CORRELATED_ERRORS:
            raise ValueError(f"GraphConfig.correlated_errors: {self.correlated_errors!r}; expected one of {', '.join(CORRELATED_ERRORS)}")
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"GraphConfig.robust_kernel: {self.robust_kernel!r}; expected one of {', '.join(ROBUST_KERNELS)}")
        if self.factor_covariance not in ("core", "calibrated"):
            raise ValueError(f"GraphConfig.factor_covariance: {self.factor_covariance!r}; expected core or calibrated")
        positive = (
            "robust_k",
            "gps_sigma_m",
            "gps_yaw_sigma_deg",
            "gps_bias_sigma_m",
            "gps_bias_tau_s",
            "gps_white_sigma_m",
            "gps_bias_knot_s",
            "map_offset_sigma_m",
        )
        if not self.gnc_step > 1:
            raise ValueError(f"GraphConfig.gnc_step: {self.gnc_step}; expected a factor above 1")
        if not all(getattr(self, name) > 0 for name in positive):
            raise ValueError(f"GraphConfig: {', '.join(positive)} must be positive")

    def gps_covariance(self) -> np.ndarray:
        """(3, 3) world covariance of a GPS/compass prior factor (x, y in metres, yaw in radians)."""
        return np.diag([self.gps_sigma_m**2, self.gps_sigma_m**2, np.deg2rad(self.gps_yaw_sigma_deg) ** 2])


@dataclass(frozen=True)
class GpsTrack:
    """A log's GPS fixes as one track: positions whose error wanders (Gauss-Markov bias states, ``GraphConfig``)."""

    frames: np.ndarray  # (M,) int, increasing: the pose each fix belongs to
    positions_m: np.ndarray  # (M, 2) east, north in the local frame
    times_s: np.ndarray  # (M,) seconds

    def __post_init__(self) -> None:
        m = len(self.frames)
        if self.positions_m.shape != (m, 2) or self.times_s.shape != (m,) or np.any(np.diff(self.frames) <= 0):
            raise ValueError("GpsTrack: frames (M,) increasing, positions_m (M, 2) and times_s (M,) expected")

    def subset(self, keep: np.ndarray) -> GpsTrack:
        return GpsTrack(self.frames[keep], self.positions_m[keep], self.times_s[keep])

    @classmethod
    def from_priors(cls, priors: np.ndarray, times_s: np.ndarray) -> GpsTrack:
        """Every frame's prior (N, 3) as a fix."""
        ok = np.all(np.isfinite(priors[:, :2]), axis=1)
        return cls(np.flatnonzero(ok), np.asarray(priors[ok, :2], np.float64), np.asarray(times_s, np.float64)[ok])


@dataclass(frozen=True)
class FusionResult:
    poses: np.ndarray  # (N, 3)
    covariances: np.ndarray  # (N, 3, 3) world frame (x, y, yaw)
    correlation: CorrelatedErrors | None = None  # the registrations' error persistence estimated for this drive
    inliers: tuple[int, ...] | None = None  # the measured frames the final solve kept (None: all, robustly weighted)
    gps_inliers: np.ndarray | None = None  # (M,) bool: the GPS fixes the solve kept (None: no GPS track)
    map_offset: MapOffset | None = None  # the map's georeference error as the final solve estimated it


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


def odometry_factor(i: int, step: np.ndarray, config: GraphConfig, sigmas: np.ndarray | None = None) -> gtsam.BetweenFactorPose2:
    """Pose i -> i + 1 by a relative pose (3,), its noise growing with the step (``sigmas`` (3,): computed already)."""
    dx, dy, dyaw = (float(v) for v in step)
    sd = config.odometry_noise.sigmas(np.asarray(step))[0] if sigmas is None else sigmas
    return gtsam.BetweenFactorPose2(X(i), X(i + 1), gtsam.Pose2(dx, dy, dyaw), gtsam.noiseModel.Diagonal.Sigmas(sd))


def add_odometry(graph: gtsam.NonlinearFactorGraph, relative: np.ndarray, config: GraphConfig, offset: int = 0) -> list[int]:
    """Odometry factors X(offset + i) -> X(offset + i + 1) for (N - 1, 3) relative poses -> their indices in the graph."""
    start = graph.size()
    sigmas = config.odometry_noise.sigmas(relative)
    for i, step in enumerate(np.asarray(relative, dtype=np.float64)):
        graph.add(odometry_factor(offset + i, step, config, sigmas[i]))
    return list(range(start, graph.size()))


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


GPS_INLIER_CHI2_2DOF = 9.21  # 99 % quantile of chi-square with 2 degrees of freedom
GPS_HEADING_SIGMA_RAD = 1e3  # the GPS factor leaves the heading free (the compass's bias is not modelled)


def _gauss_markov_chain(graph: gtsam.NonlinearFactorGraph, keys: list[int], a: np.ndarray, variance_m2: float) -> list[int]:
    """Factors whose sum is exactly the density of a stationary isotropic 2-D AR(1) over translation states ``keys``
    (coefficients ``a`` (M - 1,), variance ``variance_m2``): a between factor per pair with variance (1 - a^2) P / a,
    and a prior on each state with information 1 / ((1 + a_k-1) P) - a_k / ((1 + a_k) P) (see ``_add_bias_states``).
    Returns the indices of the factors added (all known inliers)."""
    added = []

    def cov2(var_m2: float) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Diagonal.Variances(np.array([var_m2, var_m2, BIAS_ROTATION_VARIANCE]))

    for k, key in enumerate(keys):
        info = 1.0 if k == 0 else 1.0 / (1.0 + a[k - 1])
        if k + 1 < len(keys):
            info -= a[k] / (1.0 + a[k])
            if a[k] > 1e-9:
                added.append(graph.size())
                graph.add(gtsam.BetweenFactorPose2(key, keys[k + 1], gtsam.Pose2(), cov2((1.0 - a[k] ** 2) * variance_m2 / a[k])))
        added.append(graph.size())
        graph.add(gtsam.PriorFactorPose2(key, gtsam.Pose2(), cov2(variance_m2 / max(info, 1e-9))))
    return added


def gps_bias_knots(times_s: np.ndarray, knot_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(M,) fix times -> (M,) the bias state (knot) each fix reads, and (K,) each knot's time (midway between its
    first and last fix, so no fix is more than ``knot_s / 2`` from it): one knot per ``knot_s`` of the track."""
    times_s = np.asarray(times_s, dtype=np.float64)
    if len(times_s) == 0:
        return np.zeros(0, dtype=int), np.zeros(0)
    bins = np.floor((times_s - times_s[0]) / knot_s).astype(np.int64)
    starts = np.r_[True, np.diff(bins) != 0]
    knot_of_fix = np.cumsum(starts) - 1
    first, last = np.flatnonzero(starts), np.r_[np.flatnonzero(starts)[1:] - 1, len(times_s) - 1]
    return knot_of_fix, (times_s[first] + times_s[last]) / 2.0


def add_gps_track(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, track: GpsTrack, poses: np.ndarray, config: GraphConfig, offset: int = 0
) -> tuple[list[int], list[int]]:
    """The track's fixes as X_i = G_k o z_i: a translation bias state G_k per ``config.gps_bias_knot_s`` of the
    track (the bias of a fix t seconds after its knot has moved by a variance P (1 - exp(-2 t / tau)), added to the
    fix's white noise), the bias states chained as a Gauss-Markov process. -> (indices of the fix factors, indices
    of the chain's factors)."""
    knot_of_fix, knot_times = gps_bias_knots(track.times_s, config.gps_bias_knot_s)
    sds = gps_fix_sd_m(track, config)
    fixes = []
    for k, (i, xy) in enumerate(zip(track.frames, track.positions_m)):
        sd = float(sds[k])
        white = gtsam.noiseModel.Diagonal.Sigmas(np.array([sd, sd, GPS_HEADING_SIGMA_RAD]))
        fixes.append(graph.size())
        key = G(offset + int(knot_of_fix[k]))
        graph.add(gtsam.BetweenFactorPose2(key, X(offset + int(i)), gtsam.Pose2(float(xy[0]), float(xy[1]), float(poses[i, 2])), white))
        if not initial.exists(key):
            bias = poses[i, :2] - xy
            initial.insert(key, gtsam.Pose2(float(bias[0]), float(bias[1]), 0.0))
    a = np.exp(-np.diff(knot_times) / config.gps_bias_tau_s)
    chain = _gauss_markov_chain(graph, [G(offset + k) for k in range(len(knot_times))], a, config.gps_bias_sigma_m**2)
    return fixes, chain


def gps_fix_sd_m(track: GpsTrack, config: GraphConfig) -> np.ndarray:
    """(M,) each fix's noise sd (m, per axis) about its bias state: the white noise and the bias's drift since its
    knot, a variance P (1 - exp(-2 t / tau)) t seconds from it; what the fix factor and the inlier gate both use."""
    knot_of_fix, knot_times = gps_bias_knots(track.times_s, config.gps_bias_knot_s)
    since_knot_s = np.abs(track.times_s - knot_times[knot_of_fix])
    drift = config.gps_bias_sigma_m**2 * (1.0 - np.exp(-2.0 * since_knot_s / config.gps_bias_tau_s))
    return np.sqrt(config.gps_white_sigma_m**2 + drift)


def gps_fix_inliers(result: gtsam.Values, track: GpsTrack, config: GraphConfig, offset: int = 0) -> np.ndarray:
    """(M,) bool: the fixes whose residual about their bias state (pose minus bias minus fix) lies inside its 99 %
    region, at the fix factor's own sd (:func:`gps_fix_sd_m`)."""
    knot_of_fix, _ = gps_bias_knots(track.times_s, config.gps_bias_knot_s)
    sds = gps_fix_sd_m(track, config)
    keep = np.empty(len(track.frames), dtype=bool)
    for k, (i, xy) in enumerate(zip(track.frames, track.positions_m)):
        x, g = result.atPose2(X(offset + int(i))), result.atPose2(G(offset + int(knot_of_fix[k])))
        r = np.array([x.x() - g.x() - xy[0], x.y() - g.y() - xy[1]])
        keep[k] = float(r @ r) / float(sds[k]) ** 2 <= GPS_INLIER_CHI2_2DOF
    return keep


def fuse(
    relative: np.ndarray,
    measured: dict[int, tuple[np.ndarray, np.ndarray]],
    config: GraphConfig,
    extra: list[tuple[int, np.ndarray, np.ndarray]] | None = None,
    gps: GpsTrack | None = None,
) -> FusionResult:
    """Odometry (N - 1, 3) relative poses and {frame: (pose (3,), world covariance (3, 3))} -> fused poses.

    ``extra``: more pose factors (frame, pose, world covariance), robust like the measurements. ``gps``: the log's
    GPS track, its wandering error modelled (:func:`add_gps_track`), its fixes robust like the measurements. The
    initial guess is the odometry chain rigidly aligned to the measurements (or to the GPS without any).
    """
    return fuse_sequences([(relative, measured, extra or [], gps)], config)[0]


def fuse_sequences(sequences: list[tuple], config: GraphConfig) -> list[FusionResult]:
    """Several sequences (each: relative poses, measurements[, extra pose factors]), each solved as its own graph.

    With ``config.correlated_errors`` other than "none", each sequence is solved twice: first with independent
    factors (robust, as configured), whose inliers give the drive's error persistence
    (:func:`fusion.error_model.estimate_correlated_errors`); then again on those inliers with that persistence
    modelled (:func:`fuse_correlated`)."""
    if config.correlated_errors == "none":
        return _fuse_independent(sequences, config)
    return [fuse_correlated(sequence, config) for sequence in sequences]


def _fuse_independent(sequences: list[tuple], config: GraphConfig, marginals: bool = True) -> list[FusionResult]:
    """Sequences solved in one graph and one call with independent factors; the poses of sequence k get keys
    X(offset_k + i); ``marginals=False`` leaves the covariances NaN (a first solve needs the poses only). Sequences share no factor, so each result equals its own solution (GNC, whose schedule runs
    over the whole graph, solves each sequence on its own for that reason)."""
    if config.robust_kernel == "gnc" and len(sequences) > 1:
        return [_fuse_independent([sequence], config, marginals)[0] for sequence in sequences]
    graph = gtsam.NonlinearFactorGraph()
    initial = gtsam.Values()
    odometry_factor_indices: list[int] = []
    offsets, offset = [], 0
    tracks: list[tuple[GpsTrack, int]] = []
    for k, sequence in enumerate(sequences):
        relative, measured = sequence[0], sequence[1]
        extra = sequence[2] if len(sequence) > 2 else []
        gps = sequence[3] if len(sequence) > 3 else None
        n = len(relative) + 1
        if not measured and (gps is None or len(gps.frames) < 2):
            raise ValueError(f"fuse: no measurements or GPS track to anchor the trajectory (sequence {k})")
        offsets.append(offset)
        odometry_factor_indices.extend(add_odometry(graph, relative, config, offset))
        # Measurements: a pose factor each, robust against wrong registrations.
        for i, (pose, cov_world) in measured.items():
            graph.add(measurement_factor(offset + i, pose, cov_world, config))
        for i, pose, cov_world in extra:
            graph.add(measurement_factor(offset + i, pose, cov_world, config))
        # Initial guess: the odometry chain, aligned to the measurements (or the GPS track).
        chain = compose_relative(np.zeros(3), relative)
        if len(measured) >= 2 or gps is None:
            frames = np.array(sorted(measured))
            target = np.stack([measured[i][0][:2] for i in frames])
        else:
            frames, target = gps.frames, gps.positions_m
        theta, t = align_se2(chain[frames, :2], target)
        c, s = np.cos(theta), np.sin(theta)
        guess = np.stack([c * chain[:, 0] - s * chain[:, 1] + t[0], s * chain[:, 0] + c * chain[:, 1] + t[1], chain[:, 2] + theta], 1)
        for i, (x, y, yaw) in enumerate(guess):
            initial.insert(X(offset + i), gtsam.Pose2(x, y, yaw))
        if gps is not None:
            _, chain_factors = add_gps_track(graph, initial, gps, guess, config, offset)
            odometry_factor_indices.extend(chain_factors)
            tracks.append((gps, offset))
        offset += n
    if config.robust_kernel == "gnc":
        result = _optimize_gnc(graph, initial, odometry_factor_indices, config.gnc_step)
    else:
        result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    solved = gtsam.Marginals(graph, result) if marginals else None
    out = []
    for sequence, start in zip(sequences, offsets):
        n = len(sequence[0]) + 1
        gps = sequence[3] if len(sequence) > 3 else None
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(start + i)) for i in range(n))])
        covs = (
            np.stack([_to_world(solved.marginalCovariance(X(start + i)), poses[i, 2]) for i in range(n)])
            if solved is not None
            else np.full((n, 3, 3), np.nan)
        )
        gps_keep = None if gps is None else gps_fix_inliers(result, gps, config, start)
        out.append(FusionResult(poses, covs, gps_inliers=gps_keep))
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


def map_offset_figures(result: FusionResult) -> dict[str, float]:
    """The map's estimated georeference error as flat ``metrics.json`` figures (none when it was not estimated)."""
    if result.map_offset is None:
        return {}
    m = result.map_offset
    return {
        "map_offset_east_m": float(m.offset_m[0]),
        "map_offset_north_m": float(m.offset_m[1]),
        "map_offset_sd_east_m": float(np.sqrt(m.covariance_m2[0, 0])),
        "map_offset_sd_north_m": float(np.sqrt(m.covariance_m2[1, 1])),
    }


def gps_odometry_poses(relative: np.ndarray, gps_poses: np.ndarray, config: GraphConfig) -> np.ndarray:
    """The usual alternative without a satellite: a GPS/compass prior factor on every pose, with odometry -> (N, 3)."""
    cov = config.gps_covariance()
    return fuse(relative, {i: (p, cov) for i, p in enumerate(gps_poses)}, dataclasses.replace(config, correlated_errors="none")).poses


#: A frame's along-road position counts as resolved by the registrations where its fused standard deviation along
#: the road is at most this share of what the GPS and odometry alone give (its variance at least 4x smaller).
RESOLVED_SD_RATIO = 0.5


def along_road_sd_m(covariances: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) standard deviation along each pose's heading of (N, 3, 3) world covariances."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    var = c * c * covariances[:, 0, 0] + 2 * c * s * covariances[:, 0, 1] + s * s * covariances[:, 1, 1]
    return np.sqrt(np.maximum(var, 0.0))


def along_road_resolved(fused: FusionResult, relative: np.ndarray, gps: GpsTrack, config: GraphConfig) -> np.ndarray:
    """(N,) bool: whether the registrations pinned each frame along the road, beyond what the GPS track and the
    odometry alone do (:data:`RESOLVED_SD_RATIO`). Where they did not, the fused position along the road is the
    GPS's: a short straight drive whose registrations disagree cannot say where along the road it is."""
    alone = fuse(relative, {}, dataclasses.replace(config, correlated_errors="none"), gps=gps)
    yaw = fused.poses[:, 2]
    return along_road_sd_m(fused.covariances, yaw) <= RESOLVED_SD_RATIO * along_road_sd_m(alone.covariances, yaw)


INLIER_CHI2_3DOF = 11.345  # 99 % quantile of chi-square with 3 degrees of freedom


def inlier_frames(poses: np.ndarray, measured: dict[int, tuple[np.ndarray, np.ndarray]]) -> list[int]:
    """The measured frames whose measurement lies inside the 99 % region of its own covariance about ``poses``."""
    if not measured:
        return []
    frames = np.array(list(measured), dtype=int)
    z = np.array([measured[i][0] for i in frames], dtype=np.float64)
    cov = np.array([measured[i][1] for i in frames], dtype=np.float64)
    d = z - poses[frames]
    d[:, 2] = wrap_angle_rad(d[:, 2])
    d2 = np.einsum("ki,ki->k", d, np.linalg.solve(cov, d[:, :, None])[:, :, 0])
    return sorted(int(i) for i in frames[d2 <= INLIER_CHI2_3DOF])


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
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, measured: dict, frames: list[int], corr: CorrelatedErrors, offset: int = 0
) -> None:
    """Measurement factors on inlier ``frames`` through Gauss-Markov translation bias states.

    Measurement k (frame i) reads X_i = V_k o z_i: the pose is the measurement moved by a world-frame translation
    V_k (a BetweenFactorPose2 from V_k to X_i with the white part of the covariance). Along and across the road the
    slow part of the error is V_k, a stationary AR(1) over the measured frames (coefficient rho^gap), variances at
    the estimated scale (never below the stated ones). Its density
    p(v_1) prod_k N(v_k+1 - a_k v_k; 0, (1 - a_k^2) P) is exactly a sum of native factors: a between factor
    per pair with variance (1 - a^2) P / a, and a prior on each state with information 1 / ((1 + a_k-1) P) -
    a_k / ((1 + a_k) P) (1 / P and the edge terms at the ends), all non-negative. Yaw keeps no state: its
    persistence inflates the white yaw variance instead. Keys: X(offset + i), B(offset + k)."""
    f = np.asarray(corr.slow_share, dtype=np.float64)
    rho = np.asarray(corr.rho, dtype=np.float64)
    scale = np.maximum(1.0, np.asarray(corr.variance_scale, dtype=np.float64))  # never tighter than stated
    white = np.array([np.sqrt(scale[0] * (1.0 - f[0])), np.sqrt(scale[1] * (1.0 - f[1])), np.sqrt(corr.inflation()[2])])
    for k, i in enumerate(frames):
        z, cov = measured[i]
        sd = road_frame_sigmas(z, cov) * np.sqrt(scale)
        body = _to_body(_scaled_in_road_frame(cov, float(z[2]), white), float(z[2]))
        graph.add(gtsam.BetweenFactorPose2(B(offset + k), X(offset + i), gtsam.Pose2(*z), gtsam.noiseModel.Gaussian.Covariance(body)))
        initial.insert(B(offset + k), gtsam.Pose2(0.0, 0.0, 0.0))
        a_prev = rho[:2] ** (i - frames[k - 1]) if k > 0 else None
        a_next = rho[:2] ** (frames[k + 1] - i) if k + 1 < len(frames) else None
        info = np.ones(2) if a_prev is None else 1.0 / (1.0 + a_prev)
        if a_next is not None:
            info = info - a_next / (1.0 + a_next)
            linked = (a_next > 1e-6) & (f[:2] > 0)
            if np.any(linked):
                share = np.where(linked, f[:2] * (1.0 - a_next**2) / np.maximum(a_next, 1e-6), 1e6)
                between = _bias_covariance(sd, float(z[2]), share)
                graph.add(gtsam.BetweenFactorPose2(B(offset + k), B(offset + k + 1), gtsam.Pose2(0.0, 0.0, 0.0), between))
        share = f[:2] / np.maximum(info, 1e-9)
        prior = _bias_covariance(sd, float(z[2]), np.maximum(share, 1e-12))
        graph.add(gtsam.PriorFactorPose2(B(offset + k), gtsam.Pose2(0.0, 0.0, 0.0), prior))


def fuse_correlated(sequence: tuple, config: GraphConfig) -> FusionResult:
    """One sequence (relative poses, measurements[, extra pose factors[, GPS track]]) fused with its registrations'
    shared errors modelled: a first independent solve picks the inliers and the drive's error persistence is
    estimated from them; the final solve keeps the inliers only, through bias states or inflated covariances and
    the map's offset state (``config``)."""
    return fuse_joint([sequence], config)[0]


@dataclass(frozen=True)
class _FirstSolve:
    """A sequence's first, independent solve: what the final one keeps of it."""

    result: FusionResult
    frames: list[int]  # the inlier measured frames
    correlation: CorrelatedErrors | None  # None: too few inliers to estimate it


def _first_solve(sequence: tuple, config: GraphConfig) -> _FirstSolve:
    relative, measured = sequence[0], sequence[1]
    first = _fuse_independent([sequence], config, marginals=False)[0]
    frames = inlier_frames(first.poses, measured)
    if len(frames) < 3:  # the first solve is the result: its covariances are needed after all
        return _FirstSolve(_fuse_independent([sequence], config)[0], frames, None)
    corr = estimate_correlated_errors(relative, measured, frames, config.correlation_max_lag, config.odometry_noise)
    return _FirstSolve(first, frames, corr)


def _add_map_offset_state(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, config: GraphConfig) -> None:
    """M(0): the translation every registration against the map shares (its georeference error, negated)."""
    var = config.map_offset_sigma_m**2
    graph.add(
        gtsam.PriorFactorPose2(M(0), gtsam.Pose2(), gtsam.noiseModel.Diagonal.Variances(np.array([var, var, BIAS_ROTATION_VARIANCE])))
    )
    initial.insert(M(0), gtsam.Pose2())


def _add_final_sequence(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, sequence: tuple, first: _FirstSolve, config: GraphConfig, offset: int
) -> GpsTrack | None:
    """A sequence's factors in the final solve, its poses at keys X(offset + i): odometry, the inlier
    registrations (through bias states, or inflated and through the map offset M(0)), extra pose factors, and
    the GPS fixes the first solve kept. -> the GPS track added (None: none)."""
    relative, measured = sequence[0], sequence[1]
    extra = sequence[2] if len(sequence) > 2 else []
    gps = sequence[3] if len(sequence) > 3 else None
    add_odometry(graph, relative, config, offset)
    for i, pose in enumerate(first.result.poses):
        initial.insert(X(offset + i), gtsam.Pose2(*pose))
    corr = first.correlation
    if config.correlated_errors == "bias-states":
        _add_bias_states(graph, initial, measured, first.frames, corr, offset)
    else:
        scale = np.sqrt(_inflation(corr, len(first.frames)))
        for i in first.frames:  # X_i = M o z_i: the pose is the registration moved by the map's offset
            z, cov = measured[i]
            body = _to_body(_scaled_in_road_frame(cov, float(z[2]), scale), float(z[2]))
            graph.add(gtsam.BetweenFactorPose2(M(0), X(offset + i), gtsam.Pose2(*z), gtsam.noiseModel.Gaussian.Covariance(body)))
    plain = dataclasses.replace(config, robust_kernel="none")
    for i, pose, cov_world in extra:
        graph.add(measurement_factor(offset + i, pose, cov_world, plain if config.robust_kernel == "gnc" else config))
    inliers = first.result.gps_inliers
    if gps is None or inliers is None or np.count_nonzero(inliers) < 2:
        return None
    kept = gps.subset(inliers)  # the fixes the first solve kept (a multipath jump is left out)
    add_gps_track(graph, initial, kept, first.result.poses, config, offset)
    return kept


def _inflation(corr: CorrelatedErrors | None, kept: int) -> np.ndarray:
    """(3,) the variance factor of each kept registration's factor: the persistence the drive's structure function
    gave, or, where too few pairs of kept registrations were there to estimate it (``corr.pairs`` 0), the cautious
    answer: they share their error wholly, and ``kept`` of them weigh as one."""
    if corr is None:
        return np.ones(3)
    if corr.pairs == 0:
        return np.full(3, float(max(kept, 1)))
    return corr.inflation()


@dataclass(frozen=True)
class MapOffset:
    """The estimated georeference error of the map the registrations were made against (east, north metres:
    what the map states minus the truth), shared by every drive fused against it."""

    offset_m: np.ndarray  # (2,)
    covariance_m2: np.ndarray  # (2, 2)


def fuse_joint(sequences: list[tuple], config: GraphConfig) -> list[FusionResult]:
    """Several drives registered against one map, fused in one graph: each drive is first solved on its own (its
    inliers and error persistence, as :func:`fuse_correlated`), then all in one final solve that shares one map
    offset state, so what one drive's GPS says of the map's georeference holds for the others. A drive with fewer
    than three inlier registrations keeps its first solve (the offset cannot be told from it)."""
    if config.correlated_errors == "none":
        raise ValueError("fuse_joint: the drives share the map offset state of correlated_errors inflate or bias-states; got none")
    firsts = [_first_solve(sequence, config) for sequence in sequences]
    joined = [k for k, f in enumerate(firsts) if f.correlation is not None]
    out: list[FusionResult] = [f.result for f in firsts]
    if not joined:
        return out
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    shared = config.correlated_errors == "inflate"
    if shared:
        _add_map_offset_state(graph, initial, config)
    offsets, kept, offset = {}, {}, 0
    for k in joined:
        offsets[k] = offset
        kept[k] = _add_final_sequence(graph, initial, sequences[k], firsts[k], config, offset)
        offset += len(sequences[k][0]) + 1
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    marginals = gtsam.Marginals(graph, result)
    map_offset = None
    if shared:
        m = result.atPose2(M(0))
        map_offset = MapOffset(-np.array([m.x(), m.y()]), np.asarray(marginals.marginalCovariance(M(0)))[:2, :2])
    for k in joined:
        n, start = len(sequences[k][0]) + 1, offsets[k]
        poses = np.array([[p.x(), p.y(), p.theta()] for p in (result.atPose2(X(start + i)) for i in range(n))])
        covs = np.stack([_to_world(marginals.marginalCovariance(X(start + i)), poses[i, 2]) for i in range(n)])
        gps_keep = firsts[k].result.gps_inliers if kept[k] is not None else None
        out[k] = FusionResult(poses, covs, firsts[k].correlation, tuple(firsts[k].frames), gps_keep, map_offset)
    return out


GNC_INLIER_PROBABILITY = 0.99  # a measurement factor counts as inlier below this chi-square quantile (3 DoF)


def _optimize_gnc(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, odometry_factors: list[int], step: float) -> gtsam.Values:
    """Graduated non-convexity with the truncated-least-squares loss; the odometry factors (their indices in the
    graph) are known inliers. Measurement factors GNC rules out get weight zero. ``step``: its schedule's factor."""
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    params.setLambdaStep(step)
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
