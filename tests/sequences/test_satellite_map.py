import cv2
import numpy as np
import pytest
import tifffile
from pyproj import Transformer

from sequences.errors import DataError
from sequences.geotiff import read_georeference, write_geotiff
from sequences.images import write_png
from sequences.local_frame import LocalFrame
from sequences.satellite_map import GeoTiffMap, TileFolderMap, TileGrid


def test_tile_grid_pixels_to_metres_by_hand():
    grid = TileGrid((100.0, 50.0), (4, 6), 0.5)
    e, n = grid.pixel_to_en(np.array([0, 5, 2.5]), np.array([0, 3, 1.5]))
    # Top-left pixel centre: 2.75 m west and 1.25 m north... of the centre: (6/2 - 0.5) * 0.5 = 1.25 m west.
    np.testing.assert_allclose(e, [100 - 1.25, 100 + 1.25, 100.0])
    np.testing.assert_allclose(n, [50 + 0.75, 50 - 0.75, 50.0])
    col, row = grid.en_to_pixel(e, n)
    np.testing.assert_allclose(col, [0, 5, 2.5])
    np.testing.assert_allclose(row, [0, 3, 1.5])
    corners = grid.corners_en()
    np.testing.assert_allclose(corners[0], [98.5, 51.0])
    np.testing.assert_allclose(corners[2], [101.5, 49.0])


def _vienna_frame():
    to_wgs = Transformer.from_crs("EPSG:31256", "EPSG:4326", always_xy=True)
    lon, lat = to_wgs.transform(-1750.0 + 250.0, 338800.0 - 250.0)  # the raster's centre
    return LocalFrame(float(lat), float(lon))


def test_vienna_geotiff_extent(vienna_geotiff):
    ref = read_georeference(vienna_geotiff)
    assert ref.crs.to_epsg() == 31256
    m = GeoTiffMap(vienna_geotiff, _vienna_frame())
    assert m.size_hw == (1667, 1667)
    w, h = m.extent_m()
    assert w == pytest.approx(500.0, abs=0.01) and h == pytest.approx(500.0, abs=0.01)
    corners = m.bounds_en()
    assert np.all(np.abs(np.abs(corners) - 250.0) < 0.2)  # the frame is centred on the raster


def test_vienna_crop_at_lat_lon_lands_where_the_georeference_says(vienna_geotiff):
    frame = _vienna_frame()
    m = GeoTiffMap(vienna_geotiff, frame)
    image = m.read_pixels()
    to_crs = Transformer.from_crs("EPSG:4326", "EPSG:31256", always_xy=True)
    for lat, lon in [
        (frame.origin_lat_deg + 0.0009, frame.origin_lon_deg - 0.0011),
        (frame.origin_lat_deg - 0.0013, frame.origin_lon_deg + 0.0016),
    ]:
        # Independent: lat/lon -> EPSG:31256 -> raster pixel by the tiepoint and pixel scale.
        x, y = to_crs.transform(lon, lat)
        col = (x - (-1750.0)) / 0.29994001199760045
        row = (338800.0 - y) / 0.29994001199760045
        east, north = frame.to_local(lat, lon)
        tile = m.cut_tile((float(east), float(north)), 64, 0.29994001199760045)
        # Tile pixel (r, j) is raster pixel (row - 32 + r, col - 32 + j) (pixel-centre indices): sample it there.
        j = np.arange(64, dtype=np.float32)
        map_x, map_y = np.meshgrid(col - 32 + j, row - 32 + j)
        expected = cv2.remap(image, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR).astype(float)
        diff = np.abs(tile.image.astype(float) - expected)[4:-4, 4:-4].mean()
        one_px_off = np.abs(tile.image.astype(float)[4:-4, 5:-3] - expected[4:-4, 4:-4]).mean()
        assert diff < 1.0 and one_px_off > 5 * diff


def test_tile_outside_map_is_refused(vienna_geotiff):
    m = GeoTiffMap(vienna_geotiff, _vienna_frame())
    with pytest.raises(DataError, match="extends outside the map"):
        m.cut_tile((240.0, 0.0), 512, 0.2)


