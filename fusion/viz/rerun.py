"""Rerun recordings of a refinement, frame by frame on one timeline per log, with a do-nothing twin.

Entities (under ``<log name>/``):
- ``camera/image``, ``camera/confidence``: the ground image and, drawn over it half transparent, the ground
  branch's confidence (heat);
- ``overhead/features``: the projected, confidence-weighted ground features (norm), north up;
- ``satellite/tile``, ``satellite/similarity`` (the similarity map as a heat overlay on the search window),
  ``satellite/positions`` (ground truth, prior, per-frame, fused, in tile pixels; named on hover, not on the tile)
  and ``satellite/legend`` (one labelled marker per row, beside the tile);
- ``map2d/satellite`` (a north-up cut of the satellite map around the whole drive, placed in local metres),
  ``map2d/trajectory/<row>``, ``map2d/pose/<row>``, ``map2d/covariance/<fused|measurement|measurement_core>``
  (2-sigma ellipses as polylines) and ``map2d/legend``: a 2-D view in local metres, x east and y *south*
  (rerun's 2-D views grow y downwards), that needs no internet;
- ``world/trajectory/<row>`` (static line strips), ``world/pose/<row>`` (the current pose),
  ``world/covariance/measurement`` (calibrated), ``world/covariance/measurement_core`` (a right registration's)
  and ``world/covariance/fused`` (flat 2-sigma ellipsoids), local metres, 3-D;
- ``map/<row>``: positions from lat/lon on a map view (online tiles), with the trajectories as geo line strings;
- ``errors/<lateral_m|longitudinal_m|yaw_deg>/<row>``: scalar plots (where the log has ground truth), each series
  named and coloured like its row (``fusion.viz.plots.ROW_COLOURS``);
- ``quality/<peak_ratio|entropy|mode_mass|inlier>`` (scalars) and ``quality/log`` (text): each measurement's quality.
Every image and overlay sharing a view has an explicit draw order (``DRAW_ORDER``: higher on top). A blueprint lays
these out and opens the viewer paused on the ``frame`` timeline (rerun 0.46 places the time cursor itself, at
the last frame: the blueprint has no field for it). ``g2s view FILE`` opens a recording.
"""

from __future__ import annotations

import functools
import inspect
import math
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
from sequences.errors import DataError
from sequences.satellite_map import SatelliteMap

SIGMA_SCALE = 2.0  # ellipses are drawn at 2 sigma

#: Draw order of everything that shares a 2-D view (rerun draws higher on top; each view has its own order).
DRAW_ORDER = {
    "camera/image": 0.0,
    "camera/confidence": 1.0,  # over the camera image, half transparent
    "overhead/features": 0.0,
    "satellite/tile": 0.0,
    "satellite/similarity": 1.0,  # over the tile (its alpha shows the tile through)
    "satellite/positions": 10.0,
    "satellite/legend": 11.0,
    "map2d/satellite": 0.0,
    "map2d/trajectory": 5.0,
    "map2d/covariance": 6.0,
    "map2d/pose": 10.0,
    "map2d/legend": 11.0,
}
CONFIDENCE_OPACITY = 0.5
#: The error plots, one time-series view each: (figure, its view's title).
ERROR_FIGURES = (("lateral_m", "lateral error (m)"), ("longitudinal_m", "longitudinal error (m)"), ("yaw_deg", "yaw error (deg)"))
#: The quality series of each measurement and their colours (all on the per-frame measurements' frames).
QUALITY_COLOURS = {
    "peak_ratio": ROW_COLOURS["per_frame"],
    "entropy": (190, 110, 255),
    "mode_mass": (0, 200, 190),
    "inlier": (150, 150, 150),
}
LEGEND_X_SHARE = 1.15  # the tile's legend sits this many tile widths from its left edge (beside the tile)
LEGEND_BOUNDS_SHARE = 1.35  # and its view opens this many tile widths wide, the legend's labels inside
MAP_MARGIN_M = 25.0  # around the drive, in the 2-D map view
MAP_MAX_PX = 1600  # longest side of the satellite image under the 2-D map view
_DEFAULT_COLOUR = (255, 255, 255)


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


