"""Rerun recordings of a refinement, frame by frame on one timeline per log, with a do-nothing twin.

Entities (under ``<log name>/``):
- ``camera/image``, ``camera/confidence``: the ground image and the ground branch's confidence (heat);
- ``satellite/tile``, ``satellite/similarity`` (the similarity map as a heat overlay on the search window),
  ``satellite/positions`` (ground truth, prior, per-frame, fused, in tile pixels);
- ``overhead/features``: the projected, confidence-weighted ground features (norm), north up;
- ``world/trajectory/<row>`` (static line strips), ``world/pose/<row>`` (the current pose),
  ``world/covariance/measurement`` (calibrated), ``world/covariance/measurement_core`` (a right registration's)
  and ``world/covariance/fused`` (flat 2-sigma ellipsoids), local metres;
- ``map/<row>``: positions from lat/lon on a map view, with the trajectories as geo line strings;
- ``errors/<lateral_m|longitudinal_m|yaw_deg>/<row>``: scalar plots (where the log has ground truth).
A blueprint lays these out. ``g2s view FILE`` opens a recording.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from fusion.measurement import PoseMeasurement
from fusion.viz.plots import ROW_COLOURS
from localizer.config import GeometryConfig
from localizer.metrics import heading_frame_errors
from localizer.registration import Registration
from sequences.drive_log import DriveLog
from sequences.satellite_map import SatelliteMap

SIGMA_SCALE = 2.0  # ellipses are drawn at 2 sigma


def heat(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 RGB with OpenCV's inferno map."""
    v = np.asarray(values, np.float32)
    lo = float(np.nanmin(v)) if lo is None else lo
    hi = float(np.nanmax(v)) if hi is None else hi
    scaled = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def ellipse_of(cov_xy: np.ndarray, scale: float = SIGMA_SCALE) -> tuple[np.ndarray, np.ndarray]:
    """2x2 covariance -> (half sizes (3,), quaternion xyzw (4,)) of a flat ellipsoid in the x-y plane."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_xy, float))
    angle = float(np.arctan2(vecs[1, 1], vecs[0, 1]))  # direction of the major axis
    half = np.array([scale * np.sqrt(max(vals[1], 0.0)), scale * np.sqrt(max(vals[0], 0.0)), 0.01])
    return half, np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


def similarity_overlay(reg: Registration, tile_px: int, tile_mpp: float, alpha: float = 0.55) -> np.ndarray:
    """(S, S, 4) RGBA: the similarity map painted over the tile pixels of the body positions it scores."""
    h, w = reg.similarity.shape
    m = reg.grid.metres_per_cell
    # Cell (r, c) is the body at offset ((c - crop_c) m, -(r - crop_r) m) from the tile centre.
    px_per_cell = m / tile_mpp
    c0 = tile_px / 2 + (0 - reg.grid.crop_col - 0.5) * px_per_cell
    r0 = tile_px / 2 + (0 - reg.grid.crop_row - 0.5) * px_per_cell
    out = np.zeros((tile_px, tile_px, 4), np.uint8)
    big = cv2.resize(heat(reg.similarity), (int(round(w * px_per_cell)), int(round(h * px_per_cell))), interpolation=cv2.INTER_NEAREST)
    r0, c0 = int(round(r0)), int(round(c0))
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + big.shape[0], tile_px), min(c0 + big.shape[1], tile_px)
    if re > rs and ce > cs:
        out[rs:re, cs:ce, :3] = big[rs - r0 : re - r0, cs - c0 : ce - c0]
        out[rs:re, cs:ce, 3] = int(alpha * 255)
    return out


class NullRecorder:
    """The do-nothing twin: the pipeline calls it the same way and nothing is logged."""

    def log_refinement(self, *args, **kwargs) -> None:
        return None


class RerunRecorder:
    """Logs a refinement to a rerun recording: ``save`` to an .rrd file, ``spawn`` a viewer, or ``serve`` the web viewer."""

    def __init__(self, save: Path | None = None, spawn: bool = False, serve: bool = False, application_id: str = "g2s") -> None:
        import rerun as rr

        if not (save or spawn or serve):
            raise ValueError("a rerun recorder needs somewhere to send the recording: save, spawn or serve")
        self.rr = rr
        self.path = Path(save) if save is not None else None
        self._spawn, self._serve, self._application_id = spawn, serve, application_id
        self._stream = None  # opened on first use: a run that fails on its inputs leaves no file and no viewer

    @property
    def stream(self):
        """The recording stream, with its sinks opened the first time it is asked for."""
        if self._stream is None:
            rr = self.rr
            self._stream = rr.RecordingStream(self._application_id)
            sinks = []
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._partial = self.path.with_name(self.path.name + ".partial")  # renamed when complete
                sinks.append(rr.FileSink(str(self._partial)))
            if self._spawn:
                self._stream.spawn(connect=False)
                sinks.append(rr.GrpcSink())
            if self._serve:
                url = self._stream.serve_grpc()
                rr.serve_web_viewer(connect_to=url)
            elif sinks:
                self._stream.set_sinks(*sinks)
        return self._stream

    def blueprint(self, root: str):
        import rerun.blueprint as rrb

        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="camera", origin=f"{root}/camera"),
                    rrb.Spatial2DView(name="overhead view", origin=f"{root}/overhead"),
                ),
                rrb.Vertical(
                    rrb.Spatial2DView(name="satellite + similarity", origin=f"{root}/satellite"),
                    rrb.Spatial3DView(name="trajectories (local m)", origin=f"{root}/world"),
                ),
                rrb.Vertical(rrb.MapView(name="map", origin=f"{root}/map"), rrb.TimeSeriesView(name="errors", origin=f"{root}/errors")),
            ),
            collapse_panels=True,
        )

    def log_refinement(
        self,
        log: DriveLog,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        registration: Callable[[int], Registration | None],
        measurements: list[PoseMeasurement],
        estimates: dict[str, np.ndarray],
        fused_covariances: np.ndarray,
        ground_truth: np.ndarray | None,
        progress: Callable[[str, int, int], None] | None = None,
    ) -> Path | None:
        """``registration``: frame -> its registration (with its inspection images) or None, read one frame at a time."""
        rr, s = self.rr, self.stream
        root = log.name
        s.send_blueprint(self.blueprint(root))
        n = len(estimates["fused"])
        rows = dict(estimates)
        if ground_truth is not None:
            rows = {"ground_truth": ground_truth, **rows}
        rows.setdefault("gps_prior", log.prior_poses()[:n])
        lf = log.local_frame
        for name, poses in rows.items():
            ok = np.all(np.isfinite(poses), axis=1)
            xyz = np.column_stack([poses[ok, :2], np.zeros(ok.sum())])
            colour = ROW_COLOURS.get(name, (255, 255, 255))
            if name == "per_frame":
                s.log(f"{root}/world/trajectory/{name}", rr.Points3D(xyz, colors=[colour], radii=0.3), static=True)
            else:
                s.log(f"{root}/world/trajectory/{name}", rr.LineStrips3D([xyz], colors=[colour], radii=0.15), static=True)
                lat, lon = lf.to_latlon(poses[ok, 0], poses[ok, 1])
                s.log(
                    f"{root}/map/trajectory/{name}",
                    rr.GeoLineStrings(lat_lon=[np.column_stack([lat, lon])], colors=[colour], radii=rr.Radius.ui_points(2.0)),
                    static=True,
                )
        errors = {}
        if ground_truth is not None:
            for name, poses in estimates.items():
                errors[name] = heading_frame_errors(poses, ground_truth)
        meas = {m.frame: m for m in measurements}
        times = log.timestamps_s
        for i in range(n):
            s.set_time("frame", sequence=i)
            s.set_time("time", timestamp=float(times[i]))
            for name, poses in rows.items():
                if np.all(np.isfinite(poses[i])):
                    s.log(
                        f"{root}/world/pose/{name}",
                        rr.Points3D([[poses[i, 0], poses[i, 1], 0.0]], colors=[ROW_COLOURS.get(name, (255, 255, 255))], radii=0.6),
                    )
            half, quat = ellipse_of(fused_covariances[i, :2, :2])
            fx, fy = estimates["fused"][i, :2]
            s.log(
                f"{root}/world/covariance/fused",
                rr.Ellipsoids3D(
                    centers=[[fx, fy, 0.0]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)], colors=[ROW_COLOURS["fused"]]
                ),
            )
            lat, lon = lf.to_latlon(np.array([fx]), np.array([fy]))
            s.log(
                f"{root}/map/fused",
                rr.GeoPoints(lat_lon=[[float(lat[0]), float(lon[0])]], colors=[ROW_COLOURS["fused"]], radii=rr.Radius.ui_points(6.0)),
            )
            for name, e in errors.items():
                if np.isfinite(e["lateral_m"][i]):
                    for figure in ("lateral_m", "longitudinal_m", "yaw_deg"):
                        s.log(f"{root}/errors/{figure}/{name}", rr.Scalars([float(e[figure][i])]))
            reg = registration(i)
            if reg is not None:
                self._log_registration(root, log, satellite, geometry, reg, meas.get(i), rows, i)
            if progress is not None:
                progress("rerun", i + 1, n)
        s.flush()
        if self.path is not None:
            s.disconnect()
            self._partial.replace(self.path)
        return self.path

    def _log_registration(
        self,
        root: str,
        log: DriveLog,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        reg: Registration,
        m: PoseMeasurement | None,
        rows: dict[str, np.ndarray],
        i: int,
    ) -> None:
        rr, s = self.rr, self.stream
        frame = log[i]
        s.log(f"{root}/camera/image", rr.Image(frame.image))
        if reg.views is not None:
            conf = cv2.resize(reg.views.confidence, frame.image_size_wh, interpolation=cv2.INTER_LINEAR)
            s.log(f"{root}/camera/confidence", rr.Image(heat(conf, 0.0, 1.0)))
            overhead = np.where(reg.views.overhead_mask, reg.views.overhead, np.nan)
            s.log(f"{root}/overhead/features", rr.Image(heat(np.nan_to_num(overhead, nan=0.0))))
        tile = satellite.cut_tile(reg.tile_centre_en, geometry.satellite_px, geometry.satellite_mpp, allow_outside=True)
        s.log(f"{root}/satellite/tile", rr.Image(tile.image))
        s.log(f"{root}/satellite/similarity", rr.Image(similarity_overlay(reg, geometry.satellite_px, geometry.satellite_mpp)))
        names, points, colours = [], [], []
        for name, poses in rows.items():
            if np.all(np.isfinite(poses[i])):
                col, row = tile.grid.en_to_pixel(np.array([poses[i, 0]]), np.array([poses[i, 1]]))
                names.append(name)
                points.append([float(col[0]), float(row[0])])
                colours.append(ROW_COLOURS.get(name, (255, 255, 255)))
        s.log(f"{root}/satellite/positions", rr.Points2D(points, colors=colours, radii=3.0, labels=names))
        if m is not None:
            # The calibrated covariance (long along the road: the chance of another stretch of it) and the core one
            # (a right registration's scatter, what the robust factor takes).
            colour = ROW_COLOURS["per_frame"] if m.inlier else (120, 120, 120)
            for entity, cov in (("measurement", m.cov), ("measurement_core", m.core_cov)):
                if cov is None:
                    continue
                half, quat = ellipse_of(cov[:2, :2])
                s.log(
                    f"{root}/world/covariance/{entity}",
                    rr.Ellipsoids3D(
                        centers=[[m.x_m, m.y_m, 0.0]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)], colors=[colour]
                    ),
                )
            s.log(
                f"{root}/quality",
                rr.TextLog(
                    f"frame {i}: peak ratio {m.peak_ratio:.3g}, entropy {m.entropy:.3f}, "
                    f"mode mass {m.mode_mass:.3f}, {'inlier' if m.inlier else 'rejected'}"
                ),
            )


def entity_paths(rrd: Path) -> list[str]:
    """The entity paths a saved recording holds (for tests and checks)."""
    import rerun.chunk as rc

    summary = rc.RrdReader(str(rrd)).store().summary()
    return [line.split(" ", 1)[0] for line in summary.splitlines() if line.startswith("/")]
