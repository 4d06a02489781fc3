"""``sequences.map_fetch`` and ``g2s map fetch``: tile math against hand computation, and a fetch from a tile server
started here on 127.0.0.1 that cuts Web Mercator tiles from the real Vienna orthophoto (EPSG:31256, 0.30 m/px)."""

from __future__ import annotations

import math
import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyproj import Transformer
from typer.testing import CliRunner

from sequences.errors import DataError
from sequences.local_frame import LocalFrame
from sequences.map_fetch import (
    FetchConfig,
    LonLatBounds,
    Pacer,
    bounds_around_log,
    bounds_around_positions,
    fetch_map,
    ground_metres_per_pixel,
    lonlat_to_tile_xy,
    mercator_metres_per_pixel,
    tile_bounds_m,
    tile_index,
    tile_range_for_bounds,
    tile_xy_to_lonlat,
)

HALF_M = 20037508.342789244  # pi * 6378137 m
ZOOM = 18  # 0.597 m/px in EPSG:3857, 0.398 m/px on the ground at Vienna (the orthophoto: 0.30 m/px)
ORTHO_CENTRE_31256 = (-1500.0, 338550.0)  # the orthophoto's centre (it spans 500 m x 500 m)
FAST = FetchConfig(min_interval_s=0.0, retries=2, backoff_s=0.0, timeout_s=10.0)


# --- Tile math ---------------------------------------------------------------------------------------------------


def test_zoom_0_tile_spans_the_web_mercator_plane():
    np.testing.assert_allclose(tile_bounds_m(0, 0, 0), (-HALF_M, -HALF_M, HALF_M, HALF_M), atol=1e-6)
    np.testing.assert_allclose(tile_xy_to_lonlat(0, 0, 0), (-180.0, 85.0511287798066), atol=1e-10)
    np.testing.assert_allclose(tile_xy_to_lonlat(1, 1, 0), (180.0, -85.0511287798066), atol=1e-10)


def test_pixel_sizes_at_zoom_18():
    assert mercator_metres_per_pixel(18) == pytest.approx(2 * HALF_M / 2**18 / 256)  # 0.5972 m
    assert mercator_metres_per_pixel(18) == pytest.approx(0.597164, abs=1e-6)
    assert ground_metres_per_pixel(18, 48.2) == pytest.approx(0.597164 * math.cos(math.radians(48.2)), abs=1e-6)  # 0.398 m


def _hand_tile_xy(lon_deg: float, lat_deg: float, zoom: int) -> tuple[float, float]:
    """The slippy-map formula as written on the OSM wiki: x = n (lon + 180) / 360, y = n (1 - ln(tan lat + sec lat) / pi) / 2."""
    n = 2**zoom
    lat = math.radians(lat_deg)
    return n * (lon_deg + 180.0) / 360.0, n * (1.0 - math.log(math.tan(lat) + 1.0 / math.cos(lat)) / math.pi) / 2.0


def test_known_points_fall_in_the_tiles_of_hand_computation():
    assert tile_index(-90.0, 45.0, 1) == (0, 0)
    assert tile_index(90.0, -45.0, 1) == (1, 1)
    assert tile_index(0.0, 0.0, 2) == (2, 2)  # on the corner of four tiles: the south-east one
    # Vienna, St. Stephen's Cathedral, zoom 18: x = 2**18 * 196.3725 / 360 = 142994.09, y = 90897.89 (by hand, as above)
    assert tile_index(16.3725, 48.2083, 18) == (142994, 90897)
    x, y = _hand_tile_xy(16.3725, 48.2083, 18)
    np.testing.assert_allclose(lonlat_to_tile_xy(16.3725, 48.2083, 18), (x, y), rtol=0, atol=1e-7)
    assert (x, y) == (pytest.approx(142994.0907, abs=1e-4), pytest.approx(90897.8927, abs=1e-4))