def ellipse_polyline(centre_xy, cov_xy: np.ndarray, scale: float = SIGMA_SCALE, n: int = 48) -> np.ndarray:
    """(n + 1, 2) closed polyline of the ``scale``-sigma ellipse of a 2x2 covariance around ``centre_xy`` (any rotation)."""
    vals, vecs = np.linalg.eigh(np.asarray(cov_xy, float))
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    unit = np.stack([np.cos(t), np.sin(t)], axis=1) * (scale * np.sqrt(np.maximum(vals, 0.0)))
    return np.asarray(centre_xy, float) + unit @ vecs.T


def map_view_xy(east_m, north_m) -> np.ndarray:
    """Local (east, north) -> the 2-D map view's coordinates (x east, y south: rerun's 2-D views grow y downwards)."""
    return np.column_stack([np.asarray(east_m, float), -np.asarray(north_m, float)])


def drive_extent(rows: dict[str, np.ndarray], margin_m: float = MAP_MARGIN_M) -> tuple[np.ndarray, np.ndarray] | None:
    """(lo, hi) east/north corners of every finite position of every row, ``margin_m`` around; None if none is finite."""
    finite = [p[np.all(np.isfinite(p[:, :2]), axis=1), :2] for p in rows.values() if p is not None and len(p)]
    finite = [f for f in finite if len(f)]
    if not finite:
        return None
    xy = np.vstack(finite)
    return xy.min(0) - margin_m, xy.max(0) + margin_m


def map_zoom_level(extent_m: float, lat_deg: float, view_px: float = 480.0) -> float:
    """The web-map zoom level (256-px tiles) that shows ``extent_m`` across about ``view_px`` pixels at ``lat_deg``."""
    ground_mpp_at_zoom0 = 156543.03392 * math.cos(math.radians(lat_deg))
    zoom = math.log2(ground_mpp_at_zoom0 * view_px / max(float(extent_m), 1.0))
    return float(np.clip(zoom, 1.0, 19.0))


@functools.cache
def _paused_time_panel_class():
    """``rrb.TimePanel`` that also writes the time panel's play state (rerun 0.46's Python ``TimePanel`` has no
    ``play_state`` argument, though its viewer reads ``TimePanelBlueprint:play_state``; logged static, as the viewer
    writes it itself)."""
    import rerun.blueprint as rrb
    from rerun._baseclasses import ComponentDescriptor
    from rerun.blueprint.archetypes import TimePanelBlueprint
    from rerun.blueprint.components import PlayStateBatch

    class TimePanelWithPlayState(rrb.TimePanel):
        def __init__(self, *, play_state: str, **kwargs) -> None:
            super().__init__(**kwargs)
            self.play_state = play_state

        def _log_to_stream(self, stream) -> None:
            super()._log_to_stream(stream)
            descriptor = ComponentDescriptor(
                "TimePanelBlueprint:play_state", archetype=TimePanelBlueprint.NAME, component_type=PlayStateBatch._COMPONENT_TYPE
            )
            stream.log(self.blueprint_path(), [PlayStateBatch(self.play_state).described(descriptor)], static=True)

    return TimePanelWithPlayState