def test_written_geotiff_reads_back_exactly(tmp_path):
    frame = LocalFrame(49.0, 8.5)
    utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    x0, y0 = utm.transform(8.5, 49.0)
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (400, 500, 3), dtype=np.uint8)
    path = write_geotiff(tmp_path / "m.tif", rgb, 32632, (x0 - 50.0, y0 + 40.0), 0.2)
    ref = read_georeference(path)
    assert ref.crs.to_epsg() == 32632
    np.testing.assert_allclose(ref.px_to_crs(0.0, 0.0), (x0 - 50.0, y0 + 40.0))
    m = GeoTiffMap(path, frame)
    np.testing.assert_array_equal(m.read_pixels(), rgb)
    # The origin (lat 49, lon 8.5) is raster point (250, 200) (continuous coordinates).
    col, row = m.en_to_raster_px(0.0, 0.0)
    assert col == pytest.approx(250.0, abs=1e-6) and row == pytest.approx(200.0, abs=1e-6)


def test_geotiff_without_georeference_or_with_unknown_crs(tmp_path):
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, np.zeros((8, 8, 3), np.uint8), photometric="rgb")
    with pytest.raises(DataError, match=r"plain\.tif: no georeference"):
        read_georeference(plain)
    bogus = tmp_path / "bogus.tif"  # GeoKeys naming EPSG:9999, which does not exist
    geokeys = (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 9999)
    tags = [(33550, "d", 3, (1.0, 1.0, 0.0), False), (33922, "d", 6, (0.0,) * 6, False), (34735, "H", len(geokeys), geokeys, False)]
    tifffile.imwrite(bogus, np.zeros((8, 8, 3), np.uint8), photometric="rgb", extratags=tags)
    with pytest.raises(DataError, match=r"bogus\.tif: its CRS .* is not tied to the Earth"):
        read_georeference(bogus)


def test_tile_folder_map_serves_from_nearest_tile(tmp_path):
    frame = LocalFrame(49.0, 8.5)
    rng = np.random.default_rng(2)
    tiles = []
    for k, centre in enumerate([(0.0, 0.0), (60.0, 0.0)]):
        image = rng.integers(0, 255, (100, 100, 3), dtype=np.uint8)
        write_png(tmp_path / f"{k}.png", image)
        tiles.append((tmp_path / f"{k}.png", centre, 0.5))
    m = TileFolderMap(tiles, frame, "test")
    # A same-resolution tile at the second centre is that stored tile exactly.
    stored = cv2.imread(str(tmp_path / "1.png"))[:, :, ::-1]
    np.testing.assert_array_equal(m.cut_tile((60.0, 0.0), 100, 0.5).image, stored)
    # Shift by one pixel east: columns move left by one.
    np.testing.assert_array_equal(m.cut_tile((60.5, 0.0), 40, 0.5).image[:, :-1], stored[30:70, 31:70])
    with pytest.raises(DataError, match="no stored tile covers"):
        m.cut_tile((30.0, 0.0), 100, 0.5)


