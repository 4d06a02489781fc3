"""``localizer.edge_alignment``: gradients, the tile resampling, the sweep, and the heading it gives on
synthetic drives, against known answers."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from localizer.config import cpu_config
from localizer.edge_alignment import (
    EdgeAlignmentConfig,
    SatelliteGradients,
    align_heading,
    alignment_peaks,
    alignment_scores,
    edge_alignment_batch,
    edge_alignment_heading_rad,
    edge_field,
    gradient_field,
    heading_within_prior_rad,
    resample_tile,
)
from localizer.structure_heading import structure_heading_rad

#: The alignment's mechanism as these tests take it: plain gradients, the sweep about the start heading, one
#: range and one cell size, coarse steps of 1 deg, every translation searched at every step (the defaults of
#: checkpoint format 1; the shipped defaults set gradient_power 0, sweep "prior", the coarse sweep on 0.4-m cells
#: by 2 deg and then 1 deg either side of its best, the fine sweep over 25 m and +-1 deg about the coarse sweep's
#: best three translations).
MECHANISM = dict(
    gradient_power=1.0,
    sweep="start",
    fine_range_m=None,
    fine_span_deg=None,
    coarse_grid_mpp=None,
    fine_search_m=None,
    coarse_step_deg=1.0,
    coarse_halvings=0,
)


def _mechanism(**changes) -> EdgeAlignmentConfig:
    return EdgeAlignmentConfig(**{**MECHANISM, **changes})


def test_the_gradient_of_a_ramp_is_its_slope():
    """I = 0.3 col - 0.1 row: d/dcol = 0.3 and d/drow = -0.1 away from the border, whatever the sigma."""
    rows, cols = np.mgrid[0:40, 0:50].astype(np.float32)
    for sigma in (0.5, 1.5):
        gx, gy = gradient_field(0.3 * cols - 0.1 * rows, sigma)
        assert gx[10:30, 10:40] == pytest.approx(0.3, abs=1e-5)
        assert gy[10:30, 10:40] == pytest.approx(-0.1, abs=1e-5)


def test_the_gradient_power_keeps_each_direction_and_compresses_the_magnitude():
    """Two steps of contrast 0.1 and 0.4: at power 0.5 their gradient magnitudes are the square roots of the
    plain ones (ratio 2 instead of 4), at power 0 both are 1; directions unchanged everywhere."""
    image = np.zeros((30, 60), np.float32)
    image[:, 20:] += 0.1
    image[:, 40:] += 0.4
    plain = _mechanism()
    gx, gy = edge_field(image, plain)
    for power in (0.5, 0.0):
        hx, hy = edge_field(image, dataclasses.replace(plain, gradient_power=power))
        strong = np.hypot(gx, gy) > 1e-3
        np.testing.assert_allclose(np.hypot(hx, hy)[strong], np.hypot(gx, gy)[strong] ** power, rtol=1e-4)
        np.testing.assert_allclose(np.arctan2(hy, hx)[strong], np.arctan2(gy, gx)[strong], atol=1e-5)
    weak, sharp = np.abs(gx[15, 19:21]).max(), np.abs(gx[15, 39:41]).max()
    assert sharp / weak == pytest.approx(4.0, rel=1e-3)
    hx, _ = edge_field(image, dataclasses.replace(plain, gradient_power=0.5))
    assert np.abs(hx[15, 39:41]).max() / np.abs(hx[15, 19:21]).max() == pytest.approx(2.0, rel=1e-3)
    with pytest.raises(ValueError, match="gradient_power: 1.5"):
        EdgeAlignmentConfig(gradient_power=1.5)


def test_resampling_keeps_the_centre_and_scales_about_it():
    """A tile whose pixel value is its column: at half the m/px each output pixel reads column
    ``S/2 - 0.5 + (c - P/2 + 0.5) / 2``; at the same m/px and size it is the tile itself."""
    size = 64
    ramp = np.repeat(np.repeat(np.arange(size, dtype=np.uint8)[None, :, None], size, 0), 3, 2)
    assert np.array_equal(resample_tile(ramp, 0.4, size, 0.4), ramp)
    out = resample_tile(ramp, 0.4, 100, 0.2)
    expected = size / 2 - 0.5 + (np.arange(100) - 50 + 0.5) / 2
    inside = (expected >= 0) & (expected <= size - 1)
    assert out[50, inside, 0].astype(float) == pytest.approx(np.round(expected[inside]), abs=1.0)
    # Beyond the tile the crop is black (the alignment leaves such pixels out).
    wide = resample_tile(ramp, 0.4, 200, 0.2)
    assert not wide[:, :20].any() and wide[:, 60:140].any()


def _scene(seed: int = 0, size: int = 300) -> np.ndarray:
    """A gray scene of random bars, float32 in [0, 1]."""
    import cv2

    rng = np.random.default_rng(seed)
    image = np.full((size, size), 0.5, np.float32)
    for _ in range(40):
        centre = tuple(float(v) for v in rng.uniform(20, size - 20, 2))
        box = cv2.boxPoints((centre, (float(rng.uniform(3, 40)), float(rng.uniform(3, 12))), float(rng.uniform(0, 180))))
        cv2.fillConvexPoly(image, box.astype(np.int32), float(rng.uniform(0, 1)))
    return image


def test_the_view_that_matches_the_map_scores_highest_wherever_it_lies():
    """Views cut from the scene turned by -2..2 deg and shifted by (7, -4) px: the unturned one, wherever it
    lies in the search window, scores highest, and its score is an NCC (1 for the exact crop)."""
    import cv2

    config = _mechanism(range_m=6.0, search_m=3.0, grid_mpp=0.1)  # 120-px views, 30-px search each way
    scene = _scene()
    p = config.tile_px
    tile = np.repeat((scene[:p, :p] * 255).astype(np.uint8)[..., None], 3, 2)
    satellite = SatelliteGradients(tile, config)
    n, s = config.view_cells, config.search_cells
    angles = [-2.0, -1.0, 0.0, 1.0, 2.0]
    views = []
    for a in angles:
        turn = cv2.getRotationMatrix2D((s + 7 + n / 2 - 0.5, s - 4 + n / 2 - 0.5), a, 1.0)
        turned = cv2.warpAffine(tile[..., 0].astype(np.float32) / 255, turn, (p, p), flags=cv2.INTER_LINEAR)
        views.append(turned[s - 4 : s - 4 + n, s + 7 : s + 7 + n])
    scores = alignment_scores(np.stack(views), np.ones((5, n, n), bool), satellite, config)
    assert int(np.argmax(scores)) == 2 and scores[2] == pytest.approx(1.0, abs=1e-3)
    assert np.all(np.diff(scores[:3]) > 0) and np.all(np.diff(scores[2:]) < 0)
    # Nothing in view scores 0 (and the heading search keeps its start there).
    assert alignment_scores(np.stack(views[:1]), np.zeros((1, n, n), bool), satellite, config)[0] == 0.0


def test_a_wedge_of_view_scores_as_the_whole_view_correlated_everywhere():
    """The score correlates only the box around the camera's wedge; the same NCC, computed on the whole view
    against the whole crop (the direct form), must give the same best score to 1e-5."""
    import cv2

    config = _mechanism(range_m=6.0, search_m=3.0, grid_mpp=0.1, mask_margin_px=1)
    scene = _scene(seed=1)
    p, n = config.tile_px, config.view_cells
    textured = 40 + scene[:p, :p] * 200 + np.random.default_rng(4).normal(0, 4, (p, p))  # no black (all on the map), no flat window
    tile = np.repeat(np.clip(textured, 1, 255).astype(np.uint8)[..., None], 3, 2)
    satellite = SatelliteGradients(tile, config)
    views = np.random.default_rng(3).random((3, n, n)).astype(np.float32)
    rows, cols = np.mgrid[0:n, 0:n]
    masks = np.stack(
        [  # wedges opening north-east, south and west of the centre, as a camera's view would
            (cols - n / 2 > 0) & (n / 2 - rows > 0) & (cols - n / 2 < 2 * (n / 2 - rows)),
            rows - n / 2 > np.abs(cols - n / 2),
            (n / 2 - cols > 0) & (np.abs(rows - n / 2) < 0.5 * (n / 2 - cols)),
        ]
    )
    got = alignment_scores(views, masks, satellite, config)

    def whole(view: np.ndarray, mask: np.ndarray, range_m: float = config.range_m) -> float:
        kernel = np.ones((2 * config.mask_margin_px + 1,) * 2, np.uint8)
        offsets = (np.stack([cols, rows], -1) - n / 2 + 0.5) * config.grid_mpp
        used = ((cv2.erode(mask.astype(np.uint8), kernel) > 0) & (np.hypot(*offsets.transpose(2, 0, 1)) < range_m)).astype(np.float32)
        vx, vy = gradient_field(view, config.gradient_sigma_px)
        vx, vy = vx * used, vy * used
        product = cv2.matchTemplate(satellite.gx, vx, cv2.TM_CCORR) + cv2.matchTemplate(satellite.gy, vy, cv2.TM_CCORR)
        energy = cv2.matchTemplate(satellite.energy, used, cv2.TM_CCORR)
        return float((product / np.sqrt(np.maximum(energy * float((vx * vx + vy * vy).sum()), 1e-12))).max())

    expected = [whole(v, m) for v, m in zip(views, masks)]
    assert got == pytest.approx(expected, abs=1e-5)
    # Read from the nearer cells only (the fine sweep's ``fine_range_m``): the direct form on those cells.
    near = alignment_scores(views, masks, satellite, config, used_range_m=4.0)
    assert near == pytest.approx([whole(v, m, 4.0) for v, m in zip(views, masks)], abs=1e-5)
    assert np.abs(near - got).max() > 1e-3
    assert len(set(np.round(expected, 4))) == 3  # three different views, three different scores
    # Without the texture, windows of bare background hold only the DFT's round-off: still NCCs, at most 1.
    bare = SatelliteGradients(np.repeat((40 + scene[:p, :p] * 200).astype(np.uint8)[..., None], 3, 2), config)
    assert np.all(alignment_scores(views, masks, bare, config) <= 1 + 1e-4)


def test_peaks_are_the_highest_local_maxima_apart_best_first():
    """Bumps of 1.0, 0.9 (4 cells from the first), 0.8 and 0.7 on a flat map: three peaks more than 5 cells apart
    are the 1.0, 0.8 and 0.7 bumps, in that order; the 0.9 bump comes back once the separation is 3."""
    from localizer.edge_alignment import coarse_translations, local_maxima

    rows, cols = np.mgrid[0:50, 0:60]
    score = np.zeros((50, 60), np.float32)
    for (r, c), height in (((10, 10), 1.0), ((10, 14), 0.9), ((30, 40), 0.8), ((5, 45), 0.7)):
        score = np.maximum(score, height * np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / 2.0)).astype(np.float32)
    assert np.array(local_maxima(score, 3, 5)) == pytest.approx(np.array([(1.0, 10, 10), (0.8, 30, 40), (0.7, 5, 45)]), abs=1e-6)
    assert [p[1:] for p in local_maxima(score, 3, 3)] == [(10, 10), (10, 14), (30, 40)]
    assert np.array(local_maxima(score, 1, 5)) == pytest.approx(np.array([(1.0, 10, 10)]), abs=1e-6)
    assert local_maxima(np.zeros((5, 5), np.float32), 2, 1) == []
    # Pooled over views (scores (N, P), shifts (N, P, 2) m): the best ones more than the separation apart.
    scores = np.array([[0.5, 0.3], [0.6, 0.2]])
    shifts = np.array([[[1.0, 1.0], [9.0, 0.0]], [[1.5, 0.5], [-6.0, 3.0]]])
    assert coarse_translations(scores, shifts, 2, 2.0) == pytest.approx(np.array([[1.5, 0.5], [9.0, 0.0]]))
    assert coarse_translations(scores, shifts, 3, 0.4).shape == (3, 2)


def test_searching_about_given_translations_finds_the_full_search_best_there():
    """The scene's view shifted by (0.7, -0.4) m: the full search puts its best there with score 1; searching only
    +-0.3 m about (0.6, -0.3) m finds the same shift and score, about a place 2 m away a lower one; with three
    peaks the best comes first and the others score less, each more than the radius from it."""
    config = _mechanism(range_m=6.0, search_m=3.0, grid_mpp=0.1)
    scene = _scene()
    p, n, s = config.tile_px, config.view_cells, config.search_cells
    tile = np.repeat((scene[:p, :p] * 255).astype(np.uint8)[..., None], 3, 2)
    satellite = SatelliteGradients(tile, config)
    views = scene[s - 4 : s - 4 + n, s + 7 : s + 7 + n][None]
    masks = np.ones((1, n, n), bool)
    scores, shifts = alignment_peaks(views, masks, satellite, config)
    assert scores.shape == (1, 1) and shifts.shape == (1, 1, 2)
    assert scores[0, 0] == pytest.approx(1.0, abs=1e-3) and shifts[0, 0] == pytest.approx([0.7, -0.4])
    near, near_at = alignment_peaks(views, masks, satellite, config, around_shifts_m=np.array([[0.6, -0.3]]), radius_m=0.3)
    assert near[0, 0] == pytest.approx(scores[0, 0], abs=1e-6) and near_at[0, 0] == pytest.approx([0.7, -0.4])
    away, _ = alignment_peaks(views, masks, satellite, config, around_shifts_m=np.array([[-1.3, 0.6]]), radius_m=0.3)
    assert away[0, 0] < scores[0, 0] - 0.2
    both, _ = alignment_peaks(views, masks, satellite, config, around_shifts_m=np.array([[-1.3, 0.6], [0.6, -0.3]]), radius_m=0.3)
    assert both[0, 0] == pytest.approx(scores[0, 0], abs=1e-6)
    three, at = alignment_peaks(views, masks, satellite, config, radius_m=0.5, peaks=3)
    assert three[0, 0] == pytest.approx(scores[0, 0], abs=1e-6) and np.all(np.diff(three[0]) <= 0) and three[0, 2] > 0
    assert np.all(np.abs(at[0, 1:] - at[0, 0]).max(axis=1) > 0.5)


def test_bad_settings_and_crops_are_refused_naming_them():
    with pytest.raises(ValueError, match="EdgeAlignmentConfig.grid_mpp: 0"):
        EdgeAlignmentConfig(grid_mpp=0)
    with pytest.raises(ValueError, match="satellite crop is 100x100 px; expected 630x630 px at 0.2 m/px"):
        SatelliteGradients(np.zeros((100, 100, 3), np.uint8), _mechanism())
    with pytest.raises(ValueError, match="EdgeAlignmentConfig.fine_peaks: 0; expected a whole number >= 1"):
        EdgeAlignmentConfig(fine_peaks=0)
    with pytest.raises(ValueError, match="EdgeAlignmentConfig.sweep: 'wide'; expected one of start, prior"):
        EdgeAlignmentConfig(sweep="wide")
    with pytest.raises(ValueError, match="expected one of regressor, structure, edges"):
        dataclasses.replace(cpu_config(), heading="compass")


@pytest.mark.slow
def test_on_a_synthetic_drive_the_alignment_recovers_a_start_degrees_off(town_frames):
    """Starts 3 deg off the true heading (either way; the histogram's errors on hard frames) and priors 12 m
    off its position: the alignment lands within 1 deg on most frames, median under 0.6 deg."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    config = _mechanism()
    errors_deg, accepted = [], []
    for k, frame in enumerate(frames):
        truth = frame.ground_truth
        start = truth.yaw_rad + math.radians(3.0 if k % 2 else -3.0)
        centre = (truth.x_m + 12.0 * math.cos(k), truth.y_m + 12.0 * math.sin(k))
        fine = satellite.cut_tile(centre, config.tile_px, config.grid_mpp)
        result = align_heading(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), start, fine.image, config)
        errors_deg.append(abs(math.degrees(math.remainder(result.yaw_rad - truth.yaw_rad, 2 * math.pi))))
        accepted.append(result.accepted)
        assert result.yaw_rad == (result.aligned_yaw_rad if result.accepted else start)
    errors_deg = np.array(errors_deg)
    assert float(np.median(errors_deg)) < 0.6, errors_deg.round(2)
    assert float(np.mean(errors_deg <= 1.0)) >= 0.75, errors_deg.round(2)
    assert np.mean(accepted) >= 0.75