def time_panel(timeline: str = "frame", play_state: str = "paused", state: str = "collapsed"):
    """The blueprint's time panel: on ``timeline``, ``play_state``. Where the time cursor starts is the viewer's
    choice (rerun 0.46 puts it at the last time of a loaded recording; the blueprint has no field for it)."""
    import rerun.blueprint as rrb

    if "play_state" in inspect.signature(rrb.TimePanel.__init__).parameters:  # a rerun whose TimePanel takes it
        return rrb.TimePanel(timeline=timeline, play_state=play_state, state=state)
    return _paused_time_panel_class()(timeline=timeline, play_state=play_state, state=state)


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

    def blueprint(
        self,
        root: str,
        *,
        map_bounds: tuple[tuple[float, float], tuple[float, float]] | None = None,
        map_zoom: float | None = None,
        has_errors: bool = True,
        tile_px: int | None = None,
    ):
        """The layout. ``map_bounds``: ((x0, x1), (y0, y1)) the 2-D map view opens on, in its coordinates (x east,
        y south, metres); ``map_zoom``: the online map's zoom level; ``has_errors``: whether the log has ground truth
        (else the quality tab is the one open); ``tile_px``: the satellite tile's side, to open its view on the tile and
        the legend beside it (rerun centres a label on its point: the bounds leave room for the labels)."""
        import rerun.blueprint as rrb

        bounds = None if map_bounds is None else rrb.VisualBounds2D(x_range=map_bounds[0], y_range=map_bounds[1])
        tile_bounds = (
            None if tile_px is None else rrb.VisualBounds2D(x_range=(0.0, tile_px * LEGEND_BOUNDS_SHARE), y_range=(0.0, float(tile_px)))
        )
        errors = rrb.Vertical(
            *(rrb.TimeSeriesView(name=title, origin=f"{root}/errors/{figure}") for figure, title in ERROR_FIGURES), name="errors"
        )
        quality = rrb.Vertical(
            rrb.TimeSeriesView(name="quality: peak ratio", origin=f"{root}/quality", contents=["$origin/peak_ratio"]),
            rrb.TimeSeriesView(
                name="quality: entropy, mode mass, inlier (0 to 1)",
                origin=f"{root}/quality",
                contents=["$origin/entropy", "$origin/mode_mass", "$origin/inlier"],
                axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)),
            ),
            rrb.TextLogView(name="quality log", origin=f"{root}/quality"),
            name="quality",
        )
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="camera + confidence", origin=f"{root}/camera"),
                    rrb.Spatial2DView(name="overhead features (north up)", origin=f"{root}/overhead"),
                ),
                rrb.Vertical(
                    rrb.Spatial2DView(name="satellite tile + similarity", origin=f"{root}/satellite", visual_bounds=tile_bounds),
                    rrb.Tabs(
                        rrb.Spatial2DView(name="map (local m: x east, y south)", origin=f"{root}/map2d", visual_bounds=bounds),
                        rrb.Spatial3DView(name="trajectories 3-D (local m)", origin=f"{root}/world"),
                        rrb.MapView(name="map (online tiles)", origin=f"{root}/map", zoom=map_zoom),
                        active_tab=0,
                    ),
                ),
                rrb.Tabs(errors, quality, active_tab=0 if has_errors else 1),
            ),
            time_panel(timeline="frame", play_state="paused", state="collapsed"),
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
        n = len(estimates["fused"])
        rows = dict(estimates)
        if ground_truth is not None:
            rows = {"ground_truth": ground_truth, **rows}
        rows.setdefault("gps_prior", log.prior_poses()[:n])
        lf = log.local_frame
        extent = drive_extent(rows)
        map_bounds = map_zoom = None
        if extent is not None:
            lo, hi = extent
            map_bounds = ((float(lo[0]), float(hi[0])), (float(-hi[1]), float(-lo[1])))
            map_zoom = map_zoom_level(float((hi - lo).max()), lf.origin_lat_deg)
        s.send_blueprint(
            self.blueprint(
                root, map_bounds=map_bounds, map_zoom=map_zoom, has_errors=ground_truth is not None, tile_px=geometry.satellite_px
            )
        )
        self._log_static(root, lf, satellite, geometry, rows, estimates, ground_truth is not None, extent)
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
                    colour = ROW_COLOURS.get(name, _DEFAULT_COLOUR)
                    s.log(f"{root}/world/pose/{name}", rr.Points3D([[poses[i, 0], poses[i, 1], 0.0]], colors=[colour], radii=0.6))
                    s.log(
                        f"{root}/map2d/pose/{name}",
                        rr.Points2D(
                            map_view_xy([poses[i, 0]], [poses[i, 1]]),
                            colors=[colour],
                            radii=rr.Radius.ui_points(5.0),
                            labels=[name],
                            show_labels=False,
                            draw_order=DRAW_ORDER["map2d/pose"],
                        ),
                    )
            fx, fy = estimates["fused"][i, :2]
            if np.all(np.isfinite(fused_covariances[i, :2, :2])) and np.isfinite(fx) and np.isfinite(fy):
                half, quat = ellipse_of(fused_covariances[i, :2, :2])
                s.log(
                    f"{root}/world/covariance/fused",
                    rr.Ellipsoids3D(
                        centers=[[fx, fy, 0.0]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)], colors=[ROW_COLOURS["fused"]]
                    ),
                )
                self._log_map_ellipse(root, "fused", (fx, fy), fused_covariances[i, :2, :2], ROW_COLOURS["fused"])
                lat, lon = lf.to_latlon(np.array([fx]), np.array([fy]))
                s.log(
                    f"{root}/map/fused",
                    rr.GeoPoints(lat_lon=[[float(lat[0]), float(lon[0])]], colors=[ROW_COLOURS["fused"]], radii=rr.Radius.ui_points(6.0)),
                )
            for name, e in errors.items():
                if np.isfinite(e["lateral_m"][i]):
                    for figure, _ in ERROR_FIGURES:
                        s.log(f"{root}/errors/{figure}/{name}", rr.Scalars([float(e[figure][i])]))
            if i in meas:
                self._log_measurement(root, meas[i], i)
            reg = registration(i)
            if reg is not None:
                self._log_registration(root, log, satellite, geometry, reg, rows, i)
            if progress is not None:
                progress("rerun", i + 1, n)
        s.flush()
        if self.path is not None:
            s.disconnect()
            self._partial.replace(self.path)
        return self.path

    def _log_static(
        self,
        root: str,
        lf,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        rows: dict[str, np.ndarray],
        estimates: dict[str, np.ndarray],
        has_errors: bool,
        extent: tuple[np.ndarray, np.ndarray] | None,
    ) -> None:
        """What does not change over the drive: trajectories, legends, the map under the 2-D map view, series styles."""
        rr, s = self.rr, self.stream
        for name, poses in rows.items():
            ok = np.all(np.isfinite(poses), axis=1)
            xyz = np.column_stack([poses[ok, :2], np.zeros(ok.sum())])
            colour = ROW_COLOURS.get(name, _DEFAULT_COLOUR)
            xy = map_view_xy(poses[ok, 0], poses[ok, 1])
            if name == "per_frame":
                s.log(f"{root}/world/trajectory/{name}", rr.Points3D(xyz, colors=[colour], radii=0.3), static=True)
                s.log(
                    f"{root}/map2d/trajectory/{name}",
                    rr.Points2D(xy, colors=[colour], radii=rr.Radius.ui_points(2.5), draw_order=DRAW_ORDER["map2d/trajectory"]),
                    static=True,
                )
            else:
                s.log(f"{root}/world/trajectory/{name}", rr.LineStrips3D([xyz], colors=[colour], radii=0.15), static=True)
                s.log(
                    f"{root}/map2d/trajectory/{name}",
                    rr.LineStrips2D(
                        [xy],
                        colors=[colour],
                        radii=rr.Radius.ui_points(1.5),
                        labels=[name],
                        show_labels=False,
                        draw_order=DRAW_ORDER["map2d/trajectory"],
                    ),
                    static=True,
                )
                lat, lon = lf.to_latlon(poses[ok, 0], poses[ok, 1])
                s.log(
                    f"{root}/map/trajectory/{name}",
                    rr.GeoLineStrings(lat_lon=[np.column_stack([lat, lon])], colors=[colour], radii=rr.Radius.ui_points(2.0)),
                    static=True,
                )
        names = list(rows)
        colours = [ROW_COLOURS.get(name, _DEFAULT_COLOUR) for name in names]
        # Legends: one labelled marker per row, beside the tile and in the map's top-left corner (labels on the
        # markers themselves would pile up where the rows agree).
        px = float(geometry.satellite_px)
        legend = np.array([[px * LEGEND_X_SHARE, px / 16.0 * (k + 1)] for k in range(len(names))])
        s.log(
            f"{root}/satellite/legend",
            rr.Points2D(legend, colors=colours, radii=4.0, labels=names, show_labels=True, draw_order=DRAW_ORDER["satellite/legend"]),
            static=True,
        )
        if extent is not None:
            lo, hi = extent
            span = float((hi - lo).max())
            legend = np.array([[lo[0] + span / 8.0, -hi[1] + span / 12.0 * (k + 1)] for k in range(len(names))])
            s.log(
                f"{root}/map2d/legend",
                rr.Points2D(
                    legend,
                    colors=colours,
                    radii=rr.Radius.ui_points(5.0),
                    labels=names,
                    show_labels=True,
                    draw_order=DRAW_ORDER["map2d/legend"],
                ),
                static=True,
            )
            self._log_map_image(root, satellite, lo, hi)
        for figure, _ in ERROR_FIGURES if has_errors else ():
            for name in estimates:
                colour = ROW_COLOURS.get(name, _DEFAULT_COLOUR)
                style = (
                    rr.SeriesPoints(colors=[colour], names=[name], markers=["circle"], marker_sizes=[3.0])
                    if name == "per_frame"  # the registrations alone: points on their frames, not a line through the gaps
                    else rr.SeriesLines(colors=[colour], names=[name], widths=[1.5])
                )
                s.log(f"{root}/errors/{figure}/{name}", style, static=True)
        for name, colour in QUALITY_COLOURS.items():
            s.log(
                f"{root}/quality/{name}",
                rr.SeriesPoints(colors=[colour], names=[name.replace("_", " ")], markers=["circle"], marker_sizes=[3.0]),
                static=True,
            )

    def _log_map_image(self, root: str, satellite: SatelliteMap, lo: np.ndarray, hi: np.ndarray) -> None:
        """A north-up cut of the satellite map over the drive's extent, placed in the 2-D map view's metres."""
        rr, s = self.rr, self.stream
        extent = hi - lo
        mpp = max(float(extent.max()) / MAP_MAX_PX, 0.25)
        w, h = (max(int(np.ceil(e / mpp)), 1) for e in extent)
        centre = (lo + hi) / 2
        try:
            tile = satellite.cut_tile((float(centre[0]), float(centre[1])), (h, w), mpp, allow_outside=True)
        except DataError:
            return  # the trajectories still show, on an empty background
        # Image pixel u (corner convention) is east = centre_e + (u - w / 2) * mpp; row v is north = centre_n - (v - h / 2) * mpp.
        s.log(
            f"{root}/map2d/satellite",
            rr.Transform3D(translation=[centre[0] - w * mpp / 2, -centre[1] - h * mpp / 2, 0.0], scale=mpp),
            rr.Image(tile.image, draw_order=DRAW_ORDER["map2d/satellite"]),
            static=True,
        )

    def _log_map_ellipse(self, root: str, entity: str, centre_xy, cov_xy: np.ndarray, colour) -> None:
        rr = self.rr
        ring = ellipse_polyline(centre_xy, cov_xy)
        self.stream.log(
            f"{root}/map2d/covariance/{entity}",
            rr.LineStrips2D(
                [map_view_xy(ring[:, 0], ring[:, 1])],
                colors=[colour],
                radii=rr.Radius.ui_points(1.0),
                draw_order=DRAW_ORDER["map2d/covariance"],
            ),
        )

    def _log_measurement(self, root: str, m: PoseMeasurement, i: int) -> None:
        rr, s = self.rr, self.stream
        # The calibrated covariance (long along the road: the chance of another stretch of it) and the core one
        # (a right registration's scatter, what the robust factor takes).
        colour = ROW_COLOURS["per_frame"] if m.inlier else (120, 120, 120)
        for entity, cov in (("measurement", m.cov), ("measurement_core", m.core_cov)):
            if cov is None or not np.all(np.isfinite(cov[:2, :2])):
                continue
            half, quat = ellipse_of(cov[:2, :2])
            s.log(
                f"{root}/world/covariance/{entity}",
                rr.Ellipsoids3D(centers=[[m.x_m, m.y_m, 0.0]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=quat)], colors=[colour]),
            )
            self._log_map_ellipse(root, entity, (m.x_m, m.y_m), cov[:2, :2], colour)
        for name, value in (("peak_ratio", m.peak_ratio), ("entropy", m.entropy), ("mode_mass", m.mode_mass), ("inlier", float(m.inlier))):
            if np.isfinite(value):
                s.log(f"{root}/quality/{name}", rr.Scalars([float(value)]))
        s.log(
            f"{root}/quality/log",
            rr.TextLog(
                f"frame {i}: peak ratio {m.peak_ratio:.3g}, entropy {m.entropy:.3f}, "
                f"mode mass {m.mode_mass:.3f}, {'inlier' if m.inlier else 'rejected'}",
                level="INFO" if m.inlier else "WARN",
            ),
        )

    def _log_registration(
        self,
        root: str,
        log: DriveLog,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        reg: Registration,
        rows: dict[str, np.ndarray],
        i: int,
    ) -> None:
        rr, s = self.rr, self.stream
        frame = log[i]
        s.log(f"{root}/camera/image", rr.Image(frame.image, draw_order=DRAW_ORDER["camera/image"]))
        if reg.views is not None:
            conf = cv2.resize(reg.views.confidence, frame.image_size_wh, interpolation=cv2.INTER_LINEAR)
            s.log(
                f"{root}/camera/confidence",
                rr.Image(heat(conf, 0.0, 1.0), opacity=CONFIDENCE_OPACITY, draw_order=DRAW_ORDER["camera/confidence"]),
            )
            overhead = np.where(reg.views.overhead_mask, reg.views.overhead, np.nan)
            s.log(f"{root}/overhead/features", rr.Image(heat(np.nan_to_num(overhead, nan=0.0)), draw_order=DRAW_ORDER["overhead/features"]))
        tile = satellite.cut_tile(reg.tile_centre_en, geometry.satellite_px, geometry.satellite_mpp, allow_outside=True)
        s.log(f"{root}/satellite/tile", rr.Image(tile.image, draw_order=DRAW_ORDER["satellite/tile"]))
        s.log(
            f"{root}/satellite/similarity",
            rr.Image(similarity_overlay(reg, geometry.satellite_px, geometry.satellite_mpp), draw_order=DRAW_ORDER["satellite/similarity"]),
        )
        names, points, colours = [], [], []
        for name, poses in rows.items():
            if np.all(np.isfinite(poses[i])):
                col, row = tile.grid.en_to_pixel(np.array([poses[i, 0]]), np.array([poses[i, 1]]))
                names.append(name)
                points.append([float(col[0]), float(row[0])])
                colours.append(ROW_COLOURS.get(name, _DEFAULT_COLOUR))
        s.log(
            f"{root}/satellite/positions",
            rr.Points2D(points, colors=colours, radii=6.0, labels=names, show_labels=False, draw_order=DRAW_ORDER["satellite/positions"]),
        )