def test_lonlat_tile_round_trip_and_tile_corners_agree_with_pyproj():
    rng = np.random.default_rng(0)
    lon, lat = rng.uniform(-180, 180, 200), rng.uniform(-85, 85, 200)
    for zoom in (0, 7, 18, 22):
        back_lon, back_lat = tile_xy_to_lonlat(*lonlat_to_tile_xy(lon, lat, zoom), zoom)
        np.testing.assert_allclose(back_lon, lon, atol=1e-9)
        np.testing.assert_allclose(back_lat, lat, atol=1e-9)
    to_3857 = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True)
    for x, y, zoom in [(142993, 90910, 18), (0, 0, 3), (5, 2, 3), (70, 44, 7)]:
        west, south, east, north = tile_bounds_m(x, y, zoom)
        nw, se = to_3857.transform(*tile_xy_to_lonlat(x, y, zoom)), to_3857.transform(*tile_xy_to_lonlat(x + 1, y + 1, zoom))
        np.testing.assert_allclose([west, north, east, south], [*nw, *se], atol=1e-6)


def test_tile_range_covers_the_bounds_and_stops_at_an_exact_edge():
    lon_w, lat_n = tile_xy_to_lonlat(10, 20, 6)
    lon_e, lat_s = tile_xy_to_lonlat(12, 23, 6)  # the outer corner of tile (11, 22)
    r = tile_range_for_bounds(LonLatBounds(lon_w, lat_s, lon_e, lat_n), 6)
    assert (r.x_min, r.x_max, r.y_min, r.y_max) == (10, 11, 20, 22)
    assert r.count == 6 and r.size_hw_px == (768, 512)
    np.testing.assert_allclose(r.bounds_m(), (*tile_bounds_m(10, 22, 6)[:2], *tile_bounds_m(11, 20, 6)[2:]))
    tiny = tile_range_for_bounds(LonLatBounds(16.3725, 48.2083, 16.37251, 48.20831), 18)
    assert tiny.count == 1 and (tiny.x_min, tiny.y_min) == (142994, 90897)


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "10,40,5,45", "10,45,11,44", "0,86,1,87"])
def test_bad_bounds_say_what_was_expected(text):
    with pytest.raises(ValueError, match="bounds"):
        LonLatBounds.parse(text)


def test_bounds_around_positions_cover_the_margin():
    frame = LocalFrame(48.2, 16.3)
    bounds = bounds_around_positions(frame, np.array([[0.0, 0.0], [100.0, 50.0], [np.nan, 1e6]]), margin_m=10.0)
    corners_e, corners_n = frame.to_local(np.array([bounds.south_deg, bounds.north_deg]), np.array([bounds.west_deg, bounds.east_deg]))
    assert corners_e[0] == pytest.approx(-10.0, abs=0.05) and corners_e[1] == pytest.approx(110.0, abs=0.05)
    assert corners_n[0] == pytest.approx(-10.0, abs=0.05) and corners_n[1] == pytest.approx(60.0, abs=0.05)


@dataclass
class _StubLog:
    local_frame: LocalFrame
    priors: np.ndarray | None
    truth: np.ndarray | None
    path: Path = Path("stub_log")

    def prior_poses(self):
        return self.priors

    def ground_truth_poses(self):
        return self.truth


def test_bounds_around_a_log_take_priors_else_ground_truth():
    frame = LocalFrame(48.2, 16.3)
    truth = np.array([[0.0, 0.0, 0.0], [200.0, 0.0, 0.0]])
    from_truth = bounds_around_log(_StubLog(frame, None, truth), 0.0)
    from_priors = bounds_around_log(_StubLog(frame, truth[:1], truth), 0.0)
    assert from_truth.east_deg - from_truth.west_deg == pytest.approx(200.0 / (111_320 * math.cos(math.radians(48.2))), rel=0.01)
    assert from_priors.east_deg - from_priors.west_deg < 1e-9
    with pytest.raises(DataError, match="stub_log: the log has no poses"):
        bounds_around_log(_StubLog(frame, None, None), 10.0)


