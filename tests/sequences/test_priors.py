import numpy as np
import pytest

from sequences.geometry import wrap_angle_rad
from sequences.priors import GpsNoiseModel, UniformPriorModel, gps_prior, uniform_prior


def _straight_drive(n: int = 3000, yaw: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * 0.1
    gt = np.stack([9.0 * t * np.cos(yaw), 9.0 * t * np.sin(yaw), np.full(n, yaw)], axis=1)
    return gt, t


def test_uniform_prior_stays_in_its_box_along_the_heading():
    gt, _ = _straight_drive()
    prior = uniform_prior(gt, UniformPriorModel(20.0, 5.0, 10.0), np.random.default_rng(0))
    d = prior[:, :2] - gt[:, :2]
    yaw = gt[:, 2]
    lon = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw)
    lat = -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
    assert np.abs(lon).max() <= 20.0 and np.abs(lon).max() > 19.0
    assert np.abs(lat).max() <= 5.0 and np.abs(lat).max() > 4.5
    dyaw = np.rad2deg(wrap_angle_rad(prior[:, 2] - yaw))
    assert np.abs(dyaw).max() <= 10.0 and abs(np.mean(dyaw)) < 1.0


def test_gps_prior_is_correlated_in_time_and_seeded():
    gt, t = _straight_drive()
    model = GpsNoiseModel(jump_rate_hz=0.0)
    err = gps_prior(gt, t, model, np.random.default_rng(1))[:, :2] - gt[:, :2]
    # Consecutive errors are strongly correlated (a wandering bias), unlike white noise.
    corr = np.corrcoef(err[1:, 0], err[:-1, 0])[0, 1]
    assert corr > 0.7
    assert 1.0 < np.std(err) < 5.0
    again = gps_prior(gt, t, model, np.random.default_rng(1))[:, :2] - gt[:, :2]
    np.testing.assert_array_equal(err, again)


def test_gps_jumps_happen_at_their_rate():
    gt, t = _straight_drive(6000)
    calm = gps_prior(gt, t, GpsNoiseModel(jump_rate_hz=0.0), np.random.default_rng(2))
    jumpy = gps_prior(gt, t, GpsNoiseModel(jump_rate_hz=0.05), np.random.default_rng(2))
    big_calm = np.mean(np.hypot(*(calm[:, :2] - gt[:, :2]).T) > 10)
    big_jumpy = np.mean(np.hypot(*(jumpy[:, :2] - gt[:, :2]).T) > 10)
    assert big_jumpy > big_calm + 0.05


def test_a_bounded_gps_shortens_only_the_errors_beyond_its_bound():
    gt, t = _straight_drive(6000)
    free = gps_prior(gt, t, GpsNoiseModel(jump_rate_hz=0.05), np.random.default_rng(3))
    bounded = gps_prior(gt, t, GpsNoiseModel(jump_rate_hz=0.05, max_error_m=4.9), np.random.default_rng(3))
    e_free, e_bounded = free[:, :2] - gt[:, :2], bounded[:, :2] - gt[:, :2]
    r_free, r_bounded = np.hypot(*e_free.T), np.hypot(*e_bounded.T)
    long = r_free > 4.9
    assert 0.05 < long.mean() < 0.9  # the bound has work to do
    assert r_bounded.max() <= 4.9 + 1e-9
    np.testing.assert_allclose(r_bounded[long], 4.9)
    # The same draws: short errors and headings untouched, long ones keep their direction.
    np.testing.assert_array_equal(bounded[~long], free[~long])
    np.testing.assert_array_equal(bounded[:, 2], free[:, 2])
    np.testing.assert_allclose(e_bounded[long] * r_free[long, None] / 4.9, e_free[long], atol=1e-9)
    with pytest.raises(ValueError, match="max_error_m"):
        GpsNoiseModel(max_error_m=0.0)
