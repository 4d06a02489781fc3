"""How registration errors persist from frame to frame, estimated from a drive's own data.

Consecutive registrations share their errors (a stretch of similar road, a compass bias that wanders, the map's
georeference): independent pose factors count the same evidence again and again and the fused covariances come
out several times too small. Here each axis of a registration's error in the road frame (along the heading,
across it, yaw) is modelled as a slow part, a stationary first-order autoregression with frame-to-frame
coefficient ``rho`` holding the share ``slow_share`` of the stated variance, plus white noise.

Both are estimated from the *structure function* of the measurements against the odometry: for frames i and
j = i + L, the measured relative pose (z_i^-1 z_j) minus the odometry's, per axis of frame i, normalised by the
two measurements' stated standard deviations. Differences cancel everything constant (where the odometry chain
starts, the map's offset); what the odometry itself adds over L frames is its own noise model propagated along
the chain (heading errors turning into position errors included), V(L). For the model

    D(L) = E[d_L^2] = 2 s (1 - slow_share * rho^L) + V(L)

in units of the stated variance, ``s`` the ratio of the errors' actual variance to the stated one (a stated
covariance may be conservative: the heading's floor), ``fit_correlated_errors`` fits (s, slow_share, rho) per
axis over L = 1..max_lag, D by a robust mean square (the median of the squares over 0.455, the median of
chi-square with one degree of freedom). An odometry noisier than its model reads as more persistent
registration errors: the correction errs towards caution, and it never makes a factor tighter than stated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.odometry import OdometryNoise, compose_relative
from sequences.geometry import wrap_angle_rad

AXES = ("along", "across", "yaw")
MEDIAN_CHI2_1 = 0.4549  # median of a chi-square variable with one degree of freedom
#: Pairs of frames whose heading differs by more than this are left out: in a turn one frame's along-road error
#: becomes the other's across-road error, and the axes would mix.
MAX_TURN_RAD = float(np.deg2rad(10.0))
MAX_SLOW_SHARE = 0.9  # keep a white part: a factor needs some noise of its own


@dataclass(frozen=True)
class CorrelatedErrors:
    """Per road-frame axis (along, across, yaw): the slow share of a registration's variance and its AR(1)
    coefficient from one frame to the next (0 and 0: independent errors)."""

    slow_share: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rho: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pairs: int = 0  # measurement pairs the estimate rests on
    variance_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # actual over stated variance, per axis

    def inflation(self) -> np.ndarray:
        """(3,) the factor by which each measurement's stated variance is widened, per axis: n consecutive
        measurements are worth as much as n / ((1 - f) + f (1 + rho) / (1 - rho)) independent ones, at the variance
        scale s found; never below 1 (a factor is never made tighter than its measurement states)."""
        f, rho, scale = np.asarray(self.slow_share), np.asarray(self.rho), np.asarray(self.variance_scale)
        return np.maximum(1.0, scale * ((1.0 - f) + f * (1.0 + rho) / (1.0 - rho)))


def relative_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) poses a, b -> b in the frame of a: (x forward, y left, yaw)."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    d = b[..., :2] - a[..., :2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], wrap_angle_rad(b[..., 2] - a[..., 2])], axis=-1)


def road_frame_sigmas(pose: np.ndarray, cov_world: np.ndarray) -> np.ndarray:
    """(3,) standard deviations of a measurement along its heading, across it and in yaw."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    J = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return np.sqrt(np.diag(J @ cov_world @ J.T))


