"""Maps from XYZ tiles: Web Mercator (EPSG:3857) slippy-map tiles fetched over HTTP, cached, mosaicked into a GeoTIFF.

Tile (x, y) at zoom z is one of 2**z x 2**z squares of 256 x 256 px over the Web Mercator plane: x grows east from
the antimeridian, y grows south from latitude 85.0511 deg. Its outer edges, in EPSG:3857 metres, are

    west  = -HALF + x * 2 * HALF / 2**z          north = HALF - y * 2 * HALF / 2**z        (HALF = pi * 6378137 m)

so a pixel is 2 * HALF / (256 * 2**z) Mercator metres wide, and cos(latitude) times that on the ground.

Where tiles come from is the user's choice and the user's licence: no provider is built in, every request goes to
the URL template the caller gives, and nothing is downloaded that the bounds and zoom do not ask for. Requests are
paced (a least interval between them), retried with a growing wait on transient failures, and each tile is kept in
an on-disk cache, so a second run over the same area fetches nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import logging
import math
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import cv2
import numpy as np

from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.files import atomic_write, atomic_write_bytes
from sequences.local_frame import LocalFrame

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0  # the WGS84 semi-major axis, the sphere of Web Mercator
WEB_MERCATOR_HALF_EXTENT_M = math.pi * EARTH_RADIUS_M  # 20037508.34 m: the plane spans +-this in x and y
MAX_LATITUDE_DEG = math.degrees(math.atan(math.sinh(math.pi)))  # 85.0511 deg: the top edge of tile row 0
TILE_SIZE_PX = 256
WEB_MERCATOR_EPSG = 3857
TRANSIENT_HTTP_CODES = frozenset({408, 429, 500, 502, 503, 504})  # worth another try after a wait
MAX_RETRY_AFTER_S = 60.0  # the longest Retry-After header that is honoured

Progress = Callable[[str, int, int], None]  # update(step, done, total)


def _package_version() -> str:
    try:
        return version("g2s-refine")
    except PackageNotFoundError:  # run from a source tree that was not installed
        return "0+unknown"


def default_user_agent() -> str:
    """``g2s-refine/<version>``: tile servers' usage policies ask that a client names itself."""
    return f"g2s-refine/{_package_version()} (python-urllib; map fetch)"


# --- Tile math -------------------------------------------------------------------------------------------------


def lonlat_to_tile_xy(lon_deg: np.ndarray, lat_deg: np.ndarray, zoom: int) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 longitude, latitude (degrees) -> continuous tile coordinates (x, y) at ``zoom``; any matching shapes.

    The integer parts are the tile indices; (0, 0) is the north-west corner of the world, (2**z, 2**z) the south-east.
    """
    n = 2.0**zoom
    lon = np.asarray(lon_deg, np.float64)
    lat = np.radians(np.asarray(lat_deg, np.float64))
    x = (lon + 180.0) / 360.0 * n
    y = (1.0 - np.arcsinh(np.tan(lat)) / math.pi) / 2.0 * n
    return x, y


def tile_xy_to_lonlat(tile_x: np.ndarray, tile_y: np.ndarray, zoom: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous tile coordinates at ``zoom`` -> WGS84 (lon_deg, lat_deg); integers give a tile's north-west corner."""
    n = 2.0**zoom
    x, y = np.asarray(tile_x, np.float64), np.asarray(tile_y, np.float64)
    lon = x / n * 360.0 - 180.0
    lat = np.degrees(np.arctan(np.sinh(math.pi * (1.0 - 2.0 * y / n))))
    return lon, lat


def tile_index(lon_deg: float, lat_deg: float, zoom: int) -> tuple[int, int]:
    """The (x, y) indices of the tile containing a point (one on an edge belongs to the tile east / south of it)."""
    x, y = lonlat_to_tile_xy(lon_deg, lat_deg, zoom)
    last = 2**zoom - 1
    return int(min(max(math.floor(float(x)), 0), last)), int(min(max(math.floor(float(y)), 0), last))


def tile_span_m(zoom: int) -> float:
    """The width (and height) of one tile at ``zoom`` in EPSG:3857 metres (40075016.69 m at zoom 0)."""
    return 2.0 * WEB_MERCATOR_HALF_EXTENT_M / 2.0**zoom


