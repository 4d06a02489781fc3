"""The GPS track in the graph (Gauss-Markov bias states), the map's offset state, and the along-road resolution flag."""

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G

from fusion.graph import GpsTrack, GraphConfig, _gauss_markov_chain, along_road_resolved, fuse, fuse_joint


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


def _registered_drive(gt: np.ndarray, map_offset_m: np.ndarray, rng: np.random.Generator) -> dict:
    """Registrations against a map whose georeference is off by ``map_offset_m``: each lands where the map says
    the truth is (truth + offset), with 0.2 m of independent scatter."""
    cov = np.diag([0.04, 0.04, 1e-4])
    return {i: (np.array([*(gt[i, :2] + map_offset_m + rng.normal(0, 0.2, 2)), gt[i, 2]]), cov) for i in range(0, len(gt), 2)}


def test_a_drive_without_gps_is_placed_by_the_map_offset_another_drive_through_the_map_measured():
    """Drive A has GPS, drive B none. Alone, B sits where the map says, off by the map's 1.2-m georeference error;
    in one graph A's GPS tells the map's offset, and B moves onto the truth with it."""
    rng = np.random.default_rng(3)
    offset = np.array([1.0, -0.7])
    gt_a, rel_a = _straight_drive(300)
    gt_b = np.stack([np.zeros(200), np.arange(200.0), np.full(200, np.pi / 2)], axis=1)  # a road north
    rel_b = np.tile([1.0, 0.0, 0.0], (199, 1))
    times = 0.1 * np.arange(300)
    track = GpsTrack(np.arange(300), gt_a[:, :2] + rng.normal(0, 0.6, (300, 2)), times)  # white: its mean is the truth
    config = GraphConfig(map_offset_sigma_m=3.0, gps_bias_sigma_m=0.05)  # a survey-grade receiver on drive A
    drive_a = (rel_a, _registered_drive(gt_a, offset, rng), [], track)
    drive_b = (rel_b, _registered_drive(gt_b, offset, rng), [], None)
    alone_b = fuse(rel_b, drive_b[1], config)
    joint_a, joint_b = fuse_joint([drive_a, drive_b], config)
    assert np.abs(np.mean(alone_b.poses[:, :2] - gt_b[:, :2], axis=0) - offset).max() < 0.1  # B alone: the map's error
    assert np.abs(joint_b.poses[:, :2] - gt_b[:, :2]).max() < 0.25
    estimate = joint_a.map_offset
    assert estimate is not None and joint_b.map_offset is estimate  # one state for both drives
    assert np.abs(estimate.offset_m - offset).max() < 0.1
    assert np.sqrt(estimate.covariance_m2[0, 0]) < 0.1  # and it says how well it knows it


def test_two_drives_know_the_shared_offset_better_than_either_alone():
    """Consumer GPS on both: each drive's bias wanders independently, so two drives average two biases; the
    offset's stated sd shrinks by about sqrt(2) and its error stays inside 3 sd."""
    rng = np.random.default_rng(5)
    offset = np.array([1.0, -0.7])
    config = GraphConfig(map_offset_sigma_m=3.0)
    drives, alone_sd = [], []
    for k in range(2):
        gt, rel = _straight_drive(400)
        gt[:, 1] += 200.0 * k
        times = 0.1 * np.arange(400)
        bias = rng.normal(0, config.gps_bias_sigma_m, 2)  # 40 s: one bias for the drive (tau 60 s)
        track = GpsTrack(np.arange(400), gt[:, :2] + bias + rng.normal(0, 0.6, (400, 2)), times)
        drives.append((rel, _registered_drive(gt, offset, rng), [], track))
        alone = fuse(rel, drives[-1][1], config, gps=track)
        alone_sd.append(np.sqrt(alone.map_offset.covariance_m2[0, 0]))
    joint = fuse_joint(drives, config)[0].map_offset
    sd = np.sqrt(np.diag(joint.covariance_m2))
    assert np.all(sd < 0.8 * min(alone_sd)) and np.all(sd > 0.5 * min(alone_sd))
    assert np.all(np.abs(joint.offset_m - offset) < 3 * sd)


def test_a_few_kept_registrations_whose_persistence_cannot_be_measured_weigh_as_one():
    """Four registrations on one short stretch, too few pairs to measure how their errors persist: the graph
    takes them as sharing their error wholly, so the fused sd is one registration's (0.5 m), not half of it, and
    their common 0.8-m error stays inside the 95 % ellipse."""
    gt, relative = _straight_drive(40)
    cov = np.diag([0.25, 0.25, 1e-4])
    measured = {i: (gt[i] + np.array([0.8, 0.8, 0.0]), cov) for i in (3, 8, 9, 10)}
    result = fuse(relative, measured, GraphConfig(robust_kernel="none"))
    assert result.correlation is not None and result.correlation.pairs == 0 and len(result.inliers) == 4
    assert np.sqrt(result.covariances[9, 0, 0]) > 0.45
    d = result.poses[9, :2] - gt[9, :2]
    assert d @ np.linalg.solve(result.covariances[9, :2, :2], d) < 5.991  # chi-square 2 DoF, 95 %


def test_the_gps_gate_tests_each_fix_at_its_factors_own_sd():
    """Ten fixes in one 1-s bias knot (its time midway, 0.45 s): a fix t seconds from the knot has sd
    sqrt(white^2 + P (1 - exp(-2 t / tau))), by hand; the inlier gate reads that sd, so a fix 1.95 m off its bias state
    at t = 0 (outside the white noise's 99 % region, inside the fix's) is kept, one 2.2 m off is not."""
    from gtsam.symbol_shorthand import X

    from fusion.graph import gps_fix_inliers, gps_fix_sd_m

    config = GraphConfig()
    times = 0.1 * np.arange(10)
    track = GpsTrack(np.arange(10), np.zeros((10, 2)), times)
    since = np.abs(times - 0.45)
    want = np.sqrt(config.gps_white_sigma_m**2 + config.gps_bias_sigma_m**2 * (1 - np.exp(-2 * since / config.gps_bias_tau_s)))
    np.testing.assert_allclose(gps_fix_sd_m(track, config), want, rtol=1e-12)
    assert want[0] > config.gps_white_sigma_m * 1.05  # the drift matters at the knot's ends
    values = gtsam.Values()
    values.insert(G(0), gtsam.Pose2())
    offsets = np.zeros(10)
    offsets[0], offsets[9] = 1.95, 2.2  # the residuals of the first and last fix (0.45 s from the knot)
    for i in range(10):
        values.insert(X(i), gtsam.Pose2(float(offsets[i]), 0.0, 0.0))
    assert 1.95 / config.gps_white_sigma_m > np.sqrt(9.21) > 1.95 / want[0]
    keep = gps_fix_inliers(values, track, config)
    assert keep.tolist() == [True] * 9 + [False]
