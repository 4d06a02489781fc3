"""PNG plots of a refinement, drawn with matplotlib on its Agg canvas (no pyplot, so no state between calls): the
trajectories over the satellite map, cumulative error curves (share of frames within an error) of lateral,
longitudinal and yaw error for each row, the fused NEES over the drive, the position covariances' consistency,
and one registration's similarity map.

Each ``*_figure`` function builds a :class:`~matplotlib.figure.Figure` that tests can read; each ``write_*`` renders
one to a PNG atomically. matplotlib is imported on the first plot only (``fusion.viz.rerun`` and the CLI
import this module for :data:`ROW_COLOURS`, and matplotlib takes about a second to import).
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from localizer.metrics import heading_frame_errors
from sequences.files import atomic_write_bytes
from sequences.satellite_map import SatelliteMap

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: RGB colour of each trajectory or comparison row (names as in metrics.json), shared with the rerun recording.
ROW_COLOURS = {
    "ground_truth": (40, 200, 40),
    "gps_prior": (255, 165, 0),
    "per_frame": (0, 120, 255),
    "fused": (230, 40, 40),
    "odometry": (180, 180, 180),
    "gps_odometry": (200, 60, 200),  # not the prior's orange: the two rows share a legend
}

PLOT_DPI = 100  # pixels per inch of every PNG (figure sizes below are in inches)
PNG_COMPRESS_LEVEL = 3  # zlib level of the PNGs (6, PIL's default, is ~0.1 s slower on a map for 5 % smaller files)
MARGINS_IN = (0.85, 0.3, 0.6, 0.45)  # left, right, bottom, top inches around the axes: tick and axis labels, title
MAX_PLOT_PX = 1000  # the map under the trajectories is cut at most this many pixels wide or high
MIN_MAP_METRES_PER_PIXEL = 0.25  # and no finer than this (m/px)
TRAJECTORY_LONG_SIDE_IN = 8.0  # the longer side of the trajectory plot's axes (inches)
TRAJECTORY_MIN_RATIO = 0.4  # its shorter side at least this share of the longer (the map shown is widened to fit)
MAP_DARKENING = 0.6  # the map's brightness under the trajectories (1: as is), so the lines stand out
NEES_FLOOR = 1e-4  # NEES values below this are drawn at it (the y axis is logarithmic)
SERIES_SIZE_IN = (12.0, 4.2)  # (width, height) inches of the per-frame NEES and consistency plots
SERIES_LEGEND_IN = 1.9  # room on their right for the legend (inches)
SIMILARITY_SIDE_IN = 5.0  # the longer side of the similarity map's axes (inches)
CHI2_3DOF_95 = 7.815  # chi-square with 3 degrees of freedom at 95 %: the per-frame bound of an honest (x, y, yaw) NEES


def _rgb(name: str, default: tuple[int, int, int]) -> tuple[float, float, float]:
    """The row's colour from :data:`ROW_COLOURS` as matplotlib's 0..1 RGB."""
    r, g, b = ROW_COLOURS.get(name, default)
    return r / 255, g / 255, b / 255


def _label(name: str) -> str:
    """A row's name as a legend shows it (``per_frame`` -> ``per frame``)."""
    return name.replace("_", " ")


def new_figure(width_in: float, height_in: float, margins_in: tuple[float, float, float, float] = MARGINS_IN) -> Figure:
    """An empty figure (size in inches, :data:`PLOT_DPI`) on its own Agg canvas, its subplots placed with fixed
    margins (inches; a fixed layout is some 100 ms faster per plot than matplotlib's constrained one)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=PLOT_DPI)
    FigureCanvasAgg(fig)
    left, right, bottom, top = margins_in
    fig.subplots_adjust(left=left / width_in, right=1 - right / width_in, bottom=bottom / height_in, top=1 - top / height_in)
    return fig


def figure_png(fig: Figure) -> bytes:
    """The figure as PNG bytes, ``fig.dpi`` pixels per inch, the whole canvas (no tight crop: pixels stay where
    ``ax.transData`` puts them after this call)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=fig.dpi, metadata={"Software": None}, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return buffer.getvalue()