def test_pacer_keeps_the_least_interval_between_requests():
    now = [0.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    pacer = Pacer(0.5, clock=lambda: now[0], sleep=sleep)
    pacer.wait()
    now[0] += 0.2
    pacer.wait()
    now[0] += 0.7
    pacer.wait()
    assert slept == [pytest.approx(0.3)]


# --- A tile server cut from the Vienna orthophoto -----------------------------------------------------------------


@dataclass
class _Server:
    base_url: str
    requests: Counter = field(default_factory=Counter)  # per mode
    failed_once: set = field(default_factory=set)
    user_agents: set = field(default_factory=set)

    def url(self, mode: str) -> str:
        return f"{self.base_url}/{mode}/{{z}}/{{x}}/{{y}}.png"


def _render_tile(ortho: dict, z: int, x: int, y: int) -> np.ndarray:
    """The orthophoto reprojected onto tile (x, y)'s Web Mercator pixel grid, computed here by hand -> (256, 256, 3) RGB."""
    from rasterio.transform import Affine
    from rasterio.warp import Resampling, reproject

    span_m = 2 * HALF_M / 2**z
    west, north = -HALF_M + x * span_m, HALF_M - y * span_m
    tile = np.zeros((3, 256, 256), np.uint8)
    reproject(
        ortho["pixels"],
        tile,
        src_transform=ortho["transform"],
        src_crs=ortho["crs"],
        dst_transform=Affine(span_m / 256, 0.0, west, 0.0, -span_m / 256, north),
        dst_crs="EPSG:3857",
        resampling=Resampling.bilinear,
    )
    return np.moveaxis(tile, 0, 2)


def _handler(server: _Server, ortho: dict):
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - http.server's name
            mode, z, x, y = self.path.strip("/").removesuffix(".png").split("/")
            server.requests[mode] += 1
            server.user_agents.add(self.headers.get("User-Agent"))
            if mode == "404":
                return self._send(404, b"not found", "text/plain")
            if mode == "500" or (mode == "flaky" and self.path not in server.failed_once):
                server.failed_once.add(self.path)
                return self._send(500, b"busy", "text/plain")
            if mode == "html":
                return self._send(200, b"<html><body>Please log in</body></html>", "text/html")
            rgb = _render_tile(ortho, int(z), int(x), int(y))
            self._send(200, cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes(), "image/png")

        def _send(self, code: int, body: bytes, content_type: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):  # quiet
            pass

    return Handler


@pytest.fixture(scope="module")
def ortho(vienna_geotiff) -> dict:
    import rasterio

    with rasterio.open(vienna_geotiff) as src:
        return {"pixels": src.read(), "transform": src.transform, "crs": src.crs, "path": vienna_geotiff}


@pytest.fixture(scope="module")
def tile_server(ortho) -> Iterator[_Server]:
    server = _Server("")
    httpd = HTTPServer(("127.0.0.1", 0), _handler(server, ortho))
    server.base_url = f"http://127.0.0.1:{httpd.server_address[1]}"
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield server
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch):
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)


def _central_bounds(half_side_m: float = 75.0) -> LonLatBounds:
    """A square of 2 * half_side_m around the orthophoto's centre, as WGS84 bounds."""
    to_wgs84 = Transformer.from_crs("EPSG:31256", "EPSG:4326", always_xy=True)
    cx, cy = ORTHO_CENTRE_31256
    lon, lat = to_wgs84.transform(cx + np.array([-1, 1, 1, -1]) * half_side_m, cy + np.array([-1, -1, 1, 1]) * half_side_m)
    return LonLatBounds(lon.min(), lat.min(), lon.max(), lat.max())


def _shift_px(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """Phase-correlation shift (dx, dy) of grey patch b against a, in pixels, and the peak's response."""
    window = cv2.createHanningWindow(a.shape[::-1], cv2.CV_64F)
    (dx, dy), response = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64), window)
    return np.array([dx, dy]), response


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float64)


