import numpy as np
import pytest

from fusion.measurement import MeasurementRules, measurement_from_registration
from localizer.correlation import CorrelationGrid
from localizer.registration import Registration
from sequences.geometry import PlanarPose


def _registration(similarity: np.ndarray, mpp: float = 0.5) -> Registration:
    h, w = similarity.shape
    grid = CorrelationGrid((h, w), h // 2, w // 2, mpp)
    pose = PlanarPose(100.0, 200.0, 0.3)
    return Registration(0, similarity.astype(np.float32), grid, (100.0, 200.0), pose, 0.3, pose, pose)


def _ridge(h: int, w: int, along_rad: float, sigma_along: float, sigma_across: float, centre=(0.0, 0.0), mpp=0.5):
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    east = (cols - w // 2) * mpp - centre[0]
    north = -(rows - h // 2) * mpp - centre[1]
    u = np.cos(along_rad) * east + np.sin(along_rad) * north
    v = -np.sin(along_rad) * east + np.cos(along_rad) * north
    return np.exp(-0.5 * ((u / sigma_along) ** 2 + (v / sigma_across) ** 2))


def test_covariance_is_elongated_along_the_ridge_and_centred_on_it():
    along = np.deg2rad(30)
    sim = 0.5 + 0.4 * _ridge(61, 61, along, 4.0, 0.7, centre=(1.0, -2.0))
    m = measurement_from_registration(_registration(sim), 12.5, MeasurementRules(temperature=0.02, mode_radius_m=10))
    assert (m.x_m, m.y_m) == (pytest.approx(101.0, abs=0.2), pytest.approx(198.0, abs=0.2))
    vals, vecs = np.linalg.eigh(m.cov[:2, :2])
    assert vals[1] > 5 * vals[0]
    major = vecs[:, 1]
    assert abs(abs(np.cos(along) * major[0] + np.sin(along) * major[1]) - 1) < 0.02
    assert m.cov[2, 2] == pytest.approx(np.deg2rad(1.0) ** 2) and m.inlier and m.t_s == 12.5


def test_two_equal_peaks_make_an_outlier_and_one_sharp_peak_an_inlier():
    rules = MeasurementRules(temperature=0.02, mode_radius_m=3.0)
    one = 0.3 + 0.6 * _ridge(61, 61, 0.0, 0.8, 0.8)
    two = np.maximum(one, 0.3 + 0.6 * _ridge(61, 61, 0.0, 0.8, 0.8, centre=(10.0, 0.0)))
    good, bad = measurement_from_registration(_registration(one), 0, rules), measurement_from_registration(_registration(two), 0, rules)
    assert good.inlier and good.peak_ratio > 100
    assert not bad.inlier and bad.peak_ratio == pytest.approx(1.0, rel=0.05)
    flat = measurement_from_registration(_registration(np.full((61, 61), 0.4)), 0, rules)
    assert not flat.inlier and flat.entropy > 0.99


def test_the_heading_lever_couples_position_and_heading_so_the_graph_corrects_the_position():
    import gtsam  # noqa: F401  (the graph below is GTSAM's)

    from fusion.graph import GraphConfig, fuse
    from fusion.measurement import with_heading_coupling

    sim = 0.3 + 0.6 * _ridge(61, 61, 0.0, 0.8, 0.8, centre=(1.0, -2.0))
    yaw_sigma, lever = np.deg2rad(2.0), 15.0
    plain = measurement_from_registration(_registration(sim), 0, MeasurementRules(yaw_sigma_rad=yaw_sigma))
    coupled = measurement_from_registration(_registration(sim), 0, MeasurementRules(yaw_sigma_rad=yaw_sigma, heading_lever_m=lever))
    assert (coupled.x_m, coupled.y_m, coupled.yaw_rad) == (plain.x_m, plain.y_m, plain.yaw_rad)
    # Given the heading, the position's covariance is the map's own again (the Schur complement).
    c = coupled.cov
    conditional = c[:2, :2] - np.outer(c[:2, 2], c[2, :2]) / c[2, 2]
    np.testing.assert_allclose(conditional, plain.cov[:2, :2], atol=1e-12)
    # The coupling lies across the heading (0.3 rad): a heading error moves the position sideways only.
    across = np.array([-np.sin(0.3), np.cos(0.3)])
    np.testing.assert_allclose(c[:2, 2], -lever * across * yaw_sigma**2, atol=1e-15)
    np.testing.assert_allclose(with_heading_coupling(plain.cov, 0.3, 0.0), plain.cov)
    # A factor graph that settles on a heading 1 deg off the measured one (a strong compass factor) moves the
    # position by -lever * 1 deg across the heading; without the coupling it leaves it where the map put it.
    delta = np.deg2rad(1.0)
    compass = (0, np.array([plain.x_m, plain.y_m, 0.3 + delta]), np.diag([1e6, 1e6, 1e-10]))
    fused = {}
    for name, m in (("plain", plain), ("coupled", coupled)):
        measured = {0: (np.array([m.x_m, m.y_m, m.yaw_rad]), m.cov)}
        fused[name] = fuse(np.zeros((0, 3)), measured, GraphConfig(robust_kernel="none"), extra=[compass]).poses[0]
    np.testing.assert_allclose(fused["plain"][:2], [plain.x_m, plain.y_m], atol=1e-3)
    expected = np.array([plain.x_m, plain.y_m]) - lever * delta * across
    np.testing.assert_allclose(fused["coupled"][:2], expected, atol=5e-3)
    assert fused["coupled"][2] == pytest.approx(0.3 + delta, abs=1e-6)