def mercator_metres_per_pixel(zoom: int, tile_size_px: int = TILE_SIZE_PX) -> float:
    """One pixel's size in EPSG:3857 metres at ``zoom`` (0.597 m at zoom 18)."""
    return tile_span_m(zoom) / tile_size_px


def ground_metres_per_pixel(zoom: int, lat_deg: float, tile_size_px: int = TILE_SIZE_PX) -> float:
    """One pixel's size on the ground at a latitude (Web Mercator's scale is 1 / cos(lat)): 0.398 m at zoom 18, lat 48.2."""
    return mercator_metres_per_pixel(zoom, tile_size_px) * math.cos(math.radians(lat_deg))


def tile_bounds_m(tile_x: int, tile_y: int, zoom: int) -> tuple[float, float, float, float]:
    """(west_m, south_m, east_m, north_m) of tile (x, y) at ``zoom`` in EPSG:3857 metres (outer pixel edges)."""
    span = tile_span_m(zoom)
    west = -WEB_MERCATOR_HALF_EXTENT_M + tile_x * span
    north = WEB_MERCATOR_HALF_EXTENT_M - tile_y * span
    return west, north - span, west + span, north


@dataclass(frozen=True)
class LonLatBounds:
    """A WGS84 box in degrees: west <= east (not across the antimeridian), south <= north, inside Web Mercator's latitudes."""

    west_deg: float
    south_deg: float
    east_deg: float
    north_deg: float

    def __post_init__(self) -> None:
        w, s, e, n = self.west_deg, self.south_deg, self.east_deg, self.north_deg
        if not all(math.isfinite(v) for v in (w, s, e, n)):
            raise ValueError(f"bounds {self.text()}: every value must be a finite number of degrees")
        if not (-180.0 <= w <= e <= 180.0):
            raise ValueError(
                f"bounds {self.text()}: expected -180 <= west <= east <= 180 degrees (a box across the antimeridian is not supported)"
            )
        if not (-MAX_LATITUDE_DEG <= s <= n <= MAX_LATITUDE_DEG):
            raise ValueError(
                f"bounds {self.text()}: expected -{MAX_LATITUDE_DEG:.4f} <= south <= north <= {MAX_LATITUDE_DEG:.4f} degrees (Web Mercator's limits)"
            )

    @classmethod
    def parse(cls, text: str) -> LonLatBounds:
        """``"W,S,E,N"`` in degrees -> bounds (a ValueError saying what was expected otherwise)."""
        parts = [p.strip() for p in text.split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            values = []
        if len(values) != 4:
            raise ValueError(f"bounds {text!r}: expected four comma-separated numbers west,south,east,north in degrees")
        return cls(*values)

    def text(self) -> str:
        return f"{self.west_deg},{self.south_deg},{self.east_deg},{self.north_deg}"


@dataclass(frozen=True)
class TileRange:
    """The tiles x_min..x_max, y_min..y_max (inclusive) at one zoom: a mosaic of (rows * 256, cols * 256) px."""

    zoom: int
    x_min: int
    x_max: int
    y_min: int
    y_max: int
    tile_size_px: int = TILE_SIZE_PX

    @property
    def cols(self) -> int:
        return self.x_max - self.x_min + 1

    @property
    def rows(self) -> int:
        return self.y_max - self.y_min + 1

    @property
    def count(self) -> int:
        return self.cols * self.rows

    @property
    def size_hw_px(self) -> tuple[int, int]:
        return self.rows * self.tile_size_px, self.cols * self.tile_size_px

    def tiles(self) -> Iterator[tuple[int, int]]:
        """(x, y) of every tile, row by row from the north-west."""
        for y in range(self.y_min, self.y_max + 1):
            for x in range(self.x_min, self.x_max + 1):
                yield x, y

    def pixel_offset(self, tile_x: int, tile_y: int) -> tuple[int, int]:
        """(col, row) of tile (x, y)'s top-left pixel in the mosaic."""
        return (tile_x - self.x_min) * self.tile_size_px, (tile_y - self.y_min) * self.tile_size_px

    def bounds_m(self) -> tuple[float, float, float, float]:
        """(west_m, south_m, east_m, north_m) of the mosaic's outer edges in EPSG:3857 metres."""
        west, _, _, north = tile_bounds_m(self.x_min, self.y_min, self.zoom)
        _, south, east, _ = tile_bounds_m(self.x_max, self.y_max, self.zoom)
        return west, south, east, north

    def affine_crs_from_px(self) -> np.ndarray:
        """(2, 3) A with [x_m, y_m] (EPSG:3857) = A @ [col, row, 1], (0, 0) the mosaic's top-left outer corner."""
        west, _, _, north = self.bounds_m()
        m = mercator_metres_per_pixel(self.zoom, self.tile_size_px)
        return np.array([[m, 0.0, west], [0.0, -m, north]])


def tile_range_for_bounds(bounds: LonLatBounds, zoom: int) -> TileRange:
    """The tiles at ``zoom`` that cover ``bounds`` (a box edge exactly on a tile edge takes no tile beyond it)."""
    if not 0 <= zoom <= 30:
        raise ValueError(f"zoom {zoom}: expected an integer from 0 to 30")
    last = 2**zoom - 1
    x_west, y_north = lonlat_to_tile_xy(bounds.west_deg, bounds.north_deg, zoom)
    x_east, y_south = lonlat_to_tile_xy(bounds.east_deg, bounds.south_deg, zoom)
    x_min, y_min = int(math.floor(float(x_west))), int(math.floor(float(y_north)))
    x_max, y_max = int(math.ceil(float(x_east))) - 1, int(math.ceil(float(y_south))) - 1
    clip = lambda v: min(max(v, 0), last)
    x_min, y_min = clip(x_min), clip(y_min)
    return TileRange(zoom, x_min, max(clip(x_max), x_min), y_min, max(clip(y_max), y_min))


# --- Bounds around a drive ---------------------------------------------------------------------------------------


def bounds_around_positions(local_frame: LocalFrame, east_north_m: np.ndarray, margin_m: float) -> LonLatBounds:
    """The WGS84 box around (N, 2) east/north positions (metres, local frame) grown by ``margin_m`` on every side."""
    xy = np.asarray(east_north_m, np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    if len(xy) == 0:
        raise ValueError("no finite positions to take the map's bounds from")
    if margin_m < 0:
        raise ValueError(f"margin {margin_m} m: expected a distance >= 0")
    (e0, n0), (e1, n1) = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    # The box's outline, densely: a local metric box is a slightly curved one in degrees.
    t = np.linspace(0.0, 1.0, 17)
    east = np.concatenate([e0 + (e1 - e0) * t, np.full_like(t, e1), e1 - (e1 - e0) * t, np.full_like(t, e0)])
    north = np.concatenate([np.full_like(t, n0), n0 + (n1 - n0) * t, np.full_like(t, n1), n1 - (n1 - n0) * t])
    lat, lon = local_frame.to_latlon(east, north)
    return LonLatBounds(float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max()))


def drive_positions(drive: DriveLog) -> tuple[np.ndarray, str]:
    """(N, 2) east/north metres of the drive's priors, or of its ground truth where it has no priors; and which."""
    for poses, source in ((drive.prior_poses(), "prior poses"), (drive.ground_truth_poses(), "ground-truth poses")):
        if poses is not None and len(poses) and np.isfinite(poses[:, :2]).all(axis=1).any():
            return np.asarray(poses)[:, :2], source
    raise DataError(drive.path, "the log has no poses (neither priors nor ground truth) to take the map's bounds from")


def bounds_around_log(drive: DriveLog, margin_m: float) -> LonLatBounds:
    """The WGS84 box around a drive's positions (priors, else ground truth), grown by ``margin_m`` metres."""
    positions, _ = drive_positions(drive)
    return bounds_around_positions(drive.local_frame, positions, margin_m)


# --- Fetching: pacing, retries, cache ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FetchConfig:
    """How tiles are asked for. Defaults are polite to a public server; a local one can take min_interval_s=0."""

    min_interval_s: float = 0.5  # least time between the starts of two requests (0: no pacing)
    retries: int = 4  # further tries after a transient failure (HTTP 408/429/5xx, timeout, dropped connection); 0: none
    backoff_s: float = 1.0  # wait before the first retry, doubled before each next one (a Retry-After header wins)
    timeout_s: float = 30.0  # per request
    max_tiles: int = 2500  # a request for more tiles is refused before anything is fetched
    user_agent: str = field(default_factory=default_user_agent)  # names this client to the server

    def __post_init__(self) -> None:
        if self.min_interval_s < 0 or self.backoff_s < 0 or self.timeout_s <= 0 or self.retries < 0 or self.max_tiles < 1:
            raise ValueError(f"fetch settings out of range: {self}")


def check_url_template(url_template: str) -> None:
    """An http(s) URL with the placeholders ``{z}``, ``{x}`` and ``{y}`` (a ValueError saying what is missing otherwise)."""
    missing = [p for p in ("{z}", "{x}", "{y}") if p not in url_template]
    if missing:
        raise ValueError(f"tile URL {url_template!r}: expected the placeholders {{z}}, {{x}} and {{y}}; missing {', '.join(missing)}")
    if not url_template.lower().startswith(("http://", "https://")):
        raise ValueError(f"tile URL {url_template!r}: expected an http:// or https:// URL")


def tile_url(url_template: str, zoom: int, tile_x: int, tile_y: int) -> str:
    return url_template.replace("{z}", str(zoom)).replace("{x}", str(tile_x)).replace("{y}", str(tile_y))


def decode_tile(data: bytes, url: str, tile_size_px: int = TILE_SIZE_PX, content_type: str | None = None) -> np.ndarray:
    """Encoded tile bytes (PNG, JPEG, WebP, ...) -> (S, S, 3) uint8 RGB; a DataError naming ``url`` when they are not that."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None:
        start = data[:32].decode("ascii", "replace").replace("\n", " ")
        kind = f"{content_type}, " if content_type else ""
        raise DataError(url, f"expected an image tile (PNG/JPEG), got something else ({kind}{len(data)} bytes starting {start!r})")
    if image.shape[:2] != (tile_size_px, tile_size_px):
        h, w = image.shape[:2]
        raise DataError(url, f"expected a {tile_size_px}x{tile_size_px} px tile, got {w}x{h} px (a @2x / 512 px tile URL is not supported)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class Pacer:
    """At least ``min_interval_s`` between the starts of successive requests."""

    def __init__(self, min_interval_s: float, clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.min_interval_s, self.clock, self.sleep = min_interval_s, clock, sleep
        self._last: float | None = None

    def wait(self) -> None:
        if self._last is not None and self.min_interval_s > 0:
            remaining = self._last + self.min_interval_s - self.clock()
            if remaining > 0:
                self.sleep(remaining)
        self._last = self.clock()


def _retry_after_s(error: urllib.error.HTTPError) -> float | None:
    """A numeric Retry-After header in seconds (capped), or None."""
    value = error.headers.get("Retry-After") if error.headers else None
    try:
        return min(max(float(value), 0.0), MAX_RETRY_AFTER_S) if value is not None else None
    except ValueError:  # an HTTP date: fall back to the backoff
        return None


class TileSource:
    """Tiles of one URL template, from the on-disk cache where they are there, else over HTTP (paced, retried).

    The cache holds each tile's bytes as the server sent them, under ``cache_dir/<hash of the template>/z/x/y.tile``,
    written atomically and only once they decode as an image of the right size.
    """

    def __init__(
        self,
        url_template: str,
        cache_dir: Path,
        config: FetchConfig = FetchConfig(),
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        check_url_template(url_template)
        self.url_template, self.config, self.sleep = url_template, config, sleep
        self.cache_root = Path(cache_dir) / hashlib.sha256(url_template.encode()).hexdigest()[:16]
        self.pacer = Pacer(config.min_interval_s, clock, sleep)
        self.requests = 0  # HTTP requests made, retries included

    def cache_path(self, zoom: int, tile_x: int, tile_y: int) -> Path:
        return self.cache_root / str(zoom) / str(tile_x) / f"{tile_y}.tile"

    def ensure(self, zoom: int, tile_x: int, tile_y: int) -> bool:
        """Have tile (x, y) in the cache; -> whether it had to be fetched."""
        path = self.cache_path(zoom, tile_x, tile_y)
        if path.is_file():
            return False
        url = tile_url(self.url_template, zoom, tile_x, tile_y)
        data, content_type = self._download(url)
        decode_tile(data, url, content_type=content_type)
        atomic_write_bytes(path, data)
        return True

    def read(self, zoom: int, tile_x: int, tile_y: int) -> np.ndarray:
        """The cached tile (x, y) as (256, 256, 3) uint8 RGB."""
        path = self.cache_path(zoom, tile_x, tile_y)
        try:
            return decode_tile(path.read_bytes(), str(path))
        except DataError as e:
            raise DataError(path, f"{e.problem}; remove the cached tile to fetch it again") from None

    def _download(self, url: str) -> tuple[bytes, str | None]:
        """GET ``url`` with pacing and retries -> (body, Content-Type); a DataError naming the URL when it fails."""
        tries = self.config.retries + 1
        for attempt in range(tries):
            self.pacer.wait()
            self.requests += 1
            try:
                return self._get(url)
            except urllib.error.HTTPError as e:
                e.close()  # its body is not needed
                if e.code not in TRANSIENT_HTTP_CODES or attempt == tries - 1:
                    raise DataError(url, _http_problem(e, attempt + 1)) from None
                wait_s = _retry_after_s(e)
            except (urllib.error.URLError, TimeoutError, ConnectionError, http.client.HTTPException) as e:
                if attempt == tries - 1:
                    reason = getattr(e, "reason", None) or e
                    raise DataError(
                        url, f"the tile server could not be reached ({reason}) after {tries} tries; expected an image tile"
                    ) from None
                wait_s = None
            wait_s = self.config.backoff_s * 2**attempt if wait_s is None else wait_s
            log.debug("%s: transient failure, retry %d of %d in %.1f s", url, attempt + 1, self.config.retries, wait_s)
            if wait_s > 0:
                self.sleep(wait_s)
        raise AssertionError("unreachable")

    def _get(self, url: str) -> tuple[bytes, str | None]:
        request = urllib.request.Request(url, headers={"User-Agent": self.config.user_agent, "Accept": "image/*"})
        with urllib.request.urlopen(request, timeout=self.config.timeout_s) as response:
            return response.read(), response.headers.get("Content-Type")


def _http_problem(error: urllib.error.HTTPError, tries: int) -> str:
    after = f" after {tries} tries" if tries > 1 else ""
    hint = " (is the URL template right, and does the server have tiles at this zoom and place?)" if error.code in (400, 403, 404) else ""
    return f"the tile server answered HTTP {error.code} ({error.reason}){after}; expected an image tile{hint}"


# --- Mosaic and GeoTIFF ------------------------------------------------------------------------------------------


def map_tags(tile_range: TileRange, attribution: str | None) -> dict[str, str]:
    """The GDAL metadata written into the map (``rasterio``'s ``src.tags()``): attribution, zoom, tiles, software."""
    tags = {
        "TIFFTAG_SOFTWARE": f"g2s-refine {_package_version()} (g2s map fetch)",
        "XYZ_ZOOM": str(tile_range.zoom),
        "XYZ_TILES_X": f"{tile_range.x_min}-{tile_range.x_max}",
        "XYZ_TILES_Y": f"{tile_range.y_min}-{tile_range.y_max}",
    }
    if attribution:
        tags["ATTRIBUTION"] = attribution
        tags["TIFFTAG_COPYRIGHT"] = attribution  # the baseline TIFF Copyright tag, which other tools show
    return tags


def write_tile_mosaic_geotiff(
    path: Path,
    tile_range: TileRange,
    read_tile: Callable[[int, int], np.ndarray],
    attribution: str | None = None,
    progress: Progress | None = None,
) -> Path:
    """Write the mosaic of ``tile_range`` as an EPSG:3857 GeoTIFF (RGB, 256 px tiled, deflate, averaged overviews),
    tile by tile, atomically.

    Memory stays at one tile whatever the map's size (GDAL's block cache aside, while it builds the overviews);
    ``read_tile(x, y)`` -> (256, 256, 3) uint8 RGB.
    """
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.transform import Affine
    from rasterio.windows import Window

    h, w = tile_range.size_hw_px
    s = tile_range.tile_size_px
    transform = Affine(*tile_range.affine_crs_from_px().ravel())
    profile = dict(driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs=f"EPSG:{WEB_MERCATOR_EPSG}")
    profile |= dict(transform=transform, tiled=True, blockxsize=s, blockysize=s)
    profile |= dict(compress="deflate", predictor=2, photometric="RGB", interleave="pixel", BIGTIFF="IF_SAFER")

    def write(tmp: Path) -> None:
        with rasterio.open(tmp, "w", **profile) as dst:
            dst.update_tags(**map_tags(tile_range, attribution))
            for k, (x, y) in enumerate(tile_range.tiles()):
                col, row = tile_range.pixel_offset(x, y)
                dst.write(np.moveaxis(read_tile(x, y), 2, 0), window=Window(col, row, s, s))
                if progress is not None:
                    progress("write map", k + 1, tile_range.count)
            factors = [f for f in (2, 4, 8, 16, 32, 64) if min(h, w) // f >= s]
            if factors:  # averaged overviews: a coarse tile of a city's map reads one of them, not the whole map
                dst.build_overviews(factors, Resampling.average)

    return atomic_write(Path(path), write)


@dataclass(frozen=True)
class MapFetchResult:
    """What :func:`fetch_map` wrote and how: the map, its tiles, how many were fetched and how many came from the cache."""

    path: Path
    tile_range: TileRange
    fetched: int
    cached: int
    requests: int  # HTTP requests, retries included

    def describe(self) -> str:
        r = self.tile_range
        h, w = r.size_hw_px
        return (
            f"wrote {self.path}: {r.count} tiles at zoom {r.zoom} ({r.cols} x {r.rows}, {w} x {h} px, "
            f"{mercator_metres_per_pixel(r.zoom, r.tile_size_px):.4f} m/px in EPSG:3857); "
            f"{self.fetched} fetched, {self.cached} from the cache ({self.requests} requests)"
        )


def check_tile_count(tile_range: TileRange, max_tiles: int) -> None:
    """Refuse (a ValueError) a request of more than ``max_tiles`` tiles, before anything is fetched."""
    if tile_range.count > max_tiles:
        raise ValueError(
            f"the bounds need {tile_range.count} tiles at zoom {tile_range.zoom} ({tile_range.cols} x {tile_range.rows}), "
            f"more than the limit of {max_tiles} (--max-tiles); ask for a smaller area or a lower zoom, or raise the limit"
        )


def fetch_tiles(source: TileSource, tile_range: TileRange, progress: Progress | None = None) -> int:
    """Have every tile of ``tile_range`` in ``source``'s cache -> how many had to be fetched."""
    fetched = 0
    for k, (x, y) in enumerate(tile_range.tiles()):
        fetched += source.ensure(tile_range.zoom, x, y)
        if progress is not None:
            progress("fetch tiles", k + 1, tile_range.count)
    return fetched


def fetch_map(
    out: Path,
    bounds: LonLatBounds,
    url_template: str,
    zoom: int,
    cache_dir: Path | None = None,
    attribution: str | None = None,
    config: FetchConfig = FetchConfig(),
    progress: Progress | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> MapFetchResult:
    """XYZ tiles covering ``bounds`` at ``zoom`` -> an EPSG:3857 GeoTIFF at ``out`` (``cache_dir``: keep the tiles; None: a
    temporary folder, removed afterwards). Nothing is fetched when the request is too large or the URL malformed."""
    check_url_template(url_template)
    tile_range = tile_range_for_bounds(bounds, zoom)
    check_tile_count(tile_range, config.max_tiles)
    folder = contextlib.nullcontext(cache_dir) if cache_dir is not None else tempfile.TemporaryDirectory(prefix="g2s-tiles-")
    with folder as cache:
        source = TileSource(url_template, Path(cache), config, clock, sleep)
        fetched = fetch_tiles(source, tile_range, progress)
        read = lambda x, y: source.read(zoom, x, y)
        path = write_tile_mosaic_geotiff(out, tile_range, read, attribution, progress)
    return MapFetchResult(path, tile_range, fetched, tile_range.count - fetched, source.requests)
