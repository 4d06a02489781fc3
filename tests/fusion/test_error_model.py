"""Registration errors shared from frame to frame: their estimate from a drive, and the graph that models them."""

import dataclasses

import gtsam
import numpy as np
import pytest

from fusion.error_model import CorrelatedErrors, estimate_correlated_errors
from fusion.graph import GraphConfig, _add_bias_states, fuse
from fusion.metrics import ellipse95_coverage, nees
from fusion.odometry import OdometryNoise, relative_poses
from sequences.noise import ar1_series


def _drive(n: int = 1200, seed: int = 0) -> np.ndarray:
    """(n, 3) a drive of straights and turns at 1 m a frame."""
    rng = np.random.default_rng(seed)
    yaw_rate = np.repeat(rng.choice([0.0, 0.0, 0.03, -0.03], n // 60 + 1), 60)[:n]
    yaw = np.cumsum(yaw_rate)
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], axis=1), axis=0)
    return np.column_stack([xy, yaw])


def _measure(gt: np.ndarray, sigmas: tuple[float, float, float], rhos: tuple[float, float, float], seed: int):
    """Measurements of ``gt`` with AR(1) errors along, across (m) and in yaw (rad); each states its marginal."""
    rng = np.random.default_rng(seed)
    errors = np.stack([ar1_series(len(gt), s, r, rng) for s, r in zip(sigmas, rhos)], axis=1)
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    z = gt.copy()
    z[:, 0] += c * errors[:, 0] - s * errors[:, 1]
    z[:, 1] += s * errors[:, 0] + c * errors[:, 1]
    z[:, 2] += errors[:, 2]
    measured = {}
    for i in range(len(gt)):
        R = np.array([[c[i], -s[i], 0.0], [s[i], c[i], 0.0], [0.0, 0.0, 1.0]])
        measured[i] = (z[i], R @ np.diag(np.square(sigmas)) @ R.T)
    return measured


def _noisy_odometry(gt: np.ndarray, noise: OdometryNoise, seed: int) -> np.ndarray:
    """(n - 1, 3) relative poses of ``gt`` with the noise ``noise`` states (an honest odometry)."""
    rng = np.random.default_rng(seed)
    rel = relative_poses(gt)
    for k, (dx, dy, dyaw) in enumerate(rel):
        rel[k] += rng.normal(0.0, np.sqrt(np.diag(noise.covariance(float(np.hypot(dx, dy)), float(dyaw)))))
    return rel


def test_the_inflation_is_the_variance_of_a_mean_of_correlated_samples():
    c = CorrelatedErrors(slow_share=(0.5, 0.0, 1.0), rho=(0.8, 0.9, 0.0))
    assert c.inflation() == pytest.approx([0.5 + 0.5 * 1.8 / 0.2, 1.0, 1.0])
    # Against the variance of the mean of n AR(1) samples, n large: sum over lags of rho^|k| -> (1 + rho) / (1 - rho).
    n, rho = 4000, 0.8
    lags = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    assert (rho**lags).sum() / n == pytest.approx(CorrelatedErrors((1.0,) * 3, (rho,) * 3).inflation()[0], rel=0.01)


@pytest.mark.parametrize(("rhos", "slow"), [((0.95, 0.85, 0.9), True), ((0.0, 0.0, 0.0), False)])
def test_the_persistence_is_estimated_from_the_drive_itself(rhos, slow):
    gt = _drive()
    noise = OdometryNoise()
    rel = _noisy_odometry(gt, noise, seed=1)
    measured = _measure(gt, (3.0, 0.7, np.deg2rad(0.5)), rhos, seed=2)
    est = estimate_correlated_errors(rel, measured, sorted(measured), max_lag=40, odometry_noise=noise)
    if slow:
        assert est.rho == pytest.approx(rhos, abs=0.08)
        assert min(est.slow_share) >= 0.8
    else:
        assert max(np.asarray(est.slow_share) * np.asarray(est.inflation())) < 2.0  # near-independent errors stay near 1


def test_the_bias_state_factors_are_the_exact_gauss_markov_density():
    """Along the road the bias states' factors sum to the information matrix of a stationary AR(1) sampled at the
    measured frames (gaps included): P rho^|t_j - t_k| inverted."""
    frames = [0, 1, 2, 5, 6, 9]
    sd_along, f, rho = 2.0, 0.9, 0.8
    measured = {i: (np.array([float(i), 0.0, 0.0]), np.diag([sd_along**2, 0.5**2, 1e-4])) for i in frames}
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    _add_bias_states(graph, initial, measured, frames, CorrelatedErrors((f, f, 0.0), (rho, rho, 0.0)))
    for i in frames:
        initial.insert(gtsam.symbol_shorthand.X(i), gtsam.Pose2(float(i), 0.0, 0.0))
    bias_keys = [gtsam.symbol_shorthand.B(k) for k in range(len(frames))]
    only_bias = gtsam.NonlinearFactorGraph()
    for j in range(graph.size()):
        if all(key in bias_keys for key in graph.at(j).keys()):
            only_bias.add(graph.at(j))
    ordering = gtsam.Ordering()
    for key in bias_keys:
        ordering.push_back(key)
    info, _ = only_bias.linearize(initial).hessian(ordering)
    along = info[0::3, 0::3]  # each bias state is (x, y, theta); heading 0: x is along the road
    t = np.array(frames, dtype=float)
    expected = np.linalg.inv(f * sd_along**2 * rho ** np.abs(t[:, None] - t[None, :]))
    assert along == pytest.approx(expected, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("mode", [pytest.param("bias-states", marks=pytest.mark.slow), "inflate"])
def test_shared_errors_modelled_make_the_fused_covariances_honest(mode):
    gt = _drive(n=900, seed=3)
    noise = OdometryNoise()
    rel = _noisy_odometry(gt, noise, seed=4)
    measured = _measure(gt, (3.0, 0.6, np.deg2rad(0.4)), (0.96, 0.9, 0.9), seed=5)
    config = GraphConfig(robust_kernel="cauchy")
    independent = fuse(rel, measured, dataclasses.replace(config, correlated_errors="none"))
    modelled = fuse(rel, measured, dataclasses.replace(config, correlated_errors=mode))
    before = float(np.mean(nees(independent.poses, independent.covariances, gt)))
    after = float(np.mean(nees(modelled.poses, modelled.covariances, gt)))
    assert before > 10.0  # independent factors count the same evidence again and again
    assert 1.0 < after < 5.0
    assert ellipse95_coverage(modelled.poses, modelled.covariances, gt) >= 0.85
    assert modelled.correlation is not None and modelled.correlation.rho[0] > 0.9
