import math

import torch

from localizer.projection import OverheadGrid
from localizer.rotation_pairs import PriorRange, fov_wedge_mask, make_pseudo_pairs, warp_north_up


def _checker(size: int = 96) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.rand(1, 3, size, size, generator=g)


def test_warp_with_no_motion_is_the_centre_crop():
    src = _checker()
    grid = OverheadGrid((32, 32), 1.0)
    out = warp_north_up(src, 1.0, grid, torch.zeros(1, 2), torch.zeros(1))
    torch.testing.assert_close(out, src[:, :, 32:64, 32:64], atol=1e-5, rtol=0)


def test_warp_shift_east_and_north_moves_the_crop():
    src = _checker()
    grid = OverheadGrid((32, 32), 1.0)
    out = warp_north_up(src, 1.0, grid, torch.tensor([[3.0, 5.0]]), torch.zeros(1))
    # 3 m east = 3 columns right; 5 m north = 5 rows up.
    torch.testing.assert_close(out, src[:, :, 27:59, 35:67], atol=1e-5, rtol=0)


def test_warp_rotation_by_90_degrees():
    src = _checker()
    grid = OverheadGrid((32, 32), 1.0)
    out = warp_north_up(src, 1.0, grid, torch.zeros(1, 2), torch.tensor([math.pi / 2]))
    # q = east offset shows the world point north of it: the query is the crop rotated by -90 deg.
    torch.testing.assert_close(out, torch.rot90(src[:, :, 32:64, 32:64], k=-1, dims=(2, 3)), atol=1e-4, rtol=0)


def test_wedge_mask_points_along_the_heading():
    grid = OverheadGrid((64, 64), 1.0)
    m = fov_wedge_mask(grid, torch.tensor([0.0, math.pi / 2]), math.radians(40))
    assert m[0, 0, 32, 50] == 1 and m[0, 0, 32, 10] == 0 and m[0, 0, 10, 50] == 0  # east is ahead
    assert m[1, 0, 10, 32] == 1 and m[1, 0, 32, 50] == 0  # north is ahead
    assert m[0, 0, 32, 34] == 0  # too close to the camera


def test_pseudo_pairs_targets_are_in_prior_units_and_seeded():
    src = _checker(160)
    grid = OverheadGrid((64, 64), 0.5)
    prior = PriorRange(10.0, 10.0)
    sats = src.expand(4, -1, -1, -1)
    q1, r1, m1, t1 = make_pseudo_pairs(sats, 0.5, grid, torch.zeros(4), prior, 0.7, torch.Generator().manual_seed(3))
    q2, _, _, t2 = make_pseudo_pairs(sats, 0.5, grid, torch.zeros(4), prior, 0.7, torch.Generator().manual_seed(3))
    torch.testing.assert_close(q1, q2)
    assert t1.shape == (4, 3) and float(t1.abs().max()) <= 1.0
    assert float((q1 * (1 - m1)).abs().max()) == 0.0  # nothing outside the wedge
    # Undo the target: the query equals the source sampled at the target pose.
    shift = t1[:, :2] * 10.0
    dtheta = t1[:, 2] * math.radians(10.0)
    expected = warp_north_up(sats, 0.5, grid, shift, dtheta) * m1
    torch.testing.assert_close(q1, expected)
