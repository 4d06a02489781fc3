"""``g2s evaluate``'s hand-made baselines (localizer.evaluate): what their "features" are, and that given the true
heading they find a frame whose camera sees exactly the satellite tile's ground."""

import cv2
import numpy as np
import pytest
import torch

from localizer.evaluate import BASELINES, PooledEdges, baseline_ncc


def test_the_edges_features_are_the_grey_gradient_magnitude_pooled_and_centred():
    """A vertical step of 0.6 in grey between columns 13 and 14: the gradient magnitude sums to the step across each
    row (a unit ramp has gradient 1), all of it in the two columns beside the step, so after pooling by 4 only cell 3
    (columns 12-15) stands out of the centred map; a flat image gives zeros. Grey is the channels' mean."""
    image = torch.full((1, 3, 16, 32), 0.2)
    image[:, :, :, 14:] = 0.8
    image[:, 0, :, 14:] = 1.0  # channel mean 0.8 still: 1.0, 0.7, 0.7
    image[:, 1:, :, 14:] = 0.7
    edges = PooledEdges()
    gradient = torch.nn.functional.conv2d(
        torch.nn.functional.pad(image.mean(1, keepdim=True), (1, 1, 1, 1), mode="replicate"), edges.kernels
    )
    magnitude = gradient.norm(dim=1)[0]
    assert magnitude[5].sum() == pytest.approx(0.6, abs=1e-6)
    assert torch.nonzero(magnitude[5] > 1e-6).flatten().tolist() == [13, 14]
    features, confidence = edges(image)
    assert confidence is None and features.shape == (1, 1, 4, 8)
    assert features[0, 0].mean() == pytest.approx(0.0, abs=1e-7)
    above = features[0, 0] - features[0, 0].min()
    assert torch.nonzero(above > 1e-6)[:, 1].unique().tolist() == [3]
    assert torch.equal(edges(torch.full((1, 3, 16, 32), 0.4))[0], torch.zeros(1, 1, 4, 8))


def test_given_the_true_heading_both_baselines_find_a_camera_that_sees_the_tiles_own_ground(town_frames):
    """The camera image rendered from the satellite tile itself, as a flat world would show it (the tile warped into
    the camera by the ground-plane homography), the body 6 m east and 4 m north of the tile's centre: each baseline,
    at the true heading, puts the body there to within one feature cell (0.8 m)."""
    from localizer.config import cpu_config
    from localizer.projection import OverheadGrid, overhead_homography

    frames, satellite = town_frames
    g = cpu_config().geometry
    frame = frames[2]
    truth = frame.ground_truth
    centre = (truth.x_m - 6.0, truth.y_m - 4.0)
    tile = satellite.cut_tile(centre, g.satellite_px, g.satellite_mpp)
    # The tile's pixels as a grid about the body: its centre lies at (-6, -4) m from the body's ground point.
    grid = OverheadGrid((g.satellite_px, g.satellite_px), g.satellite_mpp, centre_en_m=(-6.0, -4.0))
    H = overhead_homography(grid, frame.K, frame.T_cam_body, 1.65, truth.yaw_rad)  # tile pixel -> image pixel
    h, w = frame.image.shape[:2]
    rendered = cv2.warpPerspective(tile.image, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=0)
    assert (rendered.sum(axis=2) > 0).mean() > 0.3  # the ground fills the lower part of the image
    for name, pixels in BASELINES.items():
        de, dn = baseline_ncc(rendered, frame.K, frame.T_cam_body, 1.65, truth.yaw_rad, tile, g, pixels)
        assert np.hypot(de - 6.0, dn - 4.0) < 0.8, (name, de, dn)
