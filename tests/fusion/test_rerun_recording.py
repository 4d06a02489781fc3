"""The rerun recording as a user opens it: read back from the .rrd, its blueprint (views, time panel, map bounds)
and the components that decide how it looks (draw orders, labels, series colours). A tiny recording made through
``RerunRecorder.log_refinement`` from a few synthetic frames, no network and no refinement."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from fusion.measurement import PoseMeasurement
from fusion.viz.plots import ROW_COLOURS
from fusion.viz.render_recording import write_frame_png
from fusion.viz.rerun import DRAW_ORDER, ERROR_FIGURES, RerunRecorder, entity_paths, read_blueprint
from localizer.config import GeometryConfig
from localizer.correlation import CorrelationGrid
from localizer.registration import Registration, RegistrationViews
from sequences.geometry import PlanarPose
from sequences.local_frame import LocalFrame
from sequences.satellite_map import SatelliteMap, SatelliteTile, TileGrid

pytestmark = pytest.mark.slow  # a recording written and read back (about 6 s): the full suite runs them

FRAMES = 5
ROOT = "tiny_drive"
GEOMETRY = GeometryConfig(satellite_px=64, satellite_mpp=0.5)


class _GradientMap(SatelliteMap):
    """A satellite 'map' whose pixel colours are a function of east/north (covers everything)."""

    def __init__(self, local_frame: LocalFrame) -> None:
        self.local_frame, self.name = local_frame, "gradient"

    def cut_tile(self, centre_en, size_px, metres_per_pixel, allow_outside: bool = False) -> SatelliteTile:
        h, w = (size_px, size_px) if np.isscalar(size_px) else size_px
        grid = TileGrid((float(centre_en[0]), float(centre_en[1])), (int(h), int(w)), float(metres_per_pixel))
        cols, rows = np.meshgrid(np.arange(w), np.arange(h))
        east, north = grid.pixel_to_en(cols, rows)
        image = np.stack([(east * 3) % 256, (north * 3) % 256, np.full_like(east, 90)], axis=-1).astype(np.uint8)
        return SatelliteTile(image, grid)

    def covers(self, grid: TileGrid) -> bool:
        return True


@dataclass
class _Frame:
    image: np.ndarray

    @property
    def image_size_wh(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


class _Log:
    """What the recorder reads of a drive log: name, local frame, priors, timestamps, frames."""

    name = ROOT

    def __init__(self, truth: np.ndarray) -> None:
        self.local_frame = LocalFrame(48.2, 16.37)
        self._prior = truth + np.array([1.5, -2.0, 0.02])
        self.timestamps_s = 1.7e9 + 0.1 * np.arange(len(truth))

    def prior_poses(self) -> np.ndarray:
        return self._prior

    def __getitem__(self, i: int) -> _Frame:
        return _Frame(np.full((24, 48, 3), 40 + 30 * i, np.uint8))


def _registration(i: int, pose: np.ndarray) -> Registration:
    similarity = np.random.default_rng(i).random((9, 9)).astype(np.float32)
    views = RegistrationViews(
        confidence=np.linspace(0, 1, 6 * 12, dtype=np.float32).reshape(6, 12),
        overhead=np.ones((16, 16), np.float32),
        overhead_mask=np.ones((16, 16), bool),
    )
    p = PlanarPose(float(pose[0]), float(pose[1]), float(pose[2]))
    return Registration(i, similarity, CorrelationGrid((9, 9), 4, 4, 2.0), (p.x_m, p.y_m), p, p.yaw_rad, None, p, views)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    t = np.arange(FRAMES, dtype=float)
    truth = np.column_stack([4.0 * t, 1.0 * t, np.full(FRAMES, 0.25)])
    log = _Log(truth)
    per_frame = np.full_like(truth, np.nan)
    per_frame[::2] = truth[::2] + [0.3, -0.4, 0.01]
    estimates = {
        "odometry": truth + [0.5, 0.5, 0.0],
        "gps_odometry": truth + [-0.5, 0.2, 0.01],
        "per_frame": per_frame,
        "fused": truth + [0.1, -0.1, 0.005],
    }
    cov = np.diag([0.5, 4.0, 0.01])
    measurements = [
        PoseMeasurement(i, float(log.timestamps_s[i]), *per_frame[i], cov, 3.0 + i, 0.2, 0.6, i != 2, cov / 4) for i in range(0, FRAMES, 2)
    ]
    rrd = tmp_path_factory.mktemp("rerun") / "tiny.rrd"
    RerunRecorder(save=rrd).log_refinement(
        log,
        _GradientMap(log.local_frame),
        GEOMETRY,
        lambda i: _registration(i, log.prior_poses()[i]) if i % 2 == 0 else None,
        measurements,
        estimates,
        np.repeat(np.diag([0.2, 0.3, 0.001])[None], FRAMES, axis=0),
        truth,
    )
    return rrd, truth, estimates


def _components(rrd) -> dict[str, dict[str, list]]:
    """{entity path (no leading /): {column: every non-null value, in the order read}} of the recording store."""
    import rerun.chunk as rc

    out: dict[str, dict[str, list]] = {}
    for chunk in rc.RrdReader(str(rrd)).stream().to_chunks():
        batch = chunk.to_record_batch()
        entity = out.setdefault(str(chunk.entity_path).strip("/"), {})
        for column in batch.schema.names:
            if ":" in column:
                entity.setdefault(column, []).extend(v for v in batch.column(column).to_pylist() if v is not None)
    return out


def _draw_order(components, entity: str, archetype: str) -> float:
    orders = {v for row in components[f"{ROOT}/{entity}"][f"{archetype}:draw_order"] for v in row}
    assert len(orders) == 1, (entity, orders)
    return orders.pop()


def _packed(rgb) -> int:
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 255


def _views(rrd) -> dict[str, dict]:
    return {v["name"]: v for v in read_blueprint(rrd)["views"]}


def test_images_sharing_a_view_have_an_explicit_draw_order(recording):
    rrd, _, _ = recording
    c = _components(rrd)
    tile = _draw_order(c, "satellite/tile", "Image")
    heat_map = _draw_order(c, "satellite/similarity", "Image")
    markers = _draw_order(c, "satellite/positions", "Points2D")
    assert tile < heat_map < markers
    camera = _draw_order(c, "camera/image", "Image")
    confidence = _draw_order(c, "camera/confidence", "Image")
    assert camera < confidence  # the confidence over the camera image, half transparent so the image shows through
    assert {v for row in c[f"{ROOT}/camera/confidence"]["Image:opacity"] for v in row} == {0.5}
    views = _views(rrd)
    assert views["camera + confidence"]["origin"] == f"{ROOT}/camera"  # both images in that one view
    assert _draw_order(c, "map2d/satellite", "Image") < _draw_order(c, "map2d/trajectory/fused", "LineStrips2D")
    assert _draw_order(c, "map2d/trajectory/fused", "LineStrips2D") < _draw_order(c, "map2d/pose/fused", "Points2D")
    assert {k: v for k, v in DRAW_ORDER.items() if k.startswith("satellite/")} == {
        "satellite/tile": tile,
        "satellite/similarity": heat_map,
        "satellite/positions": markers,
        "satellite/legend": _draw_order(c, "satellite/legend", "Points2D"),
    }


def test_labels_are_hidden_on_the_markers_and_shown_once_per_row_in_a_legend(recording):
    rrd, _, estimates = recording
    c = _components(rrd)
    positions = c[f"{ROOT}/satellite/positions"]
    assert {v for row in positions["Points2D:show_labels"] for v in row} == {False}
    assert "fused" in positions["Points2D:labels"][0]  # still there, on hover
    rows = ["ground_truth", *estimates, "gps_prior"]
    for legend in ("satellite/legend", "map2d/legend"):
        entity = c[f"{ROOT}/{legend}"]
        assert entity["Points2D:show_labels"] == [[True]]
        assert entity["Points2D:labels"] == [rows]  # one label per row, each once
        assert entity["Points2D:colors"] == [[_packed(ROW_COLOURS[name]) for name in rows]]
    # The tile's view opens on the tile and the legend beside it, with room for the labels (centred on their points).
    bounds = _views(rrd)["satellite tile + similarity"]["VisualBounds2D"]["range"]
    legend_x = {x for x, _ in c[f"{ROOT}/satellite/legend"]["Points2D:positions"][0]}
    px = GEOMETRY.satellite_px
    assert bounds["y_range"] == [0.0, px] and bounds["x_range"][0] == 0.0
    assert all(px < x < bounds["x_range"][1] - 0.15 * px for x in legend_x)


def test_each_error_series_has_its_own_view_per_unit_and_the_rows_colour(recording):
    rrd, _, estimates = recording
    c = _components(rrd)
    for figure, _ in ERROR_FIGURES:
        for name in estimates:
            entity = c[f"{ROOT}/errors/{figure}/{name}"]
            style = "SeriesPoints" if name == "per_frame" else "SeriesLines"
            assert entity[f"{style}:colors"] == [[_packed(ROW_COLOURS[name])]], (figure, name)
            assert entity[f"{style}:names"] == [[name]]
            assert len(entity["Scalars:scalars"]) == (3 if name == "per_frame" else FRAMES)
    views = _views(rrd)
    series = {v["origin"]: v for v in views.values() if v["class"] == "TimeSeries"}
    for figure, title in ERROR_FIGURES:
        assert series[f"{ROOT}/errors/{figure}"]["name"] == title
        assert series[f"{ROOT}/errors/{figure}"]["contents"] == ["$origin/**"]
    # No view mixes metres and degrees: none takes in all the errors.
    assert not any(v["origin"] in (ROOT, f"{ROOT}/errors") and v["class"] == "TimeSeries" for v in views.values())
    assert "(m)" in views["lateral error (m)"]["name"] and "(deg)" in views["yaw error (deg)"]["name"]


def test_the_quality_log_has_views(recording):
    rrd, _, _ = recording
    c = _components(rrd)
    assert [v[0] for v in c[f"{ROOT}/quality/peak_ratio"]["Scalars:scalars"]] == [3.0, 5.0, 7.0]
    assert [v[0] for v in c[f"{ROOT}/quality/inlier"]["Scalars:scalars"]] == [1.0, 0.0, 1.0]
    assert len(c[f"{ROOT}/quality/log"]["TextLog:text"]) == 3
    views = _views(rrd)
    quality = [v for v in views.values() if v["origin"] == f"{ROOT}/quality"]
    kinds = {v["class"] for v in quality}
    assert kinds == {"TimeSeries", "TextLog"}
    contents = sorted(q for v in quality if v["class"] == "TimeSeries" for q in v["contents"])
    assert contents == ["$origin/entropy", "$origin/inlier", "$origin/mode_mass", "$origin/peak_ratio"]
    assert "quality" in {container["name"] for container in read_blueprint(rrd)["containers"]}


def test_the_map_shows_without_online_tiles_bounded_by_the_drive(recording):
    rrd, truth, _ = recording
    views = _views(rrd)
    map2d = views["map (local m: x east, y south)"]
    assert map2d["class"] == "2D" and map2d["origin"] == f"{ROOT}/map2d"
    bounds = map2d["VisualBounds2D"]["range"]
    (x0, x1), (y0, y1) = bounds["x_range"], bounds["y_range"]
    east, north = truth[:, 0], truth[:, 1]
    assert x0 < east.min() and x1 > east.max() and y0 < -north.max() and y1 > -north.min()  # y south
    assert x1 - x0 < np.ptp(east) + 2 * 25.0 + 10  # the drive and its margin, not the world
    c = _components(rrd)
    assert f"{ROOT}/map2d/satellite" in {p.strip("/") for p in entity_paths(rrd)}
    assert c[f"{ROOT}/map2d/satellite"]["Transform3D:scale"]  # the map image is placed in metres
    strip = np.array(c[f"{ROOT}/map2d/trajectory/ground_truth"]["LineStrips2D:strips"][0][0])
    np.testing.assert_allclose(strip, np.column_stack([east, -north]))
    online = next(v for v in views.values() if v["class"] == "Map")
    zoom = online["MapZoom"]["zoom"]
    assert 14.0 < zoom <= 19.0  # a 16-m drive: street level, not the whole globe


def test_the_viewer_opens_paused_on_the_frame_timeline(recording):
    rrd, _, _ = recording
    panel = read_blueprint(rrd)["time_panel"]
    assert panel["timeline"] == "frame"
    assert panel["play_state"] == 1  # rerun.blueprint.components.PlayState.Paused (the viewer places the cursor)


def test_the_tiny_recording_still_renders_headless(recording, tmp_path):
    import cv2

    rrd, _, _ = recording
    out = write_frame_png(rrd, 2, tmp_path / "f.png")
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 500 and image.std() > 5


def test_a_frame_without_a_registration_logs_no_images_but_its_poses(recording):
    rrd, _, _ = recording
    c = _components(rrd)
    assert len(c[f"{ROOT}/camera/image"]["Image:draw_order"]) == 3  # frames 0, 2, 4
    assert len(c[f"{ROOT}/map2d/pose/fused"]["Points2D:positions"]) == FRAMES