def write_figure(path, fig: Figure) -> Path:
    """Render ``fig`` to ``path`` (PNG, atomically). No pyplot registry holds the figure, so it is freed with its
    last reference (``fig.clear()`` would cost ~0.2 s rebuilding the axes' ticks)."""
    return atomic_write_bytes(path, figure_png(fig))


# Trajectories over the map ------------------------------------------------------------------------------


def scale_bar_length_m(extent_m: float) -> float:
    """The scale bar for a plot ``extent_m`` metres wide: the largest 1, 2 or 5 times a power of ten that is at most
    a quarter of the extent (100 m -> 20 m, 250 m -> 50 m, 40 m -> 10 m)."""
    if not extent_m > 0:
        raise ValueError(f"scale_bar_length_m: the extent must be positive metres, got {extent_m}")
    quarter = extent_m / 4
    decade = 10.0 ** math.floor(math.log10(quarter))
    return max(step * decade for step in (1, 2, 5) if step * decade <= quarter * (1 + 1e-12))


def _finite_xy(t: np.ndarray) -> np.ndarray:
    """(M, 2) east/north of the rows of an (N, 3) trajectory whose position is finite."""
    return t[np.all(np.isfinite(t[:, :2]), axis=1), :2]


def _plot_bounds(trajectories: dict[str, np.ndarray | None], margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) east/north metres of the box holding every finite position, ``margin_m`` to spare."""
    finite = [_finite_xy(t) for t in trajectories.values() if t is not None]
    finite = [f for f in finite if len(f)]
    if not finite:
        raise ValueError("write_trajectory_plot: no trajectory has a finite position")
    xy = np.vstack(finite)
    return xy.min(0) - margin_m, xy.max(0) + margin_m


def _widen_to_ratio(lo: np.ndarray, hi: np.ndarray, min_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The box [lo, hi] (east/north metres) grown about its centre along its shorter side until that side is at
    least ``min_ratio`` times the longer (a straight road still gets a map around it, not a strip)."""
    centre, extent = (lo + hi) / 2, hi - lo
    extent = np.maximum(extent, min_ratio * extent.max())
    return centre - extent / 2, centre + extent / 2


def _figure_size_in(extent_m: np.ndarray, long_side_in: float) -> tuple[float, float]:
    """(width, height) inches of a figure whose axes (inside :data:`MARGINS_IN`) have the east/north aspect of
    ``extent_m``, the longer side ``long_side_in``."""
    scale = long_side_in / float(extent_m.max())
    left, right, bottom, top = MARGINS_IN
    return extent_m[0] * scale + left + right, extent_m[1] * scale + bottom + top


def _draw_map(ax: Axes, satellite: SatelliteMap, lo: np.ndarray, hi: np.ndarray) -> None:
    """The north-up map cut over [lo, hi] (east/north metres), darkened, placed in metres."""
    extent = hi - lo
    mpp = max(float(extent.max()) / MAX_PLOT_PX, MIN_MAP_METRES_PER_PIXEL)
    w, h = (int(np.ceil(e / mpp)) for e in extent)
    tile = satellite.cut_tile(tuple((lo + hi) / 2), (h, w), mpp, allow_outside=True)
    (ce, cn), m = tile.grid.centre_en, tile.grid.metres_per_pixel
    edges = (ce - w * m / 2, ce + w * m / 2, cn - h * m / 2, cn + h * m / 2)  # left, right, bottom, top (pixel edges)
    image = (MAP_DARKENING * np.asarray(tile.image, np.float32)).astype(np.uint8)
    ax.imshow(image, extent=edges, origin="upper", interpolation="bilinear")