def test_geographic_and_wkt_geotiffs_cut_where_their_georeference_says(tmp_path):
    """A map in lat/lon (EPSG:4326) and one whose CRS is WKT only (no EPSG code): the local origin lands on the raster
    point the georeference puts it at, computed here by hand."""
    frame = LocalFrame(49.0, 8.5)
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 255, (200, 300, 3), dtype=np.uint8)
    geo = GeoTiffMap(write_geotiff(tmp_path / "geo.tif", rgb, 4326, (8.499, 49.0005), 1e-5), frame)
    col, row = geo.en_to_raster_px(0.0, 0.0)
    assert col == pytest.approx(100.0, abs=1e-6) and row == pytest.approx(50.0, abs=1e-6)  # 0.001 deg east, 0.0005 deg south
    width_m, height_m = geo.extent_m()
    assert width_m == pytest.approx(300 * 1e-5 * 111_320 * np.cos(np.radians(49.0)), rel=2e-3)
    wkt = "+proj=tmerc +lat_0=49 +lon_0=8.5 +k=0.9996 +x_0=500000 +y_0=0 +ellps=GRS80 +units=m +no_defs"
    custom = GeoTiffMap(write_geotiff(tmp_path / "wkt.tif", rgb, wkt, (500000.0 - 30.0, 20.0), 0.2), frame)
    assert read_georeference(custom.path).crs.to_epsg() is None
    col, row = custom.en_to_raster_px(0.0, 0.0)
    assert col == pytest.approx(30.0 / 0.2, abs=0.05) and row == pytest.approx(20.0 / 0.2, abs=0.05)  # k=0.9996 near the origin
    tile = custom.cut_tile((0.0, 0.0), 20, 0.2)
    np.testing.assert_array_less(np.abs(tile.image.astype(int) - rgb[90:110, 140:160]).mean(), 25)


def test_tiles_may_reach_outside_the_map_when_asked(vienna_geotiff, tmp_path):
    m = GeoTiffMap(vienna_geotiff, _vienna_frame())
    tile = m.cut_tile((240.0, 0.0), 100, 0.3, allow_outside=True)
    # The map ends 10 m east of the tile's centre, at column 83 of 100: east of it the tile is black.
    assert tile.image[:, 86:].max() == 0 and tile.image[:, :80].min(axis=2).mean() > 20
    frame = LocalFrame(49.0, 8.5)
    write_png(tmp_path / "t.png", np.full((100, 100, 3), 200, np.uint8))
    folder = TileFolderMap([(tmp_path / "t.png", (0.0, 0.0), 0.5)], frame, "one")
    shifted = folder.cut_tile((20.0, 0.0), 100, 0.5, allow_outside=True).image
    assert shifted[:, :50].min() == 200 and shifted[:, 70:].max() == 0


def test_a_cloud_optimized_geotiff_serves_coarse_tiles_from_its_overviews(tmp_path):
    """A COG (GDAL's COG driver: tiled, averaged overviews inside) and a plain GeoTIFF of the same pixels: the COG has
    overviews, its fine tiles are the plain file's exactly, and a tile 8x coarser than the map, read from an overview,
    matches the plain file's (read at full resolution and smoothed) to a few grey levels."""
    import rasterio
    from rasterio.transform import Affine

    rng = np.random.default_rng(5)
    blocks = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
    rgb = cv2.GaussianBlur(np.repeat(np.repeat(blocks, 32, axis=0), 32, axis=1), (0, 0), 3)  # 3.2 m squares, soft edges
    utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    x0, y0 = utm.transform(8.5, 49.0)
    maps = {}
    for driver in ("COG", "GTiff"):
        profile = dict(driver=driver, width=2048, height=2048, count=3, dtype="uint8", crs="EPSG:32632", compress="deflate")
        profile |= dict(transform=Affine(0.1, 0.0, x0 - 102.4, 0.0, -0.1, y0 + 102.4))
        profile |= {"overview_resampling": "average"} if driver == "COG" else {}
        with rasterio.open(tmp_path / f"{driver}.tif", "w", **profile) as dst:
            dst.write(np.moveaxis(rgb, 2, 0))
        maps[driver] = GeoTiffMap(tmp_path / f"{driver}.tif", LocalFrame(49.0, 8.5))
    assert maps["COG"].overview_factors[:2] == [2, 4] and maps["GTiff"].overview_factors == []
    fine = [m.cut_tile((3.0, -2.0), 64, 0.1).image for m in maps.values()]
    np.testing.assert_array_equal(fine[0], fine[1])
    coarse = [m.cut_tile((0.0, 0.0), 128, 0.8).image.astype(float) for m in maps.values()]
    assert np.abs(coarse[0] - coarse[1])[4:-4, 4:-4].mean() < 3.0
    assert coarse[0][4:-4, 4:-4].std() > 5.0  # and the tiles are not flat: the comparison sees the texture
