"""Tests of TileGrid's construction from a corner, coarsening, pixel indices and resampling matrices."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from sequences.satellite_map import TileGrid


def test_from_north_west_puts_the_outer_corner_there():
    grid = TileGrid.from_north_west((-10.0, 20.0), (4, 6), 0.5)
    assert grid.size_hw == (4, 6)
    assert grid.centre_en == pytest.approx((-8.5, 19.0))
    np.testing.assert_allclose(grid.corners_en()[0], [-10.0, 20.0])
    np.testing.assert_allclose(grid.corners_en()[2], [-7.0, 18.0])
    # the first pixel's centre is half a pixel east and south of the corner
    e, n = grid.pixel_to_en(np.array([0.0]), np.array([0.0]))
    assert (e[0], n[0]) == pytest.approx((-9.75, 19.75))


def test_coarser_keeps_the_extent_and_averages_pixel_centres():
    grid = TileGrid((3.0, -2.0), (8, 12), 0.25)
    coarse = grid.coarser(4)
    assert coarse.size_hw == (2, 3) and coarse.metres_per_pixel == pytest.approx(1.0)
    np.testing.assert_allclose(coarse.corners_en(), grid.corners_en())
    # the centre of coarse pixel (row 1, col 2) is the mean of the 4 x 4 fine pixel centres it covers
    cols, rows = np.meshgrid(np.arange(8, 12), np.arange(4, 8))
    e, n = grid.pixel_to_en(cols.ravel(), rows.ravel())
    ce, cn = coarse.pixel_to_en(np.array([2.0]), np.array([1.0]))
    assert (ce[0], cn[0]) == pytest.approx((e.mean(), n.mean()))
    assert grid.coarser(1) == grid
    with pytest.raises(ValueError):
        grid.coarser(3)  # 3 does not divide 8
    with pytest.raises(ValueError):
        grid.coarser(0)


def test_en_to_index_returns_the_containing_pixel_col_row_clipped():
    grid = TileGrid((100.0, 50.0), (4, 6), 0.5)  # west edge 98.5, north edge 51.0
    east = np.array([98.51, 98.99, 99.01, 101.49, 100.0, 90.0, 120.0])
    north = np.array([50.99, 50.51, 50.49, 49.01, 50.0, 60.0, 40.0])
    col, row = grid.en_to_index(east, north)
    assert col.dtype == np.int64 and row.dtype == np.int64
    np.testing.assert_array_equal(col, [0, 0, 1, 5, 3, 0, 5])
    np.testing.assert_array_equal(row, [0, 0, 1, 3, 2, 0, 3])
    # away from pixel edges it is the rounded continuous pixel coordinate
    c, r = grid.en_to_pixel(east[:4], north[:4])
    np.testing.assert_array_equal(col[:4], np.round(c).astype(np.int64))
    np.testing.assert_array_equal(row[:4], np.round(r).astype(np.int64))


@pytest.mark.parametrize("row_offset_px", [0, 3])
def test_resample_affine_maps_pixel_centres_to_the_same_place(row_offset_px):
    src = TileGrid((10.0, -4.0), (40, 30), 0.2)
    dst = TileGrid((10.7, -3.1), (9, 7), 0.55)
    M = dst.resample_affine_from(src, row_offset_px)
    assert M.shape == (2, 3)
    cols, rows = np.meshgrid(np.arange(7.0), np.arange(9.0 - row_offset_px))
    src_col, src_row = M @ np.stack([cols.ravel(), rows.ravel(), np.ones(cols.size)])
    e_dst, n_dst = dst.pixel_to_en(cols.ravel(), rows.ravel() + row_offset_px)
    e_src, n_src = src.pixel_to_en(src_col, src_row)
    np.testing.assert_allclose(e_src, e_dst, atol=1e-9)
    np.testing.assert_allclose(n_src, n_dst, atol=1e-9)


def test_resample_affine_with_warp_affine_resamples_a_ramp():
    src = TileGrid((0.0, 0.0), (64, 80), 0.1)
    cols, rows = np.meshgrid(np.arange(80.0), np.arange(64.0))
    east, north = src.pixel_to_en(cols, rows)
    ramp = np.stack([east, north], axis=-1).astype(np.float32)  # a linear image: bilinear sampling is exact
    dst = TileGrid((0.35, -0.4), (10, 12), 0.3)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    out = cv2.warpAffine(ramp, dst.resample_affine_from(src), (12, 10), flags=flags)
    dc, dr = np.meshgrid(np.arange(12.0), np.arange(10.0))
    e_dst, n_dst = dst.pixel_to_en(dc, dr)
    np.testing.assert_allclose(out[..., 0], e_dst, atol=2e-3)  # cv2 interpolates with 1/32-pixel weights
    np.testing.assert_allclose(out[..., 1], n_dst, atol=2e-3)
    # a strip of the destination starting at row 4
    strip = cv2.warpAffine(ramp, dst.resample_affine_from(src, 4), (12, 3), flags=flags)
    np.testing.assert_allclose(strip, out[4:7], atol=1e-5)
