import cv2
import numpy as np
import pytest
import torch

from localizer.projection import OverheadGrid, ground_plane_pixels, project_to_overhead

# KITTI-like rig: camera 1.08 m ahead of the body, 0.72 m above it; body 0.93 m above the road.
R_CAM_BODY = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _rig(batch: int = 1):
    T_body_cam = torch.eye(4)
    T_body_cam[:3, :3] = R_CAM_BODY.T
    T_body_cam[:3, 3] = torch.tensor([1.08, 0.0, 0.72])
    T_cam_body = torch.linalg.inv(T_body_cam)
    K = torch.tensor([[100.0, 0.0, 63.5], [0.0, 100.0, 15.5], [0.0, 0.0, 1.0]])
    return K.expand(batch, 3, 3), T_cam_body.expand(batch, 4, 4), torch.full((batch,), 0.93)


def test_road_point_ahead_projects_by_hand():
    K, T, h = _rig()
    grid = OverheadGrid((64, 64), 0.5)
    # Heading north: the cell 10.25 m north of the body (row 11) and 0.25 m east (col 32).
    uv, depth = ground_plane_pixels(grid, K, T, h, torch.tensor([np.pi / 2]))
    d = 10.25 - 1.08  # ahead of the camera
    assert float(depth[0, 11, 32]) == pytest.approx(d, abs=1e-4)
    # 0.25 m to the right of the camera: u = cx + f x / z; 1.65 m below it: v = cy + f h / z.
    assert float(uv[0, 11, 32, 0]) == pytest.approx(63.5 + 100 * 0.25 / d, abs=1e-3)
    assert float(uv[0, 11, 32, 1]) == pytest.approx(15.5 + 100 * 1.65 / d, abs=1e-3)


def test_projection_matches_opencv_homography():
    import cv2

    K, T, h = _rig()
    yaw = torch.tensor([0.3])
    grid = OverheadGrid((32, 32), 0.7)
    uv, depth = ground_plane_pixels(grid, K, T, h, yaw)
    # Independent: the plane-induced homography from body-frame road coordinates (x, y, 1) to the image.
    Tn = T[0].double().numpy()
    H = K[0].double().numpy() @ np.column_stack([Tn[:3, 0], Tn[:3, 1], Tn[:3, 2] * -0.93 + Tn[:3, 3]])
    offsets = grid.cell_offsets_en().double().numpy().reshape(-1, 2)
    c, s = np.cos(0.3), np.sin(0.3)
    body = np.stack([c * offsets[:, 0] + s * offsets[:, 1], -s * offsets[:, 0] + c * offsets[:, 1]], axis=1)
    ahead = body[:, 0] > 2.0
    expected = cv2.perspectiveTransform(body[None, ahead], H)[0]
    np.testing.assert_allclose(uv[0].reshape(-1, 2).double().numpy()[ahead], expected, atol=1e-3)


def test_features_land_where_the_image_sees_them_and_zero_elsewhere():
    K, T, h = _rig()
    feats = torch.zeros(1, 2, 32, 128)
    feats[0, 0, :, 70:] = 1.0  # right part of the image
    feats[0, 1] = 1.0
    grid = OverheadGrid((64, 64), 0.5)
    out, mask = project_to_overhead(feats, grid, K, T, h, torch.tensor([0.0]))  # heading east
    # Behind the body (west half) nothing is seen.
    assert mask[0, 0, :, :30].sum() == 0 and out[0, :, :, :30].abs().sum() == 0
    seen = mask[0, 0] > 0
    assert seen.sum() > 100
    # Right of the camera is south when heading east: channel 0 is lit south of the body's axis only.
    rows = torch.nonzero(out[0, 0] > 0.5)[:, 0]
    assert rows.min() >= 32
    torch.testing.assert_close(out[0, 1][seen], torch.ones(int(seen.sum())))


