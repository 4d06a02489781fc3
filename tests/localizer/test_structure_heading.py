"""``localizer.structure_heading``: edge-orientation histograms, their relative rotation, and the heading they
give on synthetic drives, against known answers."""

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch

from localizer.config import LocalizerConfig, cpu_config
from localizer.structure_heading import (
    StructureHeadingConfig,
    at_reference_resolution,
    histogram_rotation_deg,
    orientation_histogram,
    satellite_histogram,
    structure_heading_batch,
    structure_heading_rad,
)


def _scene(seed: int = 0, size: int = 400) -> np.ndarray:
    """A gray image of random rectangles and long lines (edges at many orientations), float32 in [0, 1]."""
    rng = np.random.default_rng(seed)
    image = np.full((size, size), 0.5, np.float32)
    for _ in range(25):
        centre = tuple(float(v) for v in rng.uniform(60, size - 60, 2))
        box = cv2.boxPoints((centre, tuple(float(v) for v in rng.uniform(20, 80, 2)), float(rng.uniform(0, 180))))
        cv2.fillConvexPoly(image, box.astype(np.int32), float(rng.uniform(0, 1)))
    for _ in range(6):
        p, q = rng.uniform(0, size, 2), rng.uniform(0, size, 2)
        cv2.line(image, tuple(int(v) for v in p), tuple(int(v) for v in q), float(rng.uniform(0, 1)), 3)
    return cv2.GaussianBlur(image, (0, 0), 1.0)


def _disc(size: int, radius_px: float) -> np.ndarray:
    rows, cols = np.mgrid[0:size, 0:size]
    return (np.hypot(cols - size / 2 + 0.5, rows - size / 2 + 0.5) < radius_px).astype(np.float32)


def test_stripes_put_the_histogram_peak_at_their_edge_normal():
    """Stripes whose intensity varies along the direction 30 deg CCW from east (north up): the peak bin is 30 deg."""
    rows, cols = np.mgrid[0:200, 0:200].astype(np.float32)
    east, north = cols, -rows
    a = math.radians(30.0)
    image = (0.5 + 0.5 * np.sin((east * math.cos(a) + north * math.sin(a)) / 4.0)).astype(np.float32)
    hist = orientation_histogram(image, np.ones_like(image), bin_deg=0.25, smooth_deg=1.0)
    assert hist.shape == (720,) and abs(float(hist.mean())) < 1e-6 * float(np.abs(hist).max())
    assert int(np.argmax(hist)) * 0.25 == pytest.approx(30.0, abs=0.5)


def test_the_tile_histogram_is_taken_at_the_reference_resolution_whatever_the_tile():
    """A 0.2-m tile is averaged 2 x 2 to the 0.4-m reference before its edges are taken: its histogram is the
    one of that 0.4-m tile, bit for bit; a tile at the reference is used as given; None keeps the finer tile."""
    fine = (np.stack([_scene(3, 512)] * 3, axis=-1) * 255).astype(np.uint8)
    coarse = fine.reshape(256, 2, 256, 2, 3).astype(np.float32).mean(axis=(1, 3)).round().astype(np.uint8)
    config = StructureHeadingConfig()
    assert config.reference_mpp == 0.4
    resized, mpp = at_reference_resolution(fine, 0.2, 0.4)
    assert resized.shape == (256, 256, 3) and mpp == pytest.approx(0.4)
    assert np.abs(resized.astype(int) - coarse.astype(int)).max() <= 1  # the 2 x 2 mean (cv2 rounds its own way)
    assert at_reference_resolution(coarse, 0.4, 0.4)[0] is coarse
    np.testing.assert_array_equal(satellite_histogram(fine, 0.2, config), satellite_histogram(resized, 0.4, config))
    as_given = satellite_histogram(fine, 0.2, dataclasses.replace(config, reference_mpp=None))
    assert not np.allclose(as_given, satellite_histogram(fine, 0.2, config))


