import json
import math

import numpy as np
import pytest

from fusion.calibration import CALIBRATION_NAME, fit_calibration, load_calibration, mean_nees, save_calibration
from fusion.measurement import MeasurementRules, measurement_from_registration
from localizer.correlation import CorrelationGrid
from localizer.registration import Registration
from sequences.geometry import PlanarPose

MPP = 0.5


def _map_grid(cells: int) -> tuple[CorrelationGrid, np.ndarray, np.ndarray]:
    """A square similarity-map grid of ``cells`` per side, centred, and every cell's east and north offset (m)."""
    rows, cols = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
    grid = CorrelationGrid((cells, cells), cells // 2, cells // 2, MPP)
    east, north = grid.cell_to_offset_m(rows, cols)
    return grid, east, north


def _frames(n: int, sigma_m: float, yaw_sigma_deg: float, seed: int = 0, blob_m: float = 3.0, peak_ncc: float = 0.05):
    """Registrations whose peaks sit at the truth plus N(0, sigma_m^2) error, maps of a fixed blob of ``blob_m``."""
    rng = np.random.default_rng(seed)
    grid, east, north = _map_grid(61)
    regs, truths = [], []
    for k in range(n):
        truth = np.array([10.0 * k, 5.0, 0.1 * k])
        err = rng.normal(0, sigma_m, 2)
        sim = peak_ncc * np.exp(-0.5 * ((east - err[0]) ** 2 + (north - err[1]) ** 2) / blob_m**2)
        yaw = truth[2] + math.radians(rng.normal(0, yaw_sigma_deg))
        prior = PlanarPose(truth[0], truth[1], yaw)
        regs.append(Registration(k, sim.astype(np.float32), grid, (truth[0], truth[1]), prior, yaw, prior, prior))
        truths.append(truth)
    return regs, np.array(truths)


def test_fitted_calibration_brings_the_nees_to_the_number_of_dimensions():
    regs, truths = _frames(80, sigma_m=1.5, yaw_sigma_deg=0.8)
    base = MeasurementRules(temperature=0.002)
    cal = fit_calibration(regs, truths, base)
    assert cal.nees_before > 6  # a low temperature is far too confident for 1.5-m errors
    assert cal.nees_after == pytest.approx(3.0, abs=0.6) and cal.nees_median_after == pytest.approx(2.37, abs=0.6)
    assert cal.nees_after_without_gross == pytest.approx(3.0, abs=0.6) and cal.gross_after <= 2
    assert math.degrees(cal.yaw_sigma_rad) == pytest.approx(0.8, rel=0.25)
    assert cal.temperature > base.temperature and cal.inliers == 80
    # The fitted rules, applied to fresh frames of the same error model, stay calibrated.
    fresh_regs, fresh_truths = _frames(80, sigma_m=1.5, yaw_sigma_deg=0.8, seed=1)
    fresh, _, _ = mean_nees(fresh_regs, fresh_truths, cal.rules(base))
    assert fresh == pytest.approx(3.0, abs=0.8)


@pytest.mark.slow
def test_a_few_gross_failures_do_not_move_the_core_fit_and_the_tail_covers_them():
    regs, truths = _frames(80, sigma_m=1.5, yaw_sigma_deg=0.8)
    clean = fit_calibration(regs, truths)
    for k in range(0, 80, 10):  # 10 % of the frames confidently wrong by 12 m
        truths[k, 0] += 12.0
    dirty = fit_calibration(regs, truths)
    # The clean frames' core covariances hardly change: compare the area of one frame's 1-sigma ellipse.
    area = [np.sqrt(np.linalg.det(measurement_from_registration(regs[1], 0, c.rules()).core_cov[:2, :2])) for c in (clean, dirty)]
    assert area[1] == pytest.approx(area[0], rel=0.35)
    core_only = fit_calibration(regs, truths, tail_bins=0)
    assert core_only.gross_after >= 6 and core_only.nees_after > 5
    assert core_only.nees_after_without_gross == pytest.approx(3.0, abs=0.8)
    # With the tail the calibrated covariance covers them: the mean NEES is the number of dimensions again.
    assert dirty.nees_after == pytest.approx(3.0, abs=0.6) and dirty.gross_after < core_only.gross_after


def test_calibration_is_stored_beside_the_checkpoint_and_a_missing_one_is_named(tmp_path):
    regs, truths = _frames(20, sigma_m=1.0, yaw_sigma_deg=0.5)
    cal = fit_calibration(regs, truths, source="unit test")
    path, _ = save_calibration(tmp_path, cal)
    assert path.name == CALIBRATION_NAME and json.loads(path.read_text())["source"] == "unit test"
    assert load_calibration(tmp_path) == cal
    with pytest.raises(FileNotFoundError, match="calibration.json"):
        load_calibration(tmp_path / "elsewhere")
    (tmp_path / CALIBRATION_NAME).write_text("{not json")
    with pytest.raises(ValueError, match="not a calibration file"):
        load_calibration(tmp_path)


@pytest.mark.slow
def test_the_heading_lever_is_the_median_of_the_right_registrations_own():
    import dataclasses

    regs, truths = _frames(30, sigma_m=1.0, yaw_sigma_deg=0.5)
    assert fit_calibration(regs, truths).heading_lever_m == 0.0  # none measured: position and heading stay independent
    levers = 12.0 + np.linspace(-2, 2, 30)
    regs = [dataclasses.replace(r, heading_lever_m=float(v)) for r, v in zip(regs, levers)]
    for k in range(0, 30, 5):  # wrong registrations (20 m off along the road) with wild levers do not count
        regs[k] = dataclasses.replace(regs[k], heading_lever_m=500.0, pose=PlanarPose(truths[k, 0] + 20.0, truths[k, 1], 0.0))
    cal = fit_calibration(regs, truths)
    right = [v for k, v in enumerate(levers) if k % 5]
    assert cal.heading_lever_m == pytest.approx(float(np.median(right)))
    assert cal.rules().heading_lever_m == cal.heading_lever_m


def test_a_calibration_file_from_before_the_heading_lever_loads_with_none(tmp_path):
    regs, truths = _frames(20, sigma_m=1.0, yaw_sigma_deg=0.5)
    data = json.loads(save_calibration(tmp_path, fit_calibration(regs, truths))[0].read_text())
    del data["heading_lever_m"], data["map_offset_en_m"]
    (tmp_path / CALIBRATION_NAME).write_text(json.dumps(data))
    old = load_calibration(tmp_path)
    assert old.heading_lever_m == 0.0 and old.map_offset_en_m == (0.0, 0.0)


def _offset_frames(n: int, offset_en: tuple[float, float], lever_m: float, seed: int = 0):
    """Registrations whose peaks sit ``offset_en`` off the truth in the world, plus the heading error's share
    across the heading (-lever * error), plus 0.2-m noise; headings all round, each with its lever measured."""
    rng = np.random.default_rng(seed)
    grid, east, north = _map_grid(61)
    regs, truths = [], []
    for k in range(n):
        yaw_true = 2 * math.pi * k / n
        truth = np.array([10.0 * k, 5.0, yaw_true])
        yaw_err = math.radians(rng.normal(0, 1.0))
        across = np.array([-math.sin(yaw_true), math.cos(yaw_true)])
        peak = np.asarray(offset_en) - lever_m * yaw_err * across + rng.normal(0, 0.2, 2)
        sim = 0.3 * np.exp(-0.5 * ((east - peak[0]) ** 2 + (north - peak[1]) ** 2) / 1.5**2)
        yaw = yaw_true + yaw_err
        prior = PlanarPose(truth[0], truth[1], yaw)
        pose = PlanarPose(truth[0] + peak[0], truth[1] + peak[1], yaw)
        regs.append(Registration(k, sim.astype(np.float32), grid, (truth[0], truth[1]), prior, yaw, prior, pose, heading_lever_m=lever_m))
        truths.append(truth)
    return regs, np.array(truths)


@pytest.mark.slow
def test_the_maps_world_offset_is_fitted_with_the_heading_share_removed_and_subtracted():
    import dataclasses

    regs, truths = _offset_frames(80, (0.6, -0.7), lever_m=15.0)
    cal = fit_calibration(regs, truths)
    assert cal.heading_lever_m == pytest.approx(15.0)
    assert cal.map_offset_en_m == (pytest.approx(0.6, abs=0.1), pytest.approx(-0.7, abs=0.1))
    # The calibrated rules move every measurement by exactly the offset, which centres them on the truth.
    without = dataclasses.replace(cal.rules(), map_offset_en_m=(0.0, 0.0))
    errors = {}
    for name, rules in (("without", without), ("with", cal.rules())):
        ms = [measurement_from_registration(reg, 0.0, rules) for reg in regs]
        errors[name] = np.array([(m.x_m - t[0], m.y_m - t[1]) for m, t in zip(ms, truths)])
    np.testing.assert_allclose(errors["without"] - errors["with"], np.tile(cal.map_offset_en_m, (len(regs), 1)), atol=1e-9)
    assert np.abs(np.median(errors["with"], axis=0)).max() < 0.2 < 0.4 < np.abs(np.median(errors["without"], axis=0)).min()
    # Without headings' errors and offsets to see, nothing is fitted.
    assert fit_calibration(*_frames(30, sigma_m=1.0, yaw_sigma_deg=0.5)).map_offset_en_m == (pytest.approx(0.0, abs=0.3),) * 2


def _tail_frames(n: int, seed: int = 0, wrong_every: int = 4):
    """Headings all round; most registrations right (0.5-m errors, one blob), every ``wrong_every``-th one on
    another stretch of road 15 m ahead: its map has a second, almost as high blob at the truth (a low peak ratio)."""
    rng = np.random.default_rng(seed)
    grid, east, north = _map_grid(81)
    regs, truths = [], []
    for k in range(n):
        yaw = 2 * math.pi * k / n + 0.3
        truth = np.array([10.0 * k, 5.0, yaw])
        ahead = np.array([math.cos(yaw), math.sin(yaw)])
        err = rng.normal(0, 0.5, 2)

        def blob(at, height):
            return height * np.exp(-0.5 * ((east - at[0]) ** 2 + (north - at[1]) ** 2) / 1.0**2)

        sim = blob(err, 0.3)
        if k % wrong_every == 0:
            sim = np.maximum(blob(err + 15.0 * ahead, 0.3), blob(err, 0.29))
        yaw_est = yaw + math.radians(rng.normal(0, 0.5))
        prior = PlanarPose(truth[0], truth[1], yaw_est)
        regs.append(Registration(k, sim.astype(np.float32), grid, (truth[0], truth[1]), prior, yaw_est, prior, prior))
        truths.append(truth)
    return regs, np.array(truths)


@pytest.mark.slow
def test_the_tail_is_fitted_along_the_heading_in_the_low_peak_ratio_bin_and_stays_calibrated_on_fresh_frames():
    regs, truths = _tail_frames(120)
    base = MeasurementRules()
    core_only = fit_calibration(regs, truths, base, tail_bins=0)
    assert core_only.nees_after > 15 and core_only.gross_after >= 25  # the wrong quarter, far outside the blobs
    cal = fit_calibration(regs, truths, base, tail_bins=2)
    assert len(cal.tail_peak_ratio_edges) == 1 and cal.nees_after == pytest.approx(3.0, abs=0.6)
    along, across = cal.along_heading_var_m2, cal.across_heading_var_m2
    # The low-ratio bin holds the wrong frames: 15 m ahead of the truth, so a large variance along the heading only.
    assert along[0] > 50.0 and across[0] < 2.0
    assert along[1] < 1.0 and across[1] < 1.0
    rules = cal.rules(base)
    m = measurement_from_registration(regs[0], 0.0, rules)  # a wrong one: its covariance is long along its heading
    evals, evecs = np.linalg.eigh(m.cov[:2, :2])
    assert abs(evecs[:, 1] @ np.array([math.cos(truths[0, 2]), math.sin(truths[0, 2])])) > 0.99
    assert np.allclose(
        m.core_cov[:2, :2],
        measurement_from_registration(regs[0], 0.0, MeasurementRules(temperature=rules.temperature, yaw_sigma_rad=rules.yaw_sigma_rad)).cov[
            :2, :2
        ],
    )  # the core has no tail
    fresh_regs, fresh_truths = _tail_frames(120, seed=1)
    fresh, _, _ = mean_nees(fresh_regs, fresh_truths, rules)
    assert fresh == pytest.approx(3.0, abs=1.0)
    assert mean_nees(fresh_regs, fresh_truths, core_only.rules(base))[0] > 15


def test_measurement_rules_name_a_tail_that_does_not_fit_its_bins():
    with pytest.raises(ValueError, match="1 peak-ratio edges need 2"):
        MeasurementRules(tail_peak_ratio_edges=(2.0,), along_heading_var_m2=(1.0,), across_heading_var_m2=(1.0,))
    with pytest.raises(ValueError, match="must ascend"):
        MeasurementRules(tail_peak_ratio_edges=(3.0, 2.0), along_heading_var_m2=(1.0,) * 3, across_heading_var_m2=(1.0,) * 3)
    rules = MeasurementRules(tail_peak_ratio_edges=(2.0, 5.0), along_heading_var_m2=(9.0, 4.0, 1.0), across_heading_var_m2=(3.0, 2.0, 0.5))
    assert rules.tail_variance_m2(1.5) == (9.0, 3.0) and rules.tail_variance_m2(2.0) == (4.0, 2.0)
    assert rules.tail_variance_m2(float("inf")) == (1.0, 0.5)


@pytest.mark.slow
def test_a_heading_with_a_heavy_tail_gets_its_added_variance_in_the_calibrated_covariance_only(tmp_path):
    """Headings right to 0.8 deg on nine frames in ten and 6 deg off on the tenth (what the edge-orientation
    heading does): the heading sigma stays the right ones' (the core covariance), the calibrated covariance adds
    the variance that makes the mean heading NEES 1, and the fit is stored and read back."""
    from fusion.calibration import _inlier_nees, fit_heading_tail

    regs, truths = _frames(100, sigma_m=1.5, yaw_sigma_deg=0.8)
    for k in range(0, 100, 10):
        reg = regs[k]
        wrong = reg.yaw_rad + math.radians(6.0 if k % 20 else -6.0)
        regs[k] = Registration(
            reg.frame_index, reg.similarity, reg.grid, reg.tile_centre_en, reg.prior, wrong, reg.regressor_pose, reg.pose
        )
    cal = fit_calibration(regs, truths)
    assert math.degrees(cal.yaw_sigma_rad) == pytest.approx(0.8, rel=0.3)
    rules = cal.rules()
    assert rules.heading_tail_var_rad2 == cal.heading_tail_var_rad2 > 0
    flags, _, yaw_err, _ = _inlier_nees(regs, truths, rules)
    m = measurement_from_registration(regs[3], 0.0, rules)
    assert m.cov[2, 2] == pytest.approx(rules.yaw_sigma_rad**2 + rules.heading_tail_var_rad2)
    assert m.core_cov[2, 2] == pytest.approx(rules.yaw_sigma_rad**2)
    assert float(np.mean(yaw_err[flags] ** 2 / m.cov[2, 2])) == pytest.approx(1.0, abs=1e-6)
    # Without the tail the heading alone would be over-confident by far.
    assert float(np.mean(yaw_err[flags] ** 2)) / rules.yaw_sigma_rad**2 > 4.0
    assert fit_heading_tail(regs, truths, rules).heading_tail_var_rad2 == pytest.approx(rules.heading_tail_var_rad2)
    assert load_calibration(save_calibration(tmp_path, cal)[0].parent).heading_tail_var_rad2 == cal.heading_tail_var_rad2
    with pytest.raises(ValueError, match="heading_tail_var_rad2 must be >= 0"):
        MeasurementRules(heading_tail_var_rad2=-1.0)