def test_the_one_matrix_homography_and_opencv_warp_give_the_per_cell_projection():
    """``overhead_homography`` maps a cell to the pixel (and depth) ``ground_plane_pixels`` computes for it, and
    ``warp_to_overhead`` (OpenCV) samples the same overhead view and validity as ``project_to_overhead``,
    headings all round, cells behind the camera left out."""
    from localizer.projection import overhead_homography, warp_to_overhead

    K, T, h = _rig()
    grid = OverheadGrid((80, 80), 0.4, centre_en_m=(1.0, -2.0))
    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.random((32, 128)).astype(np.float32), (0, 0), 1.5)
    for yaw in (0.3, 2.0, -1.2, np.pi):
        uv, depth = ground_plane_pixels(grid, K, T, h, torch.tensor([yaw]))
        H = overhead_homography(grid, K[0].numpy(), T[0].numpy(), float(h[0]), yaw)
        for row, col in ((5, 7), (40, 40), (70, 12)):
            u, v, d = H @ np.array([col, row, 1.0])
            assert d == pytest.approx(float(depth[0, row, col]), abs=1e-4)
            if d > 0.5:
                assert (u / d, v / d) == pytest.approx(tuple(uv[0, row, col].tolist()), abs=1e-3)
        want, want_mask = project_to_overhead(torch.from_numpy(image)[None, None], grid, K, T, h, torch.tensor([yaw]))
        got, got_mask = warp_to_overhead(image, grid, K[0].numpy(), T[0].numpy(), float(h[0]), yaw)
        want_mask = want_mask[0, 0].numpy() > 0
        assert want_mask.sum() > 100
        assert (got_mask != want_mask).mean() < 0.002  # cells exactly on the image's edge may go either way
        both = got_mask & want_mask
        assert np.abs(got[both] - want[0, 0].numpy()[both]).max() < 2e-3  # OpenCV's 1/32-pixel sampling grid
        assert np.all(got[~got_mask] == 0)


def test_the_visible_box_holds_every_valid_cell_in_range_and_little_else():
    """``visible_boxes``: for headings all round and two ranges, every cell the full warp finds valid within the
    range lies in the box (grown by ``pad``), and the box is at most a third larger than the tightest; a range
    nearer than the nearest ground the camera sees gives an empty box. Warped on that box alone, the view equals
    the full warp's inside it (to OpenCV's 1/32-pixel sampling) and is invalid outside."""
    from localizer.projection import overhead_homography, visible_boxes, warp_to_overhead

    K, T, h = _rig()
    K, T, h = K[0].numpy(), T[0].numpy(), float(h[0])
    grid = OverheadGrid((240, 240), 0.25)  # the rig sees the road from 10 m ahead
    offsets = grid.cell_offsets_en().numpy()
    distance = np.hypot(offsets[..., 0], offsets[..., 1])
    image = cv2.GaussianBlur(np.random.default_rng(1).random((32, 128)).astype(np.float32), (0, 0), 1.5)
    yaws = np.radians([0.0, 37.0, 90.0, 150.0, -100.0, 181.0])
    H = np.stack([overhead_homography(grid, K, T, h, float(y)) for y in yaws])
    for within_m, pad in ((28.0, 0), (18.0, 3)):
        for yaw, box in zip(yaws, visible_boxes(grid, H, image.shape, within_m, pad=pad)):
            full, valid = warp_to_overhead(image, grid, K, T, h, float(yaw))
            wanted = valid & (distance < within_m)
            rows, cols = np.nonzero(wanted)
            assert len(rows) > 50
            assert box[0].start <= max(0, rows.min() - pad) and box[0].stop >= min(240, rows.max() + 1 + pad)
            assert box[1].start <= max(0, cols.min() - pad) and box[1].stop >= min(240, cols.max() + 1 + pad)
            tight = (rows.max() - rows.min() + 1 + 2 * pad) * (cols.max() - cols.min() + 1 + 2 * pad)
            assert (box[0].stop - box[0].start) * (box[1].stop - box[1].start) <= 1.35 * tight + 1e-9
            boxed, boxed_valid = warp_to_overhead(image, grid, K, T, h, float(yaw), box=box)
            inside = np.zeros_like(valid)
            inside[box] = True
            assert not boxed_valid[~inside].any() and np.all(boxed[~inside] == 0)
            assert (boxed_valid[inside] != valid[inside]).mean() < 0.002
            both = boxed_valid & valid
            assert np.abs(boxed[both] - full[both]).max() < 1e-3
    nearest_m = distance[warp_to_overhead(image, grid, K, T, h, 0.0)[1]].min()
    assert visible_boxes(grid, H[:1], image.shape, 0.5 * nearest_m) == [(slice(0, 0), slice(0, 0))]
