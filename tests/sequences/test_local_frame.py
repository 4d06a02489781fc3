import numpy as np
import pytest
from pyproj import Geod, Proj, Transformer

from sequences.kitti_raw import KittiRawLog
from sequences.local_frame import LocalFrame


def test_round_trip_lat_lon():
    frame = LocalFrame(49.015, 8.434)
    lat = 49.015 + np.linspace(-0.01, 0.01, 7)
    lon = 8.434 + np.linspace(0.02, -0.02, 7)
    east, north = frame.to_local(lat, lon)
    lat2, lon2 = frame.to_latlon(east, north)
    np.testing.assert_allclose(lat2, lat, atol=1e-10)
    np.testing.assert_allclose(lon2, lon, atol=1e-10)


def test_origin_is_zero_and_axes_point_east_and_north():
    frame = LocalFrame(49.0, 8.0)
    e0, n0 = frame.to_local(49.0, 8.0)
    assert abs(e0) < 1e-9 and abs(n0) < 1e-9
    e_north, n_north = frame.to_local(49.001, 8.0)
    e_east, n_east = frame.to_local(49.0, 8.001)
    assert abs(e_north) < 1e-6 and n_north > 100  # 0.001 deg of latitude is about 111 m north
    assert e_east > 70 and abs(n_east) < 0.01


def test_rejects_impossible_origin():
    with pytest.raises(ValueError, match="latitude"):
        LocalFrame(123.0, 8.0)


def test_drive_0001_agrees_with_independent_utm_to_1cm(kitti_raw_0001):
    log = KittiRawLog(kitti_raw_0001)
    lat, lon = log.oxts_values[:, 0], log.oxts_values[:, 1]
    east, north = log.local_frame.to_local(lat, lon)

    # Independent: UTM zone 32N, with its scale factor and grid convergence at the origin removed.
    utm = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True)
    ux, uy = utm.transform(lon, lat)
    factors = Proj("EPSG:32632").get_factors(lon[0], lat[0])
    gamma = np.deg2rad(factors.meridian_convergence)  # angle from true north to grid north
    k = factors.meridional_scale
    dx, dy = (ux - ux[0]) / k, (uy - uy[0]) / k
    c, s = np.cos(-gamma), np.sin(-gamma)
    east_utm, north_utm = c * dx - s * dy, s * dx + c * dy
    assert np.max(np.hypot(east - east_utm, north - north_utm)) < 0.01
    # And the raw UTM, uncorrected, would be off by decimetres over this 107 m drive: the correction matters.
    assert np.max(np.hypot(east - (ux - ux[0]), north - (uy - uy[0]))) > 0.3

    # Independent again: geodesic distance and azimuth from the origin.
    az, _, dist = Geod(ellps="WGS84").inv(np.full_like(lon, lon[0]), np.full_like(lat, lat[0]), lon, lat)
    np.testing.assert_allclose(east, dist * np.sin(np.deg2rad(az)), atol=0.01)
    np.testing.assert_allclose(north, dist * np.cos(np.deg2rad(az)), atol=0.01)