def _add_scale_bar(ax: Axes, extent_m: float) -> None:
    """A white scale bar of :func:`scale_bar_length_m` in the lower right."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    length = scale_bar_length_m(extent_m)
    bar = AnchoredSizeBar(
        ax.transData, length, f"{length:g} m", "lower right", pad=0.6, color="white", frameon=False, size_vertical=extent_m / 250
    )
    ax.add_artist(bar)


def trajectory_figure(satellite: SatelliteMap, trajectories: dict[str, np.ndarray | None], margin_m: float = 25.0) -> Figure:
    """Trajectories ((N, 3) local poses, east/north metres; rows with a NaN position skipped; None skipped) over a
    north-up cut of the map, ``margin_m`` around them; ``per_frame`` as dots, the others as lines."""
    lo, hi = _widen_to_ratio(*_plot_bounds(trajectories, margin_m), TRAJECTORY_MIN_RATIO)
    extent = hi - lo
    fig = new_figure(*_figure_size_in(extent, TRAJECTORY_LONG_SIDE_IN))
    ax = fig.add_subplot()
    _draw_map(ax, satellite, lo, hi)
    for name, t in trajectories.items():
        if t is None:
            continue
        xy = _finite_xy(t)
        style = {"linestyle": "none", "marker": "o", "markersize": 2.5} if name == "per_frame" else {"linewidth": 1.8}
        ax.plot(xy[:, 0], xy[:, 1], color=_rgb(name, (255, 255, 255)), label=_label(name), **style)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"trajectories over {satellite.name} (north up)")
    _add_scale_bar(ax, float(extent[0]))
    ax.legend(loc="upper left", framealpha=0.7)
    return fig


def write_trajectory_plot(path, satellite: SatelliteMap, trajectories: dict[str, np.ndarray | None], margin_m: float = 25.0) -> Path:
    """:func:`trajectory_figure` as a PNG at ``path``."""
    return write_figure(path, trajectory_figure(satellite, trajectories, margin_m))


# Error curves ---------------------------------------------------------------------------------------------


def cumulative_share(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Share of ``errors`` (absolute values) at or below each threshold."""
    e = np.sort(np.abs(np.asarray(errors, float)))
    return np.searchsorted(e, thresholds, side="right") / max(len(e), 1)


#: The error curves' panels: (key of :func:`heading_frame_errors`, x axis label with its unit).
ERROR_PANELS = (("lateral_m", "lateral error (m)"), ("longitudinal_m", "longitudinal error (m)"), ("yaw_deg", "yaw error (deg)"))


def error_curves_figure(estimates: dict[str, np.ndarray], ground_truth: np.ndarray, max_error: float = 10.0) -> Figure:
    """Three panels (lateral m, longitudinal m, yaw deg; errors of :func:`heading_frame_errors`): the share of
    frames within each error up to ``max_error``, one curve per row of ``estimates`` ((N, 3), NaN rows skipped)."""
    thresholds = np.linspace(0, max_error, 201)
    errors = {}
    for name, est in estimates.items():
        ok = np.all(np.isfinite(est), axis=1)
        if ok.any():
            errors[name] = heading_frame_errors(est[ok], ground_truth[ok])
    fig = new_figure(13.0, 4.2, margins_in=(0.75, 0.2, 0.6, 0.5))
    axes = fig.subplots(1, 3, sharey=True, gridspec_kw={"wspace": 0.06})
    for ax, (key, xlabel) in zip(axes, ERROR_PANELS):
        for name, e in errors.items():
            ax.plot(thresholds, cumulative_share(e[key], thresholds), color=_rgb(name, (0, 0, 0)), linewidth=1.8, label=_label(name))
        ax.set_xlim(0, max_error)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(xlabel)
        ax.grid(True, color="0.88")
    axes[0].set_ylabel("share of frames within the error")
    if errors:
        axes[0].legend(loc="lower right")
    fig.suptitle("share of frames within an error (absolute value)")
    return fig