def odometry_lag_variances(relative: np.ndarray, noise: OdometryNoise, max_lag: int) -> np.ndarray:
    """(N, max_lag, 3) variance of the odometry's relative pose from frame i to i + L (L = 1..max_lag), in the
    frame of i (x forward, y left, yaw), by first-order propagation of ``noise`` along the chain; NaN past the end."""
    relative = np.asarray(relative, dtype=np.float64)
    n = len(relative) + 1
    steps = np.zeros((len(relative), 3, 3))
    steps[:, [0, 1, 2], [0, 1, 2]] = noise.sigmas(relative) ** 2
    out = np.full((n, max_lag, 3), np.nan)
    start = np.arange(n - 1)
    cov = steps.copy()  # relative pose i -> i + 1
    pose = relative.copy()  # frame i + L in the frame of i
    for lag in range(1, max_lag + 1):
        ok = start + lag < n
        out[start[ok], lag - 1] = np.diagonal(cov[ok], axis1=1, axis2=2)
        nxt = start + lag
        more = nxt < n - 1
        if not more.any():
            break
        # Compose one more step: T_i,L+1 = T_i,L o step_(i+L); its covariance J1 C J1^T + J2 C_step J2^T.
        c, s = np.cos(pose[more, 2]), np.sin(pose[more, 2])
        st = relative[nxt[more]]
        J1 = np.zeros((more.sum(), 3, 3))
        J1[:, 0, 0] = J1[:, 1, 1] = J1[:, 2, 2] = 1.0
        J1[:, 0, 2] = -s * st[:, 0] - c * st[:, 1]
        J1[:, 1, 2] = c * st[:, 0] - s * st[:, 1]
        J2 = np.zeros((more.sum(), 3, 3))
        J2[:, 0, 0], J2[:, 0, 1], J2[:, 1, 0], J2[:, 1, 1], J2[:, 2, 2] = c, -s, s, c, 1.0
        new_cov = J1 @ cov[more] @ np.transpose(J1, (0, 2, 1)) + J2 @ steps[nxt[more]] @ np.transpose(J2, (0, 2, 1))
        new_pose = np.stack(
            [pose[more, 0] + c * st[:, 0] - s * st[:, 1], pose[more, 1] + s * st[:, 0] + c * st[:, 1], pose[more, 2] + st[:, 2]], axis=1
        )
        start, cov, pose = start[more], new_cov, new_pose
    return out