@pytest.fixture(scope="module")
def fetched(tile_server, tmp_path_factory) -> dict:
    cache, out = tmp_path_factory.mktemp("cache"), tmp_path_factory.mktemp("map") / "vienna.tif"
    before = tile_server.requests["ok"]
    result = fetch_map(out, _central_bounds(), tile_server.url("ok"), ZOOM, cache, "Orthophoto: test attribution (CC BY 4.0)", FAST)
    return {"result": result, "cache": cache, "requests": tile_server.requests["ok"] - before}


def test_fetched_map_is_georeferenced_and_agrees_with_the_orthophoto_within_a_pixel(fetched, ortho):
    import rasterio
    from rasterio.warp import Resampling, reproject

    result = fetched["result"]
    assert result.fetched == result.tile_range.count == fetched["requests"] and result.cached == 0
    with rasterio.open(result.path) as src:
        assert src.crs.to_epsg() == 3857 and src.count == 3 and src.dtypes == ("uint8",) * 3
        assert src.profile["tiled"] and src.profile["compress"] == "deflate" and src.block_shapes[0] == (256, 256)
        np.testing.assert_allclose(src.bounds, result.tile_range.bounds_m(), atol=1e-6)
        assert src.res == pytest.approx((mercator_metres_per_pixel(ZOOM),) * 2)
        mosaic = src.read()
        transform = src.transform
    # The map resampled onto the orthophoto's own grid: the same content at the same pixels.
    on_ortho = np.zeros_like(ortho["pixels"])
    reproject(
        mosaic,
        on_ortho,
        src_transform=transform,
        src_crs="EPSG:3857",
        dst_transform=ortho["transform"],
        dst_crs=ortho["crs"],
        resampling=Resampling.bilinear,
    )
    a, b = _grey(np.moveaxis(ortho["pixels"], 0, 2)), _grey(np.moveaxis(on_ortho, 0, 2))
    ortho_px_per_map_px = ortho["transform"].a / ground_metres_per_pixel(ZOOM, 48.185)
    centre, half = 833, 200  # the central 400 px (120 m) of the orthophoto, inside the map's 150 m square
    shift, response = _shift_px(
        a[centre - half : centre + half, centre - half : centre + half], b[centre - half : centre + half, centre - half : centre + half]
    )
    shift_map_px = np.hypot(*shift) * ortho_px_per_map_px
    print(f"shift {shift} orthophoto px = {shift_map_px:.3f} map px (response {response:.2f})")
    assert response > 0.3 and shift_map_px < 1.0
    assert shift_map_px < 0.25  # tighter: half a pixel of misplaced tile grid would show
    patch = 128  # and in each of 3 x 3 patches (a scale or rotation error would show as spread shifts)
    shifts = []
    for r0 in (centre - half, centre - patch // 2, centre + half - patch):
        for c0 in (centre - half, centre - patch // 2, centre + half - patch):
            s, _ = _shift_px(a[r0 : r0 + patch, c0 : c0 + patch], b[r0 : r0 + patch, c0 : c0 + patch])
            shifts.append(np.hypot(*s) * ortho_px_per_map_px)
    print(f"patch shifts (map px): max {max(shifts):.3f}, mean {np.mean(shifts):.3f}")
    assert max(shifts) < 1.0


@pytest.mark.slow
def test_fetched_map_reads_as_a_project_geotiff_map(fetched, ortho):
    from sequences.satellite_map import GeoTiffMap

    frame = LocalFrame(48.185366, 16.311963)  # about the orthophoto's centre
    ours, theirs = GeoTiffMap(fetched["result"].path, frame), GeoTiffMap(ortho["path"], frame)
    a = _grey(theirs.cut_tile((0.0, 0.0), 256, 0.4).image)
    b = _grey(ours.cut_tile((0.0, 0.0), 256, 0.4).image)
    shift, response = _shift_px(a, b)
    print(f"through GeoTiffMap (pyproj): shift {shift} px at 0.4 m/px (response {response:.2f})")
    assert response > 0.3 and np.hypot(*shift) < 0.2  # 0.2 px at 0.4 m/px: half a map pixel (0.5 px) would show


def test_attribution_and_tiles_are_in_the_metadata(fetched):
    import rasterio

    with rasterio.open(fetched["result"].path) as src:
        tags = src.tags()
    assert tags["ATTRIBUTION"] == "Orthophoto: test attribution (CC BY 4.0)" and tags["TIFFTAG_COPYRIGHT"] == tags["ATTRIBUTION"]
    assert tags["XYZ_ZOOM"] == str(ZOOM) and tags["TIFFTAG_SOFTWARE"].startswith("g2s-refine")


def test_a_second_run_with_the_same_cache_makes_no_request(fetched, tile_server, tmp_path):
    import rasterio

    before = tile_server.requests["ok"]
    again = fetch_map(tmp_path / "again.tif", _central_bounds(), tile_server.url("ok"), ZOOM, fetched["cache"], None, FAST)
    assert tile_server.requests["ok"] == before and again.fetched == 0 and again.requests == 0
    assert again.cached == fetched["result"].tile_range.count
    with rasterio.open(again.path) as a, rasterio.open(fetched["result"].path) as b:
        assert np.array_equal(a.read(), b.read()) and "ATTRIBUTION" not in a.tags()
    assert any(ua.startswith("g2s-refine/") for ua in tile_server.user_agents)


def test_a_transient_500_is_retried_then_succeeds(tile_server, tmp_path):
    bounds = _central_bounds(20.0)
    slept = []
    result = fetch_map(
        tmp_path / "m.tif",
        bounds,
        tile_server.url("flaky"),
        ZOOM,
        None,
        None,
        FetchConfig(min_interval_s=0.0, backoff_s=1.5),
        sleep=slept.append,
    )
    assert result.fetched == result.tile_range.count and result.requests == 2 * result.tile_range.count
    assert tile_server.requests["flaky"] == result.requests and slept == [1.5] * result.tile_range.count


@pytest.mark.slow
def test_a_persistent_500_gives_up_after_the_retries_with_growing_waits(tile_server, tmp_path):
    slept = []
    url = tile_server.url("500")
    config = FetchConfig(min_interval_s=0.0, retries=3, backoff_s=1.0)
    with pytest.raises(DataError, match=r"HTTP 500 .* after 4 tries; expected an image tile") as error:
        fetch_map(tmp_path / "m.tif", _central_bounds(20.0), url, ZOOM, tmp_path / "cache", None, config, sleep=slept.append)
    assert error.value.where.startswith(tile_server.base_url + "/500/18/") and slept == [1.0, 2.0, 4.0]
    assert not (tmp_path / "m.tif").exists()


@pytest.mark.parametrize(
    ("mode", "message"),
    [
        ("404", r"HTTP 404 \(Not Found\); expected an image tile"),
        ("html", r"expected an image tile \(PNG/JPEG\), got something else \(text/html"),
    ],
)
def test_a_404_or_a_non_image_is_a_clear_data_error_without_retries(tile_server, tmp_path, mode, message):
    before = tile_server.requests[mode]
    with pytest.raises(DataError, match=message) as error:
        fetch_map(tmp_path / "m.tif", _central_bounds(20.0), tile_server.url(mode), ZOOM, tmp_path / "cache", None, FAST)
    assert f"{tile_server.base_url}/{mode}/18/" in str(error.value) and tile_server.requests[mode] == before + 1
    assert not (tmp_path / "m.tif").exists()


def test_too_many_tiles_are_refused_before_any_request(tile_server, tmp_path):
    before = sum(tile_server.requests.values())
    with pytest.raises(ValueError, match=r"the bounds need \d+ tiles at zoom 18 .* more than the limit of 3 \(--max-tiles\)"):
        fetch_map(tmp_path / "m.tif", _central_bounds(), tile_server.url("ok"), ZOOM, None, None, replace(FAST, max_tiles=3))
    assert sum(tile_server.requests.values()) == before


def test_a_url_without_placeholders_is_refused():
    with pytest.raises(ValueError, match=r"missing \{y\}"):
        fetch_map(Path("unused.tif"), _central_bounds(), "http://127.0.0.1:9/{z}/{x}.png", ZOOM)


# --- The command ---------------------------------------------------------------------------------------------------


def _cli(*args: str):
    from fusion.cli import app

    return CliRunner().invoke(app, ["map", "fetch", *args])


@pytest.mark.slow
def test_cli_fetches_a_map(tile_server, tmp_path):
    b = _central_bounds(20.0)
    out = tmp_path / "map.tif"
    result = _cli(
        "--bounds",
        b.text(),
        "--url",
        tile_server.url("ok"),
        "--zoom",
        "18",
        "--out",
        str(out),
        "--min-interval-s",
        "0",
        "--attribution",
        "test",
    )
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.output and out.is_file()


@pytest.mark.slow
def test_cli_takes_the_bounds_from_a_drive_log(tile_server, tmp_path, kitti_raw_0001):
    import rasterio

    from sequences.logs import open_log

    drive = open_log(kitti_raw_0001)
    out = tmp_path / "drive.tif"
    result = _cli(
        "--log",
        str(kitti_raw_0001),
        "--margin-m",
        "20",
        "--url",
        tile_server.url("ok"),
        "--zoom",
        "16",
        "--out",
        str(out),
        "--min-interval-s",
        "0",
    )
    assert result.exit_code == 0, result.output
    positions = drive.prior_poses() if drive.prior_poses() is not None else drive.ground_truth_poses()
    lat, lon = drive.local_frame.to_latlon(positions[:, 0], positions[:, 1])
    x, y = lonlat_to_tile_xy(lon, lat, 16)
    with rasterio.open(out) as src:
        tags = src.tags()
    x0, x1 = map(int, tags["XYZ_TILES_X"].split("-"))
    y0, y1 = map(int, tags["XYZ_TILES_Y"].split("-"))
    assert x0 <= x.min() and x.max() < x1 + 1 and y0 <= y.min() and y.max() < y1 + 1


@pytest.mark.parametrize("mode", ["404", "html"])
def test_cli_error_names_the_url_without_a_traceback(tile_server, tmp_path, mode):
    b = _central_bounds(20.0)
    result = _cli(
        "--bounds", b.text(), "--url", tile_server.url(mode), "--zoom", "18", "--out", str(tmp_path / "m.tif"), "--min-interval-s", "0"
    )
    assert result.exit_code == 2, result.output
    assert f"error: {tile_server.base_url}/{mode}/18/" in result.output and "expected an image tile" in result.output
    assert "Traceback" not in result.output and not (tmp_path / "m.tif").exists()


def test_cli_needs_exactly_one_area(tmp_path):
    both = _cli("--bounds", "16.3,48.1,16.4,48.2", "--log", str(tmp_path), "--url", "http://x/{z}/{x}/{y}", "--zoom", "3", "--out", "m.tif")
    neither = _cli("--url", "http://x/{z}/{x}/{y}", "--zoom", "3", "--out", "m.tif")
    for result in (both, neither):
        assert result.exit_code == 2 and "either --log LOG" in result.output and "Traceback" not in result.output


def test_cli_help_says_no_provider_is_built_in():
    from fusion.cli import app

    top = CliRunner().invoke(app, ["--help"])
    assert top.exit_code == 0 and "map" in top.output
    help_text = CliRunner().invoke(app, ["map", "fetch", "--help"])
    assert help_text.exit_code == 0 and "No provider is built in" in " ".join(help_text.output.split())
