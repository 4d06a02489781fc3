import numpy as np
import pytest

from localizer.metrics import heading_frame_errors, paper_metrics


def test_errors_rotate_into_the_ground_truth_heading():
    gt = np.array([[0.0, 0.0, np.pi / 2], [10.0, 0.0, 0.0]])  # heading north, heading east
    est = np.array([[1.0, 2.0, np.pi / 2 + np.deg2rad(3)], [10.0, -0.5, np.deg2rad(-179) + 2 * np.pi]])
    e = heading_frame_errors(est, gt)
    # Heading north: +2 m north is forward, +1 m east is to the right (lateral -1).
    np.testing.assert_allclose(e["longitudinal_m"], [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(e["lateral_m"], [-1.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(e["yaw_deg"], [3.0, -179.0], atol=1e-9)


def test_recalls_means_medians_by_hand():
    gt = np.zeros((4, 3))
    est = np.array([[0.5, 0.0, 0], [2.0, 4.0, 0], [-6.0, 0.2, 0], [0.0, -1.0, np.deg2rad(4)]])
    m = paper_metrics(est, gt)
    assert m["longitudinal_within_1m"] == 0.5 and m["longitudinal_within_3m"] == 0.75 and m["longitudinal_within_5m"] == 0.75
    assert m["lateral_within_1m"] == 0.75 and m["lateral_within_5m"] == 1.0
    assert m["lateral_mean_m"] == pytest.approx((0 + 4 + 0.2 + 1) / 4)
    assert m["longitudinal_median_m"] == pytest.approx(1.25)
    assert m["yaw_within_3deg"] == 0.75 and m["yaw_within_5deg"] == 1.0 and m["frames"] == 4