def _road_diagonal(cov_world: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(K, 3) variances along, across (at headings ``yaw`` (K,)) and in yaw of (K, 3, 3) world covariances."""
    c, s = np.cos(yaw), np.sin(yaw)
    xx, yy, xy = cov_world[:, 0, 0], cov_world[:, 1, 1], cov_world[:, 0, 1]
    along = c * c * xx + 2 * c * s * xy + s * s * yy
    across = s * s * xx - 2 * c * s * xy + c * c * yy
    return np.stack([along, across, cov_world[:, 2, 2]], axis=1)


def structure_function(
    relative: np.ndarray,
    measured: dict[int, tuple[np.ndarray, np.ndarray]],
    frames: list[int],
    max_lag: int,
    odometry_noise: OdometryNoise | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(max_lag, 3) robust mean square of the normalised measurement-minus-odometry relative pose at each lag
    (frames L apart, both measured, the heading turned by less than ``MAX_TURN_RAD`` between them), (max_lag, 3) the odometry's own share of it (its noise model propagated,
    in the same units; zeros without a model) and (max_lag,) the number of pairs at each lag."""
    chain = compose_relative(np.zeros(3), np.asarray(relative, dtype=np.float64))
    lag_var = odometry_lag_variances(relative, odometry_noise, max_lag) if odometry_noise is not None else None
    n = len(chain)
    frames = np.array(sorted(frames), dtype=int)
    present = np.zeros(n, dtype=bool)
    present[frames] = True
    z = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    for i in frames:
        z[i] = measured[i][0]
        cov[i] = measured[i][1]
    out = np.full((max_lag, 3), np.nan)
    odo = np.zeros((max_lag, 3))
    counts = np.zeros(max_lag, dtype=int)
    for lag in range(1, max_lag + 1):
        i = frames[frames + lag < n]
        i = i[present[i + lag]]
        odo_rel = relative_pose(chain[i], chain[i + lag])
        i, odo_rel = i[np.abs(odo_rel[:, 2]) < MAX_TURN_RAD], odo_rel[np.abs(odo_rel[:, 2]) < MAX_TURN_RAD]
        counts[lag - 1] = len(i)
        if len(i) < 20:
            continue
        d = relative_pose(z[i], z[i + lag]) - odo_rel
        d[:, 2] = wrap_angle_rad(d[:, 2])
        var = (_road_diagonal(cov[i], z[i, 2]) + _road_diagonal(cov[i + lag], z[i, 2])) / 2.0
        w = d / np.sqrt(var)
        out[lag - 1] = np.median(w * w, axis=0) / MEDIAN_CHI2_1
        if lag_var is not None:
            odo[lag - 1] = np.median(lag_var[i, lag - 1] / var, axis=0)
    return out, odo, counts


#: Heading errors are fitted over the first lags only: beyond them the odometry's heading drift, whose realisation
#: strays far from its model over a few dozen frames, would read as persistence.
MAX_YAW_LAG = 20
#: The AR(1) coefficients tried; beyond 0.98 (a correlation time of 50 frames) the lags fitted cannot tell them apart.
RHO_GRID = np.linspace(0.005, 0.98, 196)
#: Below this frame-to-frame correlation (slow share times rho) the errors count as independent: the structure
#: function of independent errors fits small spurious shares.
MIN_LAG1_CORRELATION = 0.1


def _fit_axis(lags: np.ndarray, values: np.ndarray, odometry: np.ndarray, counts: np.ndarray) -> tuple[float, float, float]:
    """(variance scale s, slow_share f, rho) of D(L) = 2 s (1 - f rho^L) + V(L), by weighted least squares over a
    grid of rho (for a fixed rho, D - V = a + b rho^L is linear, a = 2 s > 0, -a <= b = -2 s f <= 0). Each lag
    weighs by its relative precision: pairs L apart overlap, so about counts / L of them are independent."""
    weights = np.sqrt(counts / lags) / np.maximum(values, 1e-3)
    target = values - odometry
    best = (np.inf, 1.0, 0.0, 0.0)
    for rho in RHO_GRID:
        A = np.stack([np.ones_like(lags, dtype=np.float64), rho**lags], axis=1)
        (a, b), *_ = np.linalg.lstsq(A * weights[:, None], target * weights, rcond=None)
        a = max(float(a), 1e-6)
        b = float(np.clip(b, -a, 0.0))
        a = max(float(np.sum((target - b * rho**lags) * weights**2) / np.sum(weights**2)), 1e-6)  # refit a for the clipped b
        b = float(np.clip(b, -a, 0.0))
        err = float(np.sum((a + b * rho**lags - target) ** 2 * weights**2))
        if err < best[0]:
            best = (err, a / 2.0, -b / a, rho)
    _, scale, f, rho = best
    if f * rho < MIN_LAG1_CORRELATION:
        level = float(np.sum(target * weights**2) / np.sum(weights**2))  # independent errors: D - V = 2 s
        return max(level / 2.0, 1e-6), 0.0, 0.0
    return scale, min(f, MAX_SLOW_SHARE), rho


def fit_correlated_errors(structure: np.ndarray, odometry: np.ndarray, counts: np.ndarray) -> CorrelatedErrors:
    """(variance scale, slow_share, rho) per axis from a structure function and the odometry's share of it (lags
    1..len); lags without pairs are left out."""
    lags = np.arange(1, len(structure) + 1)
    ok = np.all(np.isfinite(structure), axis=1)
    if ok.sum() < 3:
        return CorrelatedErrors()
    fits = []
    for a in range(3):
        use = ok & (lags <= MAX_YAW_LAG) if a == 2 else ok
        fits.append(_fit_axis(lags[use], structure[use, a], odometry[use, a], counts[use].astype(np.float64)))
    return CorrelatedErrors(tuple(f for _, f, _ in fits), tuple(r for _, _, r in fits), int(counts[ok].sum()), tuple(s for s, _, _ in fits))


def estimate_correlated_errors(
    relative: np.ndarray,
    measured: dict[int, tuple[np.ndarray, np.ndarray]],
    frames: list[int],
    max_lag: int = 40,
    odometry_noise: OdometryNoise | None = None,
) -> CorrelatedErrors:
    """The registrations' error persistence for one drive: the inlier ``frames`` of ``measured`` against the
    drive's odometry (``relative``, (N - 1, 3)) and its noise model."""
    structure, odometry, counts = structure_function(relative, measured, frames, max_lag, odometry_noise)
    return fit_correlated_errors(structure, odometry, counts)