def write_error_curves(path, estimates: dict[str, np.ndarray], ground_truth: np.ndarray, max_error: float = 10.0) -> Path:
    """:func:`error_curves_figure` as a PNG at ``path``."""
    return write_figure(path, error_curves_figure(estimates, ground_truth, max_error))


# NEES and consistency ---------------------------------------------------------------------------------------


def _finite_rows(poses: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> np.ndarray:
    """(N,) bool: frames whose pose, covariance and truth are all finite."""
    ok = np.all(np.isfinite(poses), axis=1) & np.all(np.isfinite(ground_truth), axis=1)
    return ok & np.all(np.isfinite(np.asarray(covariances).reshape(len(poses), -1)), axis=1)


def _time_axis(times_s: np.ndarray | None, n: int) -> tuple[np.ndarray, str]:
    """(N,) x values and their label: seconds since the first frame, or the frame index when ``times_s`` is None."""
    if times_s is None:
        return np.arange(n, dtype=np.float64), "frame"
    t = np.asarray(times_s, dtype=np.float64)[:n]
    return t - t[0], "time since the first frame (s)"


def _log_y(ax: Axes) -> None:
    """A logarithmic y axis labelled in plain numbers (0.1, 1, 10) at whole decades, unlabelled ticks at 2 and 5
    times them (mathtext labels and matplotlib's 8 minor ticks a decade cost ~100 ms each a plot)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _series_axes() -> tuple[Figure, Axes]:
    """A wide figure for a per-frame series on a log y axis, its legend on the right outside the axes."""
    left, _, bottom, top = MARGINS_IN
    fig = new_figure(*SERIES_SIZE_IN, margins_in=(left, SERIES_LEGEND_IN, bottom, top))
    ax = fig.add_subplot()
    _log_y(ax)
    ax.grid(True, which="major", color="0.88")
    return fig, ax


def decade_limits(values: np.ndarray) -> tuple[float, float]:
    """(low, high) powers of ten around the positive ``values`` (floored at :data:`NEES_FLOOR`): a log axis between
    them has a labelled tick at each end, however narrow the data."""
    v = np.maximum(np.asarray(values, dtype=np.float64), NEES_FLOOR)
    low, high = math.floor(math.log10(v.min())), math.ceil(math.log10(v.max()))
    return 10.0**low, 10.0 ** max(high, low + 1)


def _finish_series(ax: Axes, x: np.ndarray, ys: list[np.ndarray], xlabel: str, ylabel: str, title: str) -> None:
    """Whole decades around ``ys`` (the series and their bounds), labels, the title, the x range of the data and the
    legend outside on the right."""
    ax.set_ylim(*decade_limits(np.concatenate([np.atleast_1d(y) for y in ys])))
    if len(x) > 1:
        ax.set_xlim(x[0], x[-1])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def nees_figure(times_s: np.ndarray | None, poses: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> Figure:
    """The fused NEES per frame (log scale): of (x, y, yaw) under the (N, 3, 3) covariance, and of the position
    under its (2, 2) block, each with its chi-square 95 % bound and its mean in the legend. ``times_s`` (N,) seconds,
    or None for frame indices; frames with a NaN pose, covariance or truth are skipped."""
    from fusion.metrics import CHI2_2DOF_95, nees, position_mahalanobis2

    ok = _finite_rows(poses, covariances, ground_truth)
    x, xlabel = _time_axis(times_s, len(poses))
    nees3 = nees(poses[ok], covariances[ok], ground_truth[ok])
    nees2 = position_mahalanobis2(poses[ok], covariances[ok], ground_truth[ok])
    fig, ax = _series_axes()
    rows = (("(x, y, yaw)", nees3, CHI2_3DOF_95, _rgb("fused", (0, 0, 0))), ("position", nees2, CHI2_2DOF_95, _rgb("per_frame", (0, 0, 0))))
    for what, values, bound, colour in rows:
        ax.plot(x[ok], np.maximum(values, NEES_FLOOR), color=colour, linewidth=1.0, label=f"NEES of {what}\nmean {np.mean(values):.2f}")
        ax.axhline(bound, color=colour, linestyle="--", linewidth=1.0, label=f"chi-square 95 %\nof {what}: {bound:.2f}")
    inside3, inside2 = 100 * np.mean(nees3 <= CHI2_3DOF_95), 100 * np.mean(nees2 <= CHI2_2DOF_95)
    title = (
        f"fused NEES per frame: mean {np.mean(nees3):.2f} of (x, y, yaw) (3 if honest), {np.mean(nees2):.2f} of the position "
        f"(2 if honest); {inside3:.1f} % and {inside2:.1f} % of frames under their 95 % bound"
    )
    _finish_series(ax, x[ok], [nees3, nees2, CHI2_3DOF_95, CHI2_2DOF_95], xlabel, "NEES (squared error / its covariance)", title)
    return fig


def write_nees_plot(path, times_s: np.ndarray | None, poses: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray) -> Path:
    """:func:`nees_figure` as a PNG at ``path``."""
    return write_figure(path, nees_figure(times_s, poses, covariances, ground_truth))


def consistency_figure(
    estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray, frames_s: np.ndarray | None = None
) -> Figure:
    """The fused covariances' honesty over the drive: per frame, the squared Mahalanobis distance of the position
    error under its covariance (log scale), with the 95 % line (5.99): honest covariances keep 95 % of the frames
    under it. The title gives the mean NEES of (x, y, yaw) and that share. ``frames_s`` (N,) seconds, or None for
    frame indices; frames with a NaN pose, covariance or truth are skipped."""
    from fusion.metrics import CHI2_2DOF_95, ellipse95_coverage, nees, position_mahalanobis2

    ok = _finite_rows(estimate, covariances, ground_truth)
    est, cov, gt = estimate[ok], covariances[ok], ground_truth[ok]
    m2 = position_mahalanobis2(est, cov, gt)
    x, xlabel = _time_axis(frames_s, len(estimate))
    fig, ax = _series_axes()
    ax.plot(
        x[ok], np.maximum(m2, NEES_FLOOR), color=_rgb("fused", (0, 0, 0)), linewidth=1.0, label="fused position error\n/ its covariance"
    )
    ax.axhline(CHI2_2DOF_95, color=(0.0, 0.0, 0.8), linewidth=1.0, label=f"95 % ellipse ({CHI2_2DOF_95:.2f})")
    title = (
        f"fused position error / its covariance per frame: mean NEES {np.mean(nees(est, cov, gt)):.2f} (3 if honest), "
        f"{100 * ellipse95_coverage(est, cov, gt):.1f} % inside the 95 % ellipse"
    )
    _finish_series(ax, x[ok], [m2, CHI2_2DOF_95], xlabel, "squared Mahalanobis distance", title)
    return fig


def write_consistency_plot(
    path, estimate: np.ndarray, covariances: np.ndarray, ground_truth: np.ndarray, frames_s: np.ndarray | None = None
) -> Path:
    """:func:`consistency_figure` as a PNG at ``path``."""
    return write_figure(path, consistency_figure(estimate, covariances, ground_truth, frames_s))


# Similarity map ------------------------------------------------------------------------------------------------


def cell_offset_m(row: float, col: float, metres_per_cell: float, crop_rc: tuple[int, int]) -> tuple[float, float]:
    """Similarity cell (row, col) -> (east_m, north_m) of the body from the tile centre (``CorrelationGrid``'s rule)."""
    crop_r, crop_c = crop_rc
    return (col - crop_c) * metres_per_cell, -(row - crop_r) * metres_per_cell


def similarity_edges_m(shape_hw: tuple[int, int], metres_per_cell: float, crop_rc: tuple[int, int]) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) metres from the tile centre of the outer cell edges of an (h, w) similarity map."""
    h, w = shape_hw
    left, top = cell_offset_m(-0.5, -0.5, metres_per_cell, crop_rc)
    right, bottom = cell_offset_m(h - 0.5, w - 0.5, metres_per_cell, crop_rc)
    return left, right, bottom, top


def _similarity_axes(shape_hw: tuple[int, int]) -> tuple[Figure, Axes, Axes]:
    """(figure, map axes, colour bar axes): the map's axes keep the (h, w) cells square, the bar beside them."""
    h, w = shape_hw
    width_in, height_in = SIMILARITY_SIDE_IN * min(1.0, w / h), SIMILARITY_SIDE_IN * min(1.0, h / w)
    left, right, bottom, top = MARGINS_IN
    right += 1.1  # room for the colour bar and its label
    fig_w, fig_h = width_in + left + right, height_in + bottom + top
    fig = new_figure(fig_w, fig_h, (left, right, bottom, top))
    bar = fig.add_axes(((left + width_in + 0.15) / fig_w, bottom / fig_h, 0.2 / fig_w, height_in / fig_h))
    return fig, fig.add_subplot(), bar


def _mark(ax: Axes, offset_m: tuple[float, float], what: str, **style) -> None:
    """One marker at ``offset_m`` (east, north metres), labelled with its position."""
    e, n = (float(v) for v in offset_m)
    ax.plot([e], [n], linestyle="none", markersize=11, label=f"{what} ({e:.2f}, {n:.2f}) m", **style)


def similarity_figure(
    similarity: np.ndarray,
    metres_per_cell: float,
    crop_rc: tuple[int, int],
    truth_offset_m: tuple[float, float] | None = None,
    peak_offset_m: tuple[float, float] | None = None,
) -> Figure:
    """An (h, w) similarity map in metres from the tile centre (east right, north up; cell (r, c) is the body at
    ((c - crop_c) * m, -(r - crop_r) * m)), with a colour bar. Marks the peak (``peak_offset_m`` east/north metres,
    or the map's largest cell when None) and the true position ``truth_offset_m`` when given."""
    from matplotlib.patheffects import withStroke

    similarity = np.asarray(similarity, dtype=np.float32)
    if peak_offset_m is None:
        peak_offset_m = cell_offset_m(*np.unravel_index(np.nanargmax(similarity), similarity.shape), metres_per_cell, crop_rc)
    fig, ax, bar = _similarity_axes(similarity.shape)
    edges = similarity_edges_m(similarity.shape, metres_per_cell, crop_rc)
    image = ax.imshow(similarity, extent=edges, origin="upper", cmap="viridis", interpolation="nearest")
    fig.colorbar(image, cax=bar, label="similarity (NCC)")
    _mark(ax, peak_offset_m, "peak", marker="X", color="white", markeredgecolor="black")
    if truth_offset_m is not None:
        rim = [withStroke(linewidth=4.5, foreground="black")]  # a dark rim: green alone is lost on viridis
        _mark(
            ax,
            truth_offset_m,
            "truth",
            marker="o",
            markerfacecolor="none",
            markeredgewidth=2.2,
            color=_rgb("ground_truth", (0, 0, 0)),
            path_effects=rim,
        )
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("east of the tile centre (m)")
    ax.set_ylabel("north of the tile centre (m)")
    ax.set_title(f"similarity map, {metres_per_cell:g} m per cell")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    return fig


def write_similarity_plot(
    path,
    similarity: np.ndarray,
    metres_per_cell: float,
    crop_rc: tuple[int, int],
    truth_offset_m: tuple[float, float] | None = None,
    peak_offset_m: tuple[float, float] | None = None,
) -> Path:
    """:func:`similarity_figure` as a PNG at ``path``."""
    return write_figure(path, similarity_figure(similarity, metres_per_cell, crop_rc, truth_offset_m, peak_offset_m))
