import cv2
import numpy as np
import pytest
import torch

from localizer.correlation import CorrelationGrid, direct_weighted_ncc, subpixel_peak, weighted_ncc


def _opencv_reference(sat: np.ndarray, kernel: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """TM_CCORR-style normalised correlation summed over channels, built from OpenCV's matchTemplate.

    sat (C, H, W), kernel (C, kh, kw), mask (kh, kw) or None.
    """
    numerator = sum(cv2.matchTemplate(s, k, cv2.TM_CCORR) for s, k in zip(sat.astype(np.float32), kernel.astype(np.float32)))
    weights = np.ones(kernel.shape[1:], np.float32) if mask is None else mask.astype(np.float32)
    energy = (sat.astype(np.float32) ** 2).sum(0)
    sat_sq = cv2.matchTemplate(energy, weights, cv2.TM_CCORR)
    return numerator / (np.sqrt(np.maximum(sat_sq, 0)) * np.linalg.norm(kernel) + 1e-8)


@pytest.mark.parametrize("masked", [False, True])
def test_fft_ncc_equals_opencv_reference(masked):
    g = torch.Generator().manual_seed(0)
    sat = torch.randn(3, 16, 64, 64, generator=g)
    kernels = torch.randn(2, 16, 25, 25, generator=g)
    mask = (torch.rand(2, 1, 25, 25, generator=g) > 0.3).float()
    kernels = kernels * mask  # zero outside the camera's view, as projected features are
    ncc = weighted_ncc(sat, kernels, mask if masked else None)
    assert ncc.shape == (2, 3, 40, 40)
    for gi in range(2):
        for si in range(3):
            ref = _opencv_reference(sat[si].numpy(), kernels[gi].numpy(), mask[gi, 0].numpy() if masked else None)
            np.testing.assert_allclose(ncc[gi, si].numpy(), ref, atol=1e-4)
    np.testing.assert_allclose(ncc.numpy(), direct_weighted_ncc(sat, kernels, mask if masked else None).numpy(), atol=1e-4)


def test_peak_at_the_true_shift_with_its_metric_offset():
    g = torch.Generator().manual_seed(1)
    sat = torch.randn(1, 8, 64, 64, generator=g)
    # The overhead grid equals the satellite grid moved 3 cells east and 5 cells south.
    overhead = torch.roll(sat, shifts=(-5, -3), dims=(2, 3))
    crop = 16
    kernel = overhead[:, :, crop : crop + 31, crop : crop + 31]
    ncc = weighted_ncc(sat, kernel)
    row, col, value = subpixel_peak(ncc[0, 0])
    assert value == pytest.approx(1.0, abs=1e-4)
    grid = CorrelationGrid(ncc.shape[-2:], crop, crop, 0.5)
    east, north = grid.cell_to_offset_m(row, col)
    assert float(east) == pytest.approx(1.5, abs=1e-3) and float(north) == pytest.approx(-2.5, abs=1e-3)
    r, c = grid.offset_to_cell(1.5, -2.5)
    assert (r, c) == (pytest.approx(float(row), abs=1e-3), pytest.approx(float(col), abs=1e-3))


def test_subpixel_peak_of_a_sampled_parabola():
    rows, cols = torch.meshgrid(torch.arange(20.0), torch.arange(30.0), indexing="ij")
    surface = -((rows - 7.3) ** 2) - 2 * (cols - 12.6) ** 2
    r, c, _ = subpixel_peak(surface)
    assert float(r) == pytest.approx(7.3, abs=1e-5) and float(c) == pytest.approx(12.6, abs=1e-5)