@pytest.mark.parametrize("delta_deg", [-7.3, -2.0, 0.6, 4.4, 9.1])
def test_a_view_turned_by_the_heading_error_gives_that_error_back(delta_deg):
    """A view laid out at the prior heading when the true heading is the prior's plus delta shows the world
    turned by -delta (clockwise): the histograms' relative rotation is delta, to a fraction of a degree."""
    scene = _scene()
    # cv2's positive angle turns the picture counter-clockwise as seen, which is counter-clockwise north-up too.
    turn = cv2.getRotationMatrix2D((199.5, 199.5), -delta_deg, 1.0)
    view = cv2.warpAffine(scene, turn, (400, 400), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    weight = _disc(400, 150)
    query = orientation_histogram(view, weight, 0.25, 1.0)
    reference = orientation_histogram(scene, weight, 0.25, 1.0)
    assert histogram_rotation_deg(query, reference, max_deg=10.0, bin_deg=0.25) == pytest.approx(delta_deg, abs=0.3)


def test_mismatched_inputs_are_refused_naming_the_shapes():
    with pytest.raises(ValueError, match=r"image \(4, 4\) and weights \(4, 5\)"):
        orientation_histogram(np.zeros((4, 4), np.float32), np.zeros((4, 5), np.float32), 0.25, 1.0)
    with pytest.raises(ValueError, match="720 and 360 bins|histograms of"):
        histogram_rotation_deg(np.zeros(720), np.zeros(360), 10.0, 0.25)


def test_the_heading_setting_is_checked_and_format_1_configs_without_it_read_as_the_regressor():
    from localizer.checkpoint import migrate_config

    old = cpu_config().to_dict()
    del old["heading"], old["structure_heading"]
    assert LocalizerConfig.from_dict(migrate_config(old, version=1)).heading == "regressor"  # what format 1 meant
    assert LocalizerConfig.from_dict(old).heading == "edges"  # today's default, the shipped weights' heading
    with pytest.raises(ValueError, match="LocalizerConfig.heading: 'compass'; expected one of regressor, structure"):
        dataclasses.replace(cpu_config(), heading="compass")


def test_on_a_synthetic_drive_the_edges_find_the_heading_whatever_the_shift(town_frames):
    """Priors 6 deg off the true heading (either way) and 12 m off its position: the estimate lands within
    about a degree of the truth, for most frames, without knowing where the camera is."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    g = cpu_config().geometry
    errors_deg = []
    for k, frame in enumerate(frames):
        truth = frame.ground_truth
        offset = math.radians(6.0 if k % 2 else -6.0)
        centre = (truth.x_m + 12.0 * math.cos(k), truth.y_m + 12.0 * math.sin(k))
        tile = satellite.cut_tile(centre, g.satellite_px, g.satellite_mpp)
        yaw = structure_heading_rad(
            frame.image,
            frame.K,
            frame.T_cam_body,
            body_height_m(frame),
            truth.yaw_rad + offset,
            tile.image,
            g.satellite_mpp,
            max_yaw_deg=10.0,
        )
        errors_deg.append(abs(math.degrees(math.remainder(yaw - truth.yaw_rad, 2 * math.pi))))
    errors_deg = np.array(errors_deg)
    assert float(np.median(errors_deg)) < 1.5, errors_deg.round(2)
    assert float(np.mean(errors_deg < 3.0)) >= 0.75, errors_deg.round(2)


def test_the_batch_form_gives_each_frame_its_own_heading(town_frames):
    """The training step's batch call equals the per-frame call on the same pixels."""
    from localizer.data import body_height_m

    frames, satellite = town_frames
    g = cpu_config().geometry
    frames = frames[:3]
    priors = [f.ground_truth.yaw_rad + math.radians(d) for f, d in zip(frames, (5.0, -3.0, 8.0))]
    tiles = [satellite.cut_tile((f.ground_truth.x_m + 5.0, f.ground_truth.y_m), g.satellite_px, g.satellite_mpp) for f in frames]
    one_by_one = [
        structure_heading_rad(f.image, f.K, f.T_cam_body, body_height_m(f), p, t.image, g.satellite_mpp, 10.0)
        for f, p, t in zip(frames, priors, tiles)
    ]

    def batch(images):
        return torch.stack([torch.from_numpy(i).permute(2, 0, 1).float() / 255.0 for i in images])

    batched = structure_heading_batch(
        batch([f.image for f in frames]),
        torch.tensor(np.stack([f.K for f in frames]), dtype=torch.float32),
        torch.tensor(np.stack([f.T_cam_body for f in frames]), dtype=torch.float32),
        torch.tensor([body_height_m(f) for f in frames]),
        torch.tensor(priors, dtype=torch.float64),
        batch([t.image for t in tiles]),
        g.satellite_mpp,
        10.0,
    )
    assert batched.numpy() == pytest.approx(np.array(one_by_one), abs=1e-4)
    assert len({round(float(v), 4) for v in batched}) == 3


def test_the_localizer_registers_at_the_structure_heading_when_asked(town_frames):
    """The shipped weights at ``heading="structure"``: the registration's heading is the edge
    estimate (the regressor still reports its own, which ``heading="regressor"`` registers at), and per-area
    features without their tile are refused, saying why."""
    from localizer.checkpoint import SHIPPED_WEIGHTS
    from localizer.data import body_height_m
    from localizer.registration import Localizer
    from sequences.geometry import PlanarPose

    frames, satellite = town_frames
    regressor = Localizer.from_checkpoint(SHIPPED_WEIGHTS, heading="regressor")
    structure = Localizer.from_checkpoint(SHIPPED_WEIGHTS, heading="structure")
    assert regressor.config.heading == "regressor" and structure.config.heading == "structure"
    g = structure.config.geometry
    frame = frames[2]
    truth = frame.ground_truth
    prior = PlanarPose(truth.x_m + 8.0, truth.y_m - 5.0, truth.yaw_rad + math.radians(7.0))
    tile = satellite.cut_tile((prior.x_m, prior.y_m), g.satellite_px, g.satellite_mpp)
    by_regressor = regressor.register(frame, tile, prior=prior)
    by_structure = structure.register(frame, tile, prior=prior)
    expected = structure_heading_rad(
        frame.image, frame.K, frame.T_cam_body, body_height_m(frame), prior.yaw_rad, tile.image, g.satellite_mpp, 10.0
    )
    assert by_structure.yaw_rad == pytest.approx(math.remainder(expected, 2 * math.pi), abs=1e-9)
    assert by_regressor.yaw_rad == pytest.approx(by_regressor.regressor_pose.yaw_rad, abs=1e-9)
    # The rotation stage runs only where asked (g2s evaluate's regressor row) when the heading is not its own.
    assert by_structure.regressor_pose is None
    asked = structure.register(frame, tile, prior=prior, regressor=True)
    assert asked.regressor_pose == by_regressor.regressor_pose and asked.yaw_rad == by_structure.yaw_rad
    area = structure.area_features(satellite)
    with pytest.raises(ValueError, match="'structure' heading reads the satellite tile's pixels"):
        structure.register(frame, None, prior=prior, features=area.tile((prior.x_m, prior.y_m)))
    # Per-area features without the rotation stage's: enough for the structure heading, refused for the regressor.
    features = area.tile((prior.x_m, prior.y_m), rotation=False)
    snapped = satellite.cut_tile(features.centre_en, g.satellite_px, g.satellite_mpp)
    assert features.rotation is None and structure.register(frame, snapped, prior=prior, features=features).regressor_pose is None
    with pytest.raises(ValueError, match="holds none of its own|hold none of its own"):
        regressor.register(frame, None, prior=prior, features=features)


@pytest.mark.slow
def test_the_papers_table_gives_both_baselines_the_true_heading_whatever_the_methods(tiny_town):
    """``g2s evaluate``'s rows: the grey-level and the gradient-magnitude baselines register at the true heading
    (yaw error 0), so they read the same whichever heading the method takes, and the two differ from each other;
    with the rotation stage's heading, the method's yaw figures are the regressor's."""
    from localizer.checkpoint import SHIPPED_WEIGHTS
    from localizer.evaluate import evaluate

    yaw_keys = ("yaw_within_1deg", "yaw_within_3deg", "yaw_median_deg")
    structure = evaluate([tiny_town.out], SHIPPED_WEIGHTS, every=4, heading="structure")
    regressor = evaluate([tiny_town.out], SHIPPED_WEIGHTS, every=4, heading="regressor")
    assert structure["prior"]["frames"] == regressor["prior"]["frames"] >= 5
    for row in ("baseline_raw_ncc", "baseline_edges_ncc"):
        assert structure[row]["yaw_within_1deg"] == 1.0 and structure[row]["yaw_median_deg"] == pytest.approx(0.0, abs=1e-9)
        assert structure[row] == regressor[row]
    assert structure["baseline_raw_ncc"] != structure["baseline_edges_ncc"]
    for key in yaw_keys:
        assert regressor["method"][key] == regressor["regressor"][key]
    # The structure heading is closer to the truth than the prior under the paper's +-10 deg protocol.
    assert structure["method"]["yaw_median_deg"] < structure["prior"]["yaw_median_deg"]