def test_a_weak_or_edge_of_sweep_alignment_keeps_the_start(town_frames):
    """A satellite crop of another place (40 m away) and a sweep too narrow to reach the truth: the start stands."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    frame = frames[1]
    truth = frame.ground_truth
    narrow = _mechanism(span_deg=1.0, coarse_step_deg=0.5)
    fine = satellite.cut_tile((truth.x_m, truth.y_m), narrow.tile_px, narrow.grid_mpp)
    start = truth.yaw_rad + math.radians(4.0)
    at_end = align_heading(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), start, fine.image, narrow)
    assert not at_end.accepted and at_end.yaw_rad == start
    assert math.degrees(at_end.aligned_yaw_rad - start) == pytest.approx(-1.0, abs=0.2)  # pulled to the sweep's end
    strict = _mechanism(min_score=0.99)
    fine = satellite.cut_tile((truth.x_m, truth.y_m), strict.tile_px, strict.grid_mpp)
    weak = align_heading(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), start, fine.image, strict)
    assert not weak.accepted and weak.yaw_rad == start and 0 < weak.score < 0.99


@pytest.mark.slow
def test_a_sweep_over_the_prior_range_finds_a_heading_the_start_sweep_cannot_reach(town_frames):
    """A start 12 deg off the truth (the histogram's gross errors; the prior 6 deg off): +-5 deg about it never
    reaches the truth and the start stands, while ``sweep="prior"`` (+-11 deg about the prior) lands within
    1 deg on most frames; where it is not trusted (an impossible ``min_score``) the start stands, moved into the
    prior's range."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    near_start, near_prior = [], []
    for k, frame in enumerate(frames):
        truth = frame.ground_truth
        sign = 1.0 if k % 2 else -1.0
        prior_yaw, start = truth.yaw_rad + math.radians(6.0 * sign), truth.yaw_rad + math.radians(12.0 * sign)
        args = (frame.image, frame.K, frame.T_cam_body, body_height_m(frame), prior_yaw, start)
        config = _mechanism(gradient_power=0.0, min_score=0.1)
        fine = satellite.cut_tile((truth.x_m + 7.0, truth.y_m - 5.0), config.tile_px, config.grid_mpp).image
        for sweep, errors in (("start", near_start), ("prior", near_prior)):
            yaw = heading_within_prior_rad(*args, fine, 10.0, dataclasses.replace(config, sweep=sweep))
            errors.append(abs(math.degrees(math.remainder(yaw - truth.yaw_rad, 2 * math.pi))))
        strict = dataclasses.replace(config, sweep="prior", min_score=0.99)
        assert heading_within_prior_rad(*args, fine, 10.0, strict) == pytest.approx(start, abs=1e-12)
        assert heading_within_prior_rad(*args, fine, 3.0, strict) == pytest.approx(prior_yaw + math.radians(3.0 * sign), abs=1e-9)
    assert min(near_start) > 6.0, np.round(near_start, 2)
    assert np.mean(np.array(near_prior) <= 1.0) >= 0.75 and np.median(near_prior) < 0.6, np.round(near_prior, 2)


def _prior_sweep_errors_deg(town_frames, *configs: EdgeAlignmentConfig) -> list[np.ndarray]:
    """For each config, the prior sweep's heading error (deg) on the tiny town's frames, each prior 6 deg off (either
    way in turn) and its crop cut 7 m east and 5 m south of the truth."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    errors: list[list[float]] = [[] for _ in configs]
    for k, frame in enumerate(frames):
        truth = frame.ground_truth
        prior_yaw = truth.yaw_rad + math.radians(6.0 if k % 2 else -6.0)
        crop = satellite.cut_tile((truth.x_m + 7.0, truth.y_m - 5.0), configs[0].tile_px, configs[0].grid_mpp).image
        for found, config in zip(errors, configs):
            yaw = heading_within_prior_rad(
                frame.image, frame.K, frame.T_cam_body, body_height_m(frame), prior_yaw, prior_yaw, crop, 10.0, config
            )
            found.append(math.degrees(math.remainder(yaw - truth.yaw_rad, 2 * math.pi)))
    return [np.array(e) for e in errors]


@pytest.mark.slow
def test_a_coarse_sweep_on_coarser_cells_finds_the_headings_the_full_resolution_one_finds(town_frames):
    """``coarse_grid_mpp`` 0.4 (the coarse sweep's views and crop at twice the cell size, the fine sweep as
    before): on priors 6 deg and 7-9 m off, as many frames land within 1 deg, and each heading stays within
    a fine step or two of the full-resolution sweep's. Its level keeps the view's margin in metres."""
    full = _mechanism(gradient_power=0.0, min_score=0.1, sweep="prior")
    coarse = dataclasses.replace(full, coarse_grid_mpp=0.4)
    level = coarse.coarse_level()
    assert (level.grid_mpp, level.mask_margin_px, level.search_m, level.tile_px) == (0.4, 2, full.search_m, full.tile_px // 2)
    assert full.coarse_level() is full
    full_deg, coarse_deg = _prior_sweep_errors_deg(town_frames, full, coarse)
    assert np.mean(np.abs(coarse_deg) <= 1.0) >= np.mean(np.abs(full_deg) <= 1.0) - 1e-9, (full_deg.round(2), coarse_deg.round(2))
    assert np.median(np.abs(coarse_deg - full_deg)) <= 2 * full.step_deg, (full_deg.round(2), coarse_deg.round(2))
    with pytest.raises(ValueError, match="coarse_grid_mpp: 0.1; expected None or at least grid_mpp"):
        EdgeAlignmentConfig(coarse_grid_mpp=0.1)


@pytest.mark.slow
def test_the_fine_sweep_about_the_coarse_translations_finds_the_full_searchs_headings(town_frames):
    """The shipped fine sweep searches +-2 m about the coarse sweep's three best translations instead of every
    translation: on priors 6 deg and 7-9 m off, as many frames land within 1 deg and most headings are the same."""
    shipped = EdgeAlignmentConfig()
    assert (shipped.fine_search_m, shipped.fine_peaks) == (2.0, 3)
    full = dataclasses.replace(shipped, fine_search_m=None)
    full_deg, shipped_deg = _prior_sweep_errors_deg(town_frames, full, shipped)
    assert np.mean(np.abs(shipped_deg) <= 1.0) >= np.mean(np.abs(full_deg) <= 1.0) - 1e-9, (full_deg.round(2), shipped_deg.round(2))
    assert np.mean(np.abs(shipped_deg - full_deg) < 1e-6) >= 0.75, (full_deg.round(2), shipped_deg.round(2))


def test_the_fine_sweep_reads_its_own_range_and_span(town_frames, monkeypatch):
    """``fine_range_m`` and ``fine_span_deg``: the coarse sweep reads the cells within ``range_m`` at every
    coarse step, the fine sweep those within ``fine_range_m`` at every fine step within ``fine_span_deg`` of the
    coarse sweep's best heading (by default +-``coarse_step_deg``, the cells within ``range_m``); the heading and
    score returned are the fine sweep's. Off the synthetic drive, the fine sweep over nearer cells still lands
    within 1 deg of the truth."""
    import localizer.edge_alignment as ea
    from localizer.data import body_height_m

    calls = []
    peaks = ea.alignment_peaks

    def recording(views, masks, satellite, config, used_range_m=None, *rest):
        got = peaks(views, masks, satellite, config, used_range_m, *rest)
        calls.append((len(views), used_range_m, got[0][:, 0]))
        return got

    monkeypatch.setattr(ea, "alignment_peaks", recording)
    frames, satellite = town_frames
    frame = frames[1]
    truth = frame.ground_truth
    base = _mechanism(gradient_power=0.0, min_score=0.1)
    crop = satellite.cut_tile((truth.x_m + 4.0, truth.y_m - 3.0), base.tile_px, base.grid_mpp).image
    start = truth.yaw_rad + math.radians(2.0)
    args = (frame.image, frame.K, frame.T_cam_body, body_height_m(frame), start, crop)
    default = align_heading(*args, base)
    assert [(n, r) for n, r, _ in calls] == [(11, None), (9, None)]  # +-5 deg by 1, then +-1 deg by 0.25
    split = dataclasses.replace(base, fine_range_m=20.0, fine_span_deg=2.0)
    calls.clear()
    result = align_heading(*args, split)
    (n_coarse, r_coarse, coarse), (n_fine, r_fine, fine) = calls
    assert (n_coarse, r_coarse, r_fine) == (11, None, 20.0)
    best = -5 + int(np.argmax(coarse))  # the coarse heading, in degrees from the start
    assert n_fine == len([d for d in np.arange(-8, 9) * 0.25 + best if abs(d) <= 5 + 1e-9])  # +-2 deg, inside the sweep
    assert result.score == pytest.approx(float(fine.max()), abs=1e-12)
    assert abs(math.degrees(math.remainder(result.aligned_yaw_rad - truth.yaw_rad, 2 * math.pi))) < 1.0
    assert abs(math.degrees(math.remainder(default.aligned_yaw_rad - truth.yaw_rad, 2 * math.pi))) < 1.0
    with pytest.raises(ValueError, match=r"fine_range_m: 40.0; expected None or a number in \(0, range_m = 35.0\]"):
        EdgeAlignmentConfig(fine_range_m=40.0)
    with pytest.raises(ValueError, match="fine_span_deg: 0; expected None or a positive number"):
        EdgeAlignmentConfig(fine_span_deg=0)


def test_coarse_halvings_add_the_headings_half_a_step_either_side_of_the_best(town_frames, monkeypatch):
    """``coarse_halvings`` 1 with coarse steps of 2 deg over +-5 deg: the sweep scores -4..4 by 2, then the two
    headings 1 deg either side of the best, then the fine sweep about the best of all seven; off the synthetic
    drive, the heading lands within 1 deg of the truth."""
    import localizer.edge_alignment as ea
    from localizer.data import body_height_m

    swept = []
    project = ea._project

    def recording(gray, K, T, h, yaws_rad, config, used_range_m=None):
        swept.append((config.grid_mpp, np.round(np.degrees(np.asarray(yaws_rad) - start), 6).tolist()))
        return project(gray, K, T, h, yaws_rad, config, used_range_m)

    monkeypatch.setattr(ea, "_project", recording)
    frames, satellite = town_frames
    frame = frames[1]
    truth = frame.ground_truth
    config = _mechanism(gradient_power=0.0, min_score=0.1, coarse_step_deg=2.0, coarse_halvings=1, fine_span_deg=1.0)
    crop = satellite.cut_tile((truth.x_m + 4.0, truth.y_m - 3.0), config.tile_px, config.grid_mpp).image
    start = truth.yaw_rad + math.radians(2.6)
    result = align_heading(frame.image, frame.K, frame.T_cam_body, body_height_m(frame), start, crop, config)
    (_, coarse), (_, halves), (_, fine) = swept
    assert coarse == [-4.0, -2.0, 0.0, 2.0, 4.0]
    assert len(halves) == 2 and halves[1] - halves[0] == pytest.approx(2.0) and (halves[0] + 1.0) in coarse
    assert len(fine) == 9 and (fine[4] in coarse or fine[4] in halves)
    assert abs(math.degrees(math.remainder(result.aligned_yaw_rad - truth.yaw_rad, 2 * math.pi))) < 1.0
    with pytest.raises(ValueError, match="EdgeAlignmentConfig.coarse_halvings: -1; expected a whole number >= 0"):
        EdgeAlignmentConfig(coarse_halvings=-1)


def test_the_start_heading_is_computed_only_where_the_prior_sweep_needs_it(town_frames):
    """Given as a function, the edge-orientation heading is called once where the prior sweep's alignment is
    not trusted and never where it is; the start sweep always needs it."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    frame = frames[0]
    truth = frame.ground_truth
    calls = []

    def start() -> float:
        calls.append(1)
        return truth.yaw_rad + math.radians(2.0)

    args = (frame.image, frame.K, frame.T_cam_body, body_height_m(frame), truth.yaw_rad + math.radians(3.0), start)
    config = _mechanism(gradient_power=0.0, min_score=0.1, sweep="prior")
    crop = satellite.cut_tile((truth.x_m, truth.y_m), config.tile_px, config.grid_mpp).image
    trusted = heading_within_prior_rad(*args, crop, 10.0, config)
    assert not calls and abs(math.degrees(math.remainder(trusted - truth.yaw_rad, 2 * math.pi))) < 1.0
    assert heading_within_prior_rad(*args, crop, 10.0, dataclasses.replace(config, min_score=0.99)) == start()
    assert len(calls) == 2
    heading_within_prior_rad(*args, crop, 10.0, dataclasses.replace(config, sweep="start"))
    assert len(calls) == 3


def test_the_batch_form_aligns_each_frame_against_its_own_resampled_tile(town_frames):
    """The training step's batch call equals the per-frame call on the tiles resampled to the crop, within the prior's range."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    g, config = cpu_config().geometry, _mechanism()
    frames = frames[:2]
    priors = [f.ground_truth.yaw_rad + math.radians(d) for f, d in zip(frames, (4.0, -3.0))]
    tiles = [satellite.cut_tile((f.ground_truth.x_m - 6.0, f.ground_truth.y_m), g.satellite_px, g.satellite_mpp) for f in frames]
    one_by_one = [
        edge_alignment_heading_rad(
            f.image,
            f.K,
            f.T_cam_body,
            body_height_m(f),
            p,
            resample_tile(t.image, g.satellite_mpp, config.tile_px, config.grid_mpp),
            config,
        )
        for f, p, t in zip(frames, priors, tiles)
    ]

    def batch(images):
        return torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255.0 for i in images])

    prior = torch.tensor(priors, dtype=torch.float64)
    batched = edge_alignment_batch(
        batch([f.image for f in frames]),
        torch.tensor(np.stack([f.K for f in frames]), dtype=torch.float32),
        torch.tensor(np.stack([f.T_cam_body for f in frames]), dtype=torch.float32),
        torch.tensor([body_height_m(f) for f in frames]),
        prior,
        prior,
        batch([t.image for t in tiles]),
        g.satellite_mpp,
        10.0,
        config,
    )
    assert batched.numpy() == pytest.approx(np.array(one_by_one), abs=1e-4)


@pytest.mark.slow
def test_the_localizer_registers_at_the_aligned_heading(town_frames):
    """``heading="edges"`` (the shipped weights' config): the registration's heading is the histogram's estimate
    aligned against the detail tile; without one, against the tile resampled; a detail tile of the wrong size
    or centre is refused, naming what it expected."""
    from localizer.checkpoint import SHIPPED_WEIGHTS
    from localizer.data import body_height_m
    from localizer.registration import Localizer
    from sequences.geometry import PlanarPose

    frames, satellite = town_frames
    edges = Localizer.from_checkpoint(SHIPPED_WEIGHTS)
    assert edges.config.heading == "edges" and edges.detail_tile_spec() == (630, 0.2)
    assert Localizer.from_checkpoint(SHIPPED_WEIGHTS, heading="structure").detail_tile_spec() is None
    g, ea = edges.config.geometry, edges.config.edge_alignment
    frame = frames[2]
    truth = frame.ground_truth
    prior = PlanarPose(truth.x_m + 8.0, truth.y_m - 5.0, truth.yaw_rad + math.radians(6.0))
    tile = satellite.cut_tile((prior.x_m, prior.y_m), g.satellite_px, g.satellite_mpp)
    detail = satellite.cut_tile((prior.x_m, prior.y_m), ea.tile_px, ea.grid_mpp)
    reg = edges.register(frame, tile, prior=prior, detail_tile=detail)
    start = structure_heading_rad(
        frame.image, frame.K, frame.T_cam_body, body_height_m(frame), prior.yaw_rad, tile.image, g.satellite_mpp, 10.0
    )
    assert ea.sweep == "prior"
    expected = heading_within_prior_rad(
        frame.image, frame.K, frame.T_cam_body, body_height_m(frame), prior.yaw_rad, start, detail.image, 10.0, ea
    )
    assert reg.yaw_rad == pytest.approx(math.remainder(expected, 2 * math.pi), abs=1e-9)
    assert reg.regressor_pose is None
    coarse = edges.register(frame, tile, prior=prior)
    expected = heading_within_prior_rad(
        frame.image,
        frame.K,
        frame.T_cam_body,
        body_height_m(frame),
        prior.yaw_rad,
        start,
        resample_tile(tile.image, g.satellite_mpp, ea.tile_px, ea.grid_mpp),
        10.0,
        ea,
    )
    assert coarse.yaw_rad == pytest.approx(math.remainder(expected, 2 * math.pi), abs=1e-9)
    small = satellite.cut_tile((prior.x_m, prior.y_m), 200, ea.grid_mpp)
    with pytest.raises(ValueError, match=r"detail tile is \(200, 200\) px at 0.2 m/px; the 'edges' heading expects 630 px"):
        edges.register(frame, tile, prior=prior, detail_tile=small)
    shifted = satellite.cut_tile((prior.x_m + 3.0, prior.y_m), ea.tile_px, ea.grid_mpp)
    with pytest.raises(ValueError, match="not centred on the same point"):
        edges.register(frame, tile, prior=prior, detail_tile=shifted)
