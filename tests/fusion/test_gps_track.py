"""The GPS track in the graph (Gauss-Markov bias states), the map's offset state, and the along-road resolution flag."""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G

from fusion.graph import GpsTrack, GraphConfig, _gauss_markov_chain, along_road_resolved, fuse


def _straight_drive(n: int, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) ground truth east along y = 0, and its exact (N - 1, 3) relative poses."""
    gt = np.stack([step_m * np.arange(n), np.zeros(n), np.zeros(n)], axis=1)
    return gt, np.tile([step_m, 0.0, 0.0], (n - 1, 1))


def test_gauss_markov_chain_has_the_ar1_covariance():
    """Three states at uneven gaps: the chain's factors alone give exactly P a^|t_i - t_j| between them."""
    P, tau, times = 4.0, 10.0, np.array([0.0, 3.0, 10.0])
    a = np.exp(-np.diff(times) / tau)
    graph = gtsam.NonlinearFactorGraph()
    keys = [G(k) for k in range(3)]
    _gauss_markov_chain(graph, keys, a, P)
    values = gtsam.Values()
    for key in keys:
        values.insert(key, gtsam.Pose2())
    joint = gtsam.Marginals(graph, values).jointMarginalCovariance(gtsam.KeyVector(keys)).fullMatrix()
    x = joint[0::3, 0::3]  # the x components of the three states
    expected = P * np.exp(-np.abs(times[:, None] - times[None, :]) / tau)
    np.testing.assert_allclose(x, expected, rtol=1e-6)


def test_a_gps_track_does_not_average_its_wandering_bias_away():
    gt, relative = _straight_drive(40)
    rng = np.random.default_rng(0)
    times = 0.1 * np.arange(40)
    fixes = gt[:, :2] + np.array([1.5, -1.0]) + rng.normal(0, 0.6, (40, 2))  # one bias for the whole short drive
    config = GraphConfig(robust_kernel="none", correlated_errors="none")
    wandering = fuse(relative, {}, config, gps=GpsTrack(np.arange(40), fixes, times))
    sd = np.sqrt(wandering.covariances[20, 0, 0])
    assert 2.3 < sd < 2.6  # about the bias's 2.5 m: 40 fixes in 4 s share it
    white = fuse(relative, {i: (np.array([*fixes[i], 0.0]), np.diag([9.0, 9.0, 1.0])) for i in range(40)}, config)
    assert np.sqrt(white.covariances[20, 0, 0]) < 0.6  # independent 3-m fixes claim 3 / sqrt(40)
    assert wandering.gps_inliers is not None and wandering.gps_inliers.all()


def test_a_gps_jump_is_left_out_where_the_registrations_disagree_with_it():
    gt, relative = _straight_drive(60)
    times = 0.1 * np.arange(60)
    fixes = gt[:, :2].copy()
    fixes[30:36] += np.array([0.0, 12.0])  # a multipath jump of 12 m across the road
    cov = np.diag([0.04, 0.04, 1e-4])
    measured = {i: (gt[i].copy(), cov) for i in range(0, 60, 2)}
    result = fuse(relative, measured, GraphConfig(), gps=GpsTrack(np.arange(60), fixes, times))
    assert not result.gps_inliers[30:36].any() and result.gps_inliers[:25].all()
    assert np.abs(result.poses[:, :2] - gt[:, :2]).max() < 0.3


def test_the_map_offset_state_keeps_the_fused_covariance_above_its_sigma():
    """A hundred perfect, tight registrations cannot say where the map itself is: the fused position keeps the
    map's georeference sigma (0.5 m), where independent factors would claim centimetres."""
    gt, relative = _straight_drive(100)
    cov = np.diag([0.01, 0.01, 1e-4])
    measured = {i: (gt[i].copy(), cov) for i in range(100)}
    shared = fuse(relative, measured, GraphConfig(map_offset_sigma_m=0.5))
    sd = np.sqrt(shared.covariances[50, 0, 0])
    assert 0.5 <= sd < 0.52
    independent = fuse(relative, measured, GraphConfig(correlated_errors="none"))
    assert np.sqrt(independent.covariances[50, 0, 0]) < 0.05


def test_frames_are_resolved_along_the_road_only_where_registrations_pin_them():
    gt, relative = _straight_drive(40)
    times = 0.1 * np.arange(40)
    track = GpsTrack(np.arange(40), gt[:, :2] + 1.0, times)
    config = GraphConfig(robust_kernel="none", correlated_errors="none")
    pinned = {i: (gt[i].copy(), np.diag([0.04, 0.04, 1e-4])) for i in range(40)}
    ridge = {i: (gt[i].copy(), np.diag([400.0, 0.04, 1e-4])) for i in range(40)}  # 20 m along the road, 0.2 across
    assert along_road_resolved(fuse(relative, pinned, config, gps=track), relative, track, config).all()
    assert not along_road_resolved(fuse(relative, ridge, config, gps=track), relative, track, config).any()