def entity_paths(rrd: Path) -> list[str]:
    """The entity paths a saved recording holds (for tests and checks)."""
    import rerun.chunk as rc

    summary = rc.RrdReader(str(rrd)).store().summary()
    return [line.split(" ", 1)[0] for line in summary.splitlines() if line.startswith("/")]


def read_blueprint(rrd: Path) -> dict:
    """The blueprint a saved recording carries, as plain values (for tests and checks):
    ``{"views": [{"id", "class", "name", "origin", "contents", <property archetype>: {field: value}}], "containers":
    [{"id", "kind", "name", "contents"}], "time_panel": {field: value}}``; the latest value of each field.
    Raises ValueError where the file holds no blueprint."""
    import rerun.chunk as rc

    reader = rc.RrdReader(str(rrd))
    stores = reader.blueprints()
    if not stores:
        raise ValueError(f"{rrd}: the recording holds no blueprint")
    fields: dict[str, dict[str, object]] = {}
    for chunk in reader.store(store=stores[-1]).stream().to_chunks():
        batch = chunk.to_record_batch()
        entity = str(chunk.entity_path).strip("/")
        for column in batch.schema.names:
            if ":" not in column:
                continue
            values = [v for v in batch.column(column).to_pylist() if v is not None]
            if values:
                value = values[-1]
                fields.setdefault(entity, {})[column.split(":", 1)[1]] = value[0] if len(value) == 1 else value
    views, containers = [], []
    for entity, values in fields.items():
        parts = entity.split("/")
        if parts[0] == "view" and len(parts) == 2:
            view = {
                "id": parts[1],
                "class": values.get("class_identifier"),
                "name": values.get("display_name"),
                "origin": str(values.get("space_origin", "")).strip("/"),
            }
            for sub, sub_values in fields.items():
                if sub.startswith(f"{entity}/") and sub.count("/") == 2:
                    view[sub.rsplit("/", 1)[1]] = sub_values
            contents = view.get("ViewContents", {}).get("query", [])
            view["contents"] = [contents] if isinstance(contents, str) else list(contents)
            views.append(view)
        elif parts[0] == "container" and len(parts) == 2:
            contents = values.get("contents", [])
            containers.append(
                {
                    "id": parts[1],
                    "kind": values.get("container_kind"),
                    "name": values.get("display_name"),
                    "contents": [contents] if isinstance(contents, str) else list(contents),
                }
            )
    return {"views": views, "containers": containers, "time_panel": fields.get("time_panel", {})}
