"""Generator version 3's effects, each seen in the files ``g2s synth`` writes, and each switchable on its own."""

import json
import math

import numpy as np
import pytest
import rasterio

from sequences.images import read_rgb
from sequences.synthetic.effects import WorldEffects
from sequences.synthetic.labels import DRIVABLE_LABELS, Label
from sequences.synthetic.presets import get_preset
from sequences.synthetic.synth import synthesize

SEED, FRAMES, SIZE_M = 61, 6, 300
MPP = get_preset("cpu").orthophoto_mpp


def _town(root, name, version, without=()):
    return synthesize(
        root / name, seed=SEED, frames=FRAMES, write_labels=True, town_size_m=SIZE_M, generator_version=version, without=without
    )


@pytest.fixture(scope="module")
def towns(tmp_path_factory):
    root = tmp_path_factory.mktemp("v3")
    return {
        "v2": _town(root, "v2", 2),
        "v3": _town(root, "v3", 3),
        "off": _town(root, "off", 3, WorldEffects.names()),
        "no_day": _town(root, "no_day", 3, ("satellite_day",)),
        "no_relief": _town(root, "no_relief", 3, ("relief",)),
    }


def _manifest(summary) -> dict:
    return json.loads((summary.out / "town.json").read_text())


def _map(summary) -> tuple[np.ndarray, np.ndarray]:
    """The written orthophoto (H, W, 3) and its labels (H, W)."""
    with rasterio.open(summary.out / "map" / "orthophoto.tif") as f:
        rgb = np.transpose(f.read(), (1, 2, 0))
    with rasterio.open(summary.out / "map" / "labels.tif") as f:
        labels = f.read(1)
    return rgb, labels


def _frames(summary, sensor="image_02"):
    data = summary.drives[0] / sensor / "data"
    return [read_rgb(p) for p in sorted(data.glob("*.png"))]


def test_switches_name_the_effects_and_refuse_unknown_ones():
    assert not any(WorldEffects.for_version(2).as_dict().values())
    assert all(WorldEffects.for_version(3).as_dict().values())
    with pytest.raises(ValueError, match="relief"):
        WorldEffects().without(["haze"])
    with pytest.raises(ValueError, match="expected one of 2, 3"):
        WorldEffects.for_version(4)


@pytest.mark.slow
def test_version_3_with_every_effect_off_writes_version_2(towns):
    rgb2, labels2 = _map(towns["v2"])
    rgb_off, labels_off = _map(towns["off"])
    assert np.array_equal(rgb2, rgb_off) and np.array_equal(labels2, labels_off)
    assert all(np.array_equal(a, b) for a, b in zip(_frames(towns["v2"]), _frames(towns["off"])))
    m = _manifest(towns["v3"])
    assert m["generator_version"] == 3 and all(m["world_effects"].values())
    assert _manifest(towns["off"])["world_effects"] == {n: False for n in WorldEffects.names()}


@pytest.mark.slow
def test_relief_shows_the_facades_and_moves_the_roofs_along_the_lean(towns):
    view = _manifest(towns["v3"])["satellite_view"]
    _, labels = _map(towns["v3"])
    _, flat = _map(towns["no_relief"])
    assert (flat == Label.FACADE).sum() == 0 < (labels == Label.FACADE).sum()
    az = math.radians(view["lean_azimuth_deg"])
    tan = math.tan(math.radians(view["off_nadir_deg"]))
    roofs, roofs0 = labels == Label.ROOF, flat == Label.ROOF

    def overlap(height_m: float) -> float:  # the true-ortho roofs moved by height_m's lean, against the written ones
        d = height_m * tan / MPP
        moved = np.roll(roofs0, (-round(d * math.sin(az)), round(d * math.cos(az))), axis=(0, 1))
        return float((moved & roofs).sum() / roofs.sum())

    heights = np.arange(0.0, 30.0, 1.0)
    scores = [overlap(h) for h in heights]
    best = float(heights[int(np.argmax(scores))])
    assert 5.0 <= best <= 25.0  # the roofs moved along the lean by a building's height times the tangent
    assert max(scores) > scores[0] + 0.1 and max(scores) > overlap(-best) + 0.1


