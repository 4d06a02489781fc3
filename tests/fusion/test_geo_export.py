"""WGS84 exports of the fused trajectory (known answers from pyproj.Geod) and the ATE against evo's."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from fusion.geo_export import (
    CSV_COLUMNS,
    covariance_to_enu,
    meridian_convergence_rad,
    write_geo_outputs,
    write_geojson,
    write_wgs84_csv,
)
from fusion.metrics import CHI2_2DOF_95, ate_rmse_m
from sequences.local_frame import LocalFrame
from sequences.trajectory_io import planar_to_poses, write_tum_trajectory

GEOD = pyproj.Geod(ellps="WGS84")
MUNICH = LocalFrame(48.137, 11.575)
NORTH60 = LocalFrame(60.0, 10.0)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _hand_yaw_enu(frame: LocalFrame, pose: np.ndarray, step_m: float = 0.5) -> float:
    """Heading CCW from true east, by hand: two points either side of ``pose`` along its yaw -> lat/lon -> Geod azimuth."""
    x, y, yaw = pose
    d = step_m * np.array([math.cos(yaw), math.sin(yaw)])
    lat, lon = frame.to_latlon(np.array([x - d[0], x + d[0]]), np.array([y - d[1], y + d[1]]))
    azimuth_deg, _, _ = GEOD.inv(lon[0], lat[0], lon[1], lat[1])  # clockwise from true north
    return math.remainder(math.pi / 2 - math.radians(azimuth_deg), 2 * math.pi)


def _cov(sxx: float, syy: float, sxy: float, syaw: float, cross: float = 0.0) -> np.ndarray:
    return np.array([[sxx, sxy, cross], [sxy, syy, 0.5 * cross], [cross, 0.5 * cross, syaw]])


# Positions and headings ----------------------------------------------------------------------------------


def test_point_100m_east_lands_at_the_geod_forward_longitude(tmp_path):
    path = write_wgs84_csv(tmp_path / "g.csv", np.array([0.0]), np.array([[100.0, 0.0, 0.0]]), np.eye(3)[None], MUNICH)
    row = _read_csv(path)[0]
    lon_hand, lat_hand, _ = GEOD.fwd(MUNICH.origin_lon_deg, MUNICH.origin_lat_deg, 90.0, 100.0)
    assert float(row["lon_deg"]) == pytest.approx(lon_hand, abs=1e-9)
    assert float(row["lat_deg"]) == pytest.approx(lat_hand, abs=1e-9)
    # And by the prime-vertical radius: 100 m along the parallel is 100 / (N cos(lat)) radians of longitude.
    a, f = 6378137.0, 1 / 298.257223563
    phi = math.radians(MUNICH.origin_lat_deg)
    prime_vertical = a / math.sqrt(1 - f * (2 - f) * math.sin(phi) ** 2)
    assert float(row["lon_deg"]) - MUNICH.origin_lon_deg == pytest.approx(math.degrees(100.0 / (prime_vertical * math.cos(phi))), abs=1e-9)


def test_yaw_zero_at_the_origin_is_yaw_enu_zero(tmp_path):
    row = _read_csv(write_wgs84_csv(tmp_path / "g.csv", np.array([1.5]), np.zeros((1, 3)), np.eye(3)[None], MUNICH))[0]
    assert list(row) == list(CSV_COLUMNS)
    assert float(row["yaw_enu_rad"]) == 0.0
    assert float(row["lat_deg"]) == pytest.approx(MUNICH.origin_lat_deg, abs=1e-10)
    assert float(row["lon_deg"]) == pytest.approx(MUNICH.origin_lon_deg, abs=1e-10)


def test_convergence_sign_and_size_by_hand():
    lat, lon = NORTH60.to_latlon(np.array([5000.0, -5000.0]), np.array([0.0, 0.0]))
    gamma = meridian_convergence_rad(NORTH60, lat, lon)
    # Spherical first order: gamma = delta_lon * sin(lat); true north leans towards the origin's meridian.
    hand = np.radians(lon - NORTH60.origin_lon_deg) * np.sin(np.radians(lat))
    np.testing.assert_allclose(gamma, hand, rtol=1e-3)
    assert gamma[0] > 1e-3 and gamma[1] < -1e-3
    # The sign, geometrically: a step due north (Geod) from the point goes towards grid west east of the meridian.
    lon_n, lat_n, _ = GEOD.fwd(lon[0], lat[0], 0.0, 10.0)
    east, north = NORTH60.to_local(np.array(lat_n), np.array(lon_n))
    assert math.atan2(-(float(east) - 5000.0), float(north)) == pytest.approx(gamma[0], rel=1e-5)


@pytest.mark.parametrize("yaw", [0.0, 0.7, math.pi / 2, -2.5, 3.1])
@pytest.mark.parametrize("x_m", [5000.0, -5000.0])
def test_yaw_enu_5km_from_the_meridian_matches_the_geod_heading(tmp_path, yaw, x_m):
    pose = np.array([x_m, 300.0, yaw])
    row = _read_csv(write_wgs84_csv(tmp_path / "g.csv", np.array([0.0]), pose[None], np.eye(3)[None], NORTH60))[0]
    yaw_enu = float(row["yaw_enu_rad"])
    assert yaw_enu == pytest.approx(_hand_yaw_enu(NORTH60, pose), abs=2e-7)  # gamma is 1.35e-3 rad here
    assert abs(math.remainder(yaw - yaw_enu, 2 * math.pi)) > 1e-3  # the correction is really there


# Covariances -----------------------------------------------------------------------------------------------


def test_covariance_rotation_keeps_the_trace_and_turns_the_axes_by_gamma():
    cov = _cov(9.0, 1.0, 2.0, 0.01, cross=0.05)[None]
    gamma = np.array([0.3])
    enu = covariance_to_enu(cov, gamma)[0]
    assert np.trace(enu) == pytest.approx(np.trace(cov[0]))
    assert np.trace(enu[:2, :2]) == pytest.approx(np.trace(cov[0, :2, :2]))
    assert enu[2, 2] == cov[0, 2, 2]
    np.testing.assert_allclose(np.linalg.eigvalsh(enu), np.linalg.eigvalsh(cov[0]), atol=1e-12)
    major_grid = np.linalg.eigh(cov[0, :2, :2])[1][:, 1]
    major_enu = np.linalg.eigh(enu[:2, :2])[1][:, 1]
    turned = math.atan2(major_enu[1], major_enu[0]) - math.atan2(major_grid[1], major_grid[0])
    assert math.remainder(turned, math.pi) == pytest.approx(-0.3)  # an axis, so modulo pi


def test_csv_covariance_major_axis_points_along_the_geod_heading(tmp_path):
    # A covariance elongated along grid yaw 0.7, 5 km east at 60 deg N: in true ENU its major axis is the true heading.
    yaw = 0.7
    r = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    cov = np.eye(3) * 0.02
    cov[:2, :2] = r @ np.diag([16.0, 0.25]) @ r.T
    pose = np.array([5000.0, 0.0, yaw])
    row = _read_csv(write_wgs84_csv(tmp_path / "g.csv", np.array([0.0]), pose[None], cov[None], NORTH60))[0]
    enu = np.array([[float(row["cov_ee_m2"]), float(row["cov_en_m2"])], [float(row["cov_en_m2"]), float(row["cov_nn_m2"])]])
    major = np.linalg.eigh(enu)[1][:, 1]
    assert math.remainder(math.atan2(major[1], major[0]) - _hand_yaw_enu(NORTH60, pose), math.pi) == pytest.approx(0.0, abs=1e-6)
    assert np.trace(enu) == pytest.approx(16.25, rel=1e-8)
    assert float(row["cov_yaw_rad2"]) == pytest.approx(0.02)


# NaN rows --------------------------------------------------------------------------------------------------


def _track(n: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) * 0.1
    poses = np.stack([np.linspace(0, 50, n), np.linspace(0, 20, n), np.linspace(0, 1, n)], axis=1)
    covs = np.tile(np.diag([4.0, 1.0, 0.01]), (n, 1, 1))
    return t, poses, covs


def test_csv_nan_rows_are_empty(tmp_path):
    t, poses, covs = _track()
    poses[2] = np.nan
    covs[4, 1, 1] = np.nan
    rows = _read_csv(write_wgs84_csv(tmp_path / "g.csv", t, poses, covs, MUNICH))
    assert len(rows) == 6
    assert rows[2]["t"] == f"{t[2]:.9f}" and all(rows[2][c] == "" for c in CSV_COLUMNS[1:])
    # A NaN in the position block empties the position covariance (rotated, it mixes into all three); yaw stays.
    assert rows[4]["cov_nn_m2"] == rows[4]["cov_ee_m2"] == "" and rows[4]["cov_yaw_rad2"] != "" and rows[4]["lat_deg"] != ""
    assert all(v != "" for v in rows[0].values())


def test_geojson_is_valid_and_matches_to_latlon(tmp_path):
    t, poses, _ = _track(7)
    inlier = np.array([True, False, True, True, True, False, True])
    path = write_geojson(tmp_path / "f.geojson", t, poses, MUNICH, {"inlier": inlier, "sigma_m": np.arange(7) * 0.5})
    doc = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert doc["type"] == "FeatureCollection"
    track, *points = doc["features"]
    assert track["geometry"]["type"] == "LineString"
    coords = np.array(track["geometry"]["coordinates"])
    lat, lon = MUNICH.to_latlon(poses[:, 0], poses[:, 1])
    assert coords.shape == (7, 2)
    np.testing.assert_allclose(coords[:, 0], lon, atol=1e-9)  # [lon, lat] order
    np.testing.assert_allclose(coords[:, 1], lat, atol=1e-9)
    assert len(points) == 7
    p3 = points[3]
    assert p3["geometry"] == {"type": "Point", "coordinates": coords[3].tolist()}
    assert p3["properties"]["frame"] == 3 and p3["properties"]["t"] == pytest.approx(0.3)
    assert p3["properties"]["inlier"] is True and points[1]["properties"]["inlier"] is False
    assert p3["properties"]["sigma_m"] == 1.5
    assert p3["properties"]["yaw_enu_deg"] == pytest.approx(math.degrees(poses[3, 2]), abs=0.01)  # 40 m from the meridian


def test_geojson_nan_rows_become_null(tmp_path):
    t, poses, _ = _track(5)
    poses[1, 0] = np.nan
    text = write_geojson(tmp_path / "f.geojson", t, poses, MUNICH, {"q": np.array([1.0, 2.0, np.nan, 4.0, 5.0])}).read_text()
    assert "NaN" not in text and "Infinity" not in text
    track, *points = json.loads(text)["features"]
    assert len(track["geometry"]["coordinates"]) == 4
    assert points[1]["geometry"] is None and points[1]["properties"]["yaw_enu_deg"] is None
    assert points[2]["properties"]["q"] is None and points[2]["geometry"]["type"] == "Point"


def test_geojson_rejects_wrong_property_lengths_and_reserved_names(tmp_path):
    t, poses, _ = _track(3)
    with pytest.raises(ValueError, match="shape"):
        write_geojson(tmp_path / "f.geojson", t, poses, MUNICH, {"q": np.ones(2)})
    with pytest.raises(ValueError, match="clashes"):
        write_geojson(tmp_path / "f.geojson", t, poses, MUNICH, {"frame": np.ones(3)})
    assert not (tmp_path / "f.geojson").exists()


# Both files, atomically --------------------------------------------------------------------------------------


def test_write_geo_outputs_writes_both_beside_fused_tum(tmp_path):
    t, poses, covs = _track(4)
    write_tum_trajectory(tmp_path / "fused.tum", planar_to_poses(poses), t)
    paths = write_geo_outputs(tmp_path, t, poses, covs, MUNICH, properties={"inlier": np.array([1, 0, 1, 1])})
    assert paths == [tmp_path / "fused_wgs84.csv", tmp_path / "fused.geojson"]
    assert len(_read_csv(paths[0])) == 4
    props = json.loads(paths[1].read_text())["features"][1]["properties"]
    assert props["ellipse95_major_m"] == pytest.approx(math.sqrt(CHI2_2DOF_95 * 4.0))
    assert props["ellipse95_minor_m"] == pytest.approx(math.sqrt(CHI2_2DOF_95 * 1.0))
    assert abs(props["ellipse95_major_enu_deg"]) < 0.01  # along east (gamma is tiny 0 m from the meridian)
    assert props["inlier"] == 1


@pytest.mark.parametrize("which", ["csv", "geojson"])
def test_a_failed_write_leaves_the_earlier_file_intact(tmp_path, monkeypatch, which):
    t, poses, covs = _track(4)
    path = tmp_path / ("g.csv" if which == "csv" else "f.geojson")
    write = (lambda p: write_wgs84_csv(path, t, p, covs, MUNICH)) if which == "csv" else (lambda p: write_geojson(path, t, p, MUNICH))
    write(poses)
    before = path.read_text()

    def half_then_fail(self: Path, text: str, *args, **kwargs) -> int:
        with open(self, "w") as f:
            f.write(text[: len(text) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", half_then_fail)
    with pytest.raises(OSError, match="unchanged"):
        write(poses + 10.0)
    monkeypatch.undo()
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file left behind


# ATE against evo ---------------------------------------------------------------------------------------------


def _evo_ape_executable() -> str | None:
    """``evo_ape`` from the venv running the tests, else from PATH."""
    return shutil.which("evo_ape", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))


@pytest.mark.slow
def test_project_ate_agrees_with_evo_ape(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    from evo.core import metrics, sync

    rng = np.random.default_rng(7)
    n = 200
    t = 1000.0 + np.arange(n) * 0.1
    gt = np.cumsum(np.column_stack([np.full(n, 1.0), rng.normal(0, 0.2, n), rng.normal(0, 0.02, n)]), axis=0)
    fused = gt + np.column_stack([rng.normal(0, 0.8, (n, 2)), rng.normal(0, 0.01, n)])
    gt_path = write_tum_trajectory(tmp_path / "gt.tum", planar_to_poses(gt), t)
    fused_path = write_tum_trajectory(tmp_path / "fused.tum", planar_to_poses(fused), t)
    ours = ate_rmse_m(fused, gt)

    ref, est = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(gt_path), file_interface.read_tum_trajectory_file(fused_path)
    )
    assert ref.num_poses == n
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    evo_rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    assert evo_rmse == pytest.approx(ours, abs=1e-3)
    print(f"ATE ours {ours:.9f} m, evo API {evo_rmse:.9f} m, difference {abs(ours - evo_rmse):.3e} m")

    exe = _evo_ape_executable()
    if exe is None:
        pytest.skip("evo_ape executable not found in the venv or on PATH (the evo Python API agreed)")
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}  # evo keeps its settings under ~/.evo
    run = subprocess.run([exe, "tum", str(gt_path), str(fused_path)], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    match = re.search(r"^\s*rmse\s+([-+0-9.eE]+)\s*$", run.stdout, re.MULTILINE)
    assert match, run.stdout
    assert float(match.group(1)) == pytest.approx(ours, abs=1e-3)
    print(f"ATE evo_ape CLI {float(match.group(1)):.9f} m")
