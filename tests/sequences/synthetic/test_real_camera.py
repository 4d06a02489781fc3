"""The car's camera: white balance and clipping on a flat image, motion blur that grows with speed, JPEG."""

import numpy as np
import pytest

from sequences.synthetic.real_camera import DriveCamera, apply_real_camera, draw_drive_camera, zoom_blur


def _camera(wb, headroom=1.0, exposure_s=0.01, quality=95, noise=0.0) -> DriveCamera:
    return DriveCamera(np.array([wb], dtype=np.float32), headroom, exposure_s, np.array([quality]), noise)


def test_white_balance_and_headroom_scale_each_channel_and_clip_the_highlights():
    flat = np.full((64, 64, 3), 100, dtype=np.uint8)
    out = apply_real_camera(flat, _camera([1.1, 1.0, 0.9], headroom=1.2), 0, 0.0, (32.0, 32.0), np.random.default_rng(0))
    assert out.reshape(-1, 3).mean(axis=0) == pytest.approx([132.0, 120.0, 108.0], abs=1.5)
    bright = np.full((64, 64, 3), 240, dtype=np.uint8)
    clipped = apply_real_camera(bright, _camera([1.0, 1.0, 1.0], headroom=1.3), 0, 0.0, (32.0, 32.0), np.random.default_rng(0))
    assert clipped.min() >= 250  # saturated


def test_motion_blur_smears_outwards_and_grows_with_speed():
    img = np.zeros((64, 128, 3), dtype=np.uint8)
    img[:, 100:102] = 255  # a vertical line right of the centre
    widths = []
    for speed in (0.0, 5.0, 15.0):
        out = apply_real_camera(img, _camera([1.0, 1.0, 1.0]), 0, speed, (64.0, 32.0), np.random.default_rng(0))
        row = out[32, :, 0].astype(float)
        widths.append(int((row > 20).sum()))
        assert row[:90].max() < 20  # nothing moves towards the centre
    assert widths[0] < widths[1] < widths[2]
    assert np.array_equal(zoom_blur(img, 0.0, (64.0, 32.0)), img.astype(np.float32))


def test_a_drives_camera_is_seeded_and_its_white_balance_wanders_slowly():
    cam = draw_drive_camera(np.random.default_rng(3), 300)
    again = draw_drive_camera(np.random.default_rng(3), 300)
    assert np.array_equal(cam.white_balance, again.white_balance)
    log_wb = np.log(cam.white_balance)
    assert np.abs(log_wb.sum(axis=1)).max() < 1e-4  # gains, not brightness
    assert np.abs(np.diff(log_wb, axis=0)).max() < 0.06  # frame to frame: a drift, not flicker
    assert 0.02 < float(np.ptp(log_wb[:, 0])) < 0.5
    assert cam.jpeg_quality.min() >= 55 and cam.jpeg_quality.max() <= 90