@pytest.mark.slow
def test_the_satellites_other_day_inverts_the_contrast_of_the_classes_it_names(towns):
    day = _manifest(towns["v3"])["satellite_day"]
    assert day["inverted"], "seed 61 inverts at least one class"
    rgb, labels = _map(towns["v3"])
    rgb0, labels0 = _map(towns["no_day"])
    grey, grey0 = rgb.mean(axis=2), rgb0.mean(axis=2)

    def contrast(g, lab, name):
        return math.log(g[lab == Label[name]].mean() / g[lab == Label.ROAD].mean())

    for name in day["inverted"]:
        assert contrast(grey, labels, name) * contrast(grey0, labels0, name) < 0, name
    assert day["faded_markings"] > 0 and day["patches"] > 0


@pytest.mark.slow
def test_the_cars_camera_the_vehicle_ahead_and_the_furniture_are_in_the_drive(towns):
    v3, plain = _frames(towns["v3"]), _frames(towns["no_day"])
    assert len(v3) == FRAMES
    record = _manifest(towns["v3"])["drive_cameras"][0]
    assert record["real_camera"]["jpeg_quality_range"][0] >= 55
    labels = np.stack(_frames(towns["v3"], "semantic_02"))[..., 0]
    assert (labels == Label.FURNITURE).any()
    _, map_labels = _map(towns["v3"])
    assert (map_labels == Label.FURNITURE).any()
    off = _frames(towns["off"], "semantic_02")
    assert not any((f[..., 0] == Label.FURNITURE).any() for f in off)
    assert _manifest(towns["v3"])["street_furniture_items"] > 0
    truth = [np.loadtxt(p) for p in sorted((towns["v3"].drives[0] / "oxts" / "data").glob("*.txt"))]
    pitch_roll = np.array([[r[4], r[3]] for r in truth])  # OXTS: roll is field 3, pitch field 4
    assert 0.0 < np.abs(pitch_roll).max() < np.deg2rad(5.0)
    assert not any(np.loadtxt(p)[3:5].any() for p in (towns["off"].drives[0] / "oxts" / "data").glob("*.txt"))
    altitude = np.array([r[2] for r in truth])
    assert np.ptp(altitude) > 0.01  # the drive climbs and descends the terrain
    assert _manifest(towns["v3"])["terrain"]["kerb_height_m"] > 0.05
    assert all(np.array_equal(a.shape, b.shape) for a, b in zip(v3, plain))


@pytest.mark.slow
def test_no_furniture_stands_on_the_carriageway(towns):
    from sequences.synthetic.town import TownConfig, generate_town

    town = generate_town(SEED, TownConfig(size_m=SIZE_M, street_furniture=True))
    items = town.street_furniture
    assert len(items) > 20
    cols, rows = town.ground_grid.en_to_pixel(
        np.array([it.box.centre_xy[0] for it in items]), np.array([it.box.centre_xy[1] for it in items])
    )
    h, w = town.ground_labels.shape
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    under = town.ground_labels[np.round(rows[inside]).astype(int), np.round(cols[inside]).astype(int)]
    assert not np.isin(under, list(DRIVABLE_LABELS)).any()


def test_synth_refuses_an_unknown_version_or_effect_in_one_line_before_making_anything(tmp_path):
    from typer.testing import CliRunner

    from fusion.cli import app

    for args, expected in (
        (["--generator-version", "4"], "expected one of 2, 3"),
        (["--generator-version", "3", "--without", "haze"], "unknown world effect haze"),
    ):
        result = CliRunner().invoke(app, ["synth", "--out", str(tmp_path / "town"), "--frames", "2", *args])
        assert result.exit_code == 2, result.output
        assert expected in result.output and "Traceback" not in result.output
        assert not (tmp_path / "town").exists()


def test_the_commands_help_names_every_effect():
    from typer.testing import CliRunner

    from fusion.cli import app

    text = " ".join(CliRunner().invoke(app, ["synth", "--help"], env={"COLUMNS": "400"}).output.split())
    assert all(name in text for name in WorldEffects.names()), text
