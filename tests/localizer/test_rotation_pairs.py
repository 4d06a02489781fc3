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


def test_pseudo_pair_target_against_a_dot_placed_by_hand():
    """Independent of the warp: a dot at a known world offset must appear in the query where the target says.

    The query cell at grid offset q shows the world point t + R(dtheta) q, so a dot at world point w lies at
    q = R(-dtheta) (w - t): computed here by hand and compared with the query's brightest cell."""
    mpp, size = 0.5, 200
    src = torch.zeros(1, 1, size, size)
    w_east, w_north = 6.0, 11.0  # the dot: 12 columns east, 22 rows north of the source's centre
    src[0, 0, size // 2 - 22 - 1 : size // 2 - 22 + 1, size // 2 + 12 - 1 : size // 2 + 12 + 1] = 1.0  # 2x2 px, centred on the point
    grid = OverheadGrid((80, 80), mpp)
    t_east, t_north, dtheta = 2.0, -3.0, math.radians(30.0)
    query = warp_north_up(src, mpp, grid, torch.tensor([[t_east, t_north]]), torch.tensor([dtheta]))
    de, dn = w_east - t_east, w_north - t_north
    q_east = math.cos(dtheta) * de + math.sin(dtheta) * dn  # R(-dtheta) applied by hand
    q_north = -math.sin(dtheta) * de + math.cos(dtheta) * dn
    expected_col = q_east / mpp + 40 - 0.5  # cell centres: east = (col - W/2 + 0.5) * mpp
    expected_row = 40 - 0.5 - q_north / mpp
    weights = query[0, 0]
    rows, cols = torch.meshgrid(torch.arange(80.0), torch.arange(80.0), indexing="ij")
    centroid = (float((weights * rows).sum() / weights.sum()), float((weights * cols).sum() / weights.sum()))
    assert abs(centroid[0] - expected_row) < 0.15 and abs(centroid[1] - expected_col) < 0.15, (centroid, expected_row, expected_col)


def test_aligned_pairs_turn_the_grid_to_the_prior_heading():
    """In the ``aligned`` layout the wedge lies ahead (up the grid) whatever the prior heading, and the target's
    shift is along the grid: a dot at a known world point lands where the target says, computed by hand."""
    from localizer.rotation_pairs import RotationStageConfig

    mpp, size = 0.5, 240
    src = torch.zeros(1, 3, size, size)
    src[0, :, size // 2 - 30 - 1 : size // 2 - 30 + 1, size // 2 - 16 - 1 : size // 2 - 16 + 1] = 1.0  # world (-8, 15) m
    grid = OverheadGrid((96, 96), mpp)
    psi = math.radians(130.0)
    stage = RotationStageConfig(layout="aligned", residual="masked", outputs="yaw", pair_shift_m=4.0)
    query, reference, mask, unit = make_pseudo_pairs(
        src, mpp, grid, torch.tensor([psi]), PriorRange(20.0, 10.0), math.radians(60), torch.Generator().manual_seed(1), stage, 2.0
    )
    assert float(unit[:, :2].abs().max()) <= 4.0 / 20.0  # the shift within pair_shift_m
    assert float(mask[0, 0, 10, 48]) == 1.0 and float(mask[0, 0, 86, 48]) == 0.0  # ahead is up, behind is not
    assert float(mask[0, 0, 1, 1]) == 0.0  # beyond the disc inside the grid
    # Reference: the dot at world (-8, 15), seen with the grid's north along psi: q = R(-(psi - 90 deg)) w.
    turn = psi - math.pi / 2

    def cell_of(east, north):
        qe = math.cos(turn) * east + math.sin(turn) * north
        qn = -math.sin(turn) * east + math.cos(turn) * north
        return 48 - 0.5 - qn / mpp, qe / mpp + 48 - 0.5

    def centroid(img):
        w = img[0, 0]
        rows, cols = torch.meshgrid(torch.arange(96.0), torch.arange(96.0), indexing="ij")
        return float((w * rows).sum() / w.sum()), float((w * cols).sum() / w.sum())

    r_ref, c_ref = cell_of(-8.0, 15.0)
    assert abs(centroid(reference)[0] - r_ref) < 0.2 and abs(centroid(reference)[1] - c_ref) < 0.2
    # Query: shift t (grid frame) turned into the world, then the view turned by dtheta more.
    t_grid = unit[0, :2] * 20.0
    t_east = math.cos(turn) * t_grid[0] - math.sin(turn) * t_grid[1]
    t_north = math.sin(turn) * t_grid[0] + math.cos(turn) * t_grid[1]
    dtheta = float(unit[0, 2]) * math.radians(10.0)
    turn += dtheta
    r_q, c_q = cell_of(-8.0 - float(t_east), 15.0 - float(t_north))
    unmasked = warp_north_up(src, mpp, grid, torch.tensor([[float(t_east), float(t_north)]]), torch.tensor([psi - math.pi / 2 + dtheta]))
    torch.testing.assert_close(query, unmasked * mask)
    assert abs(centroid(unmasked)[0] - r_q) < 0.2 and abs(centroid(unmasked)[1] - c_q) < 0.2
