"""The refinement's PNG plots (matplotlib): where things land in metres and in pixels, and the figures they print."""

from __future__ import annotations

import gc
import re
import sys
import weakref

import cv2
import numpy as np
import pytest

from fusion.viz import plots
from sequences.satellite_map import SatelliteMap, SatelliteTile, TileGrid

pytestmark = pytest.mark.slow  # each renders PNGs with matplotlib (about 9 s in all): the full suite runs them

# The fake map's colour in each quadrant around the local origin (RGB), and as drawn (darkened) under the trajectories.
QUADRANT_RGB = {"nw": (250, 250, 0), "ne": (0, 250, 250), "sw": (250, 0, 250), "se": (100, 100, 100)}


class QuadrantMap(SatelliteMap):
    """A map painted by quadrant around the local origin (east/north signs), so the plot's orientation shows."""

    name = "quadrants"
    local_frame = None

    def cut_tile(self, centre_en, size_px, metres_per_pixel, allow_outside=False) -> SatelliteTile:
        size = (size_px, size_px) if np.isscalar(size_px) else tuple(size_px)
        grid = TileGrid((float(centre_en[0]), float(centre_en[1])), (int(size[0]), int(size[1])), float(metres_per_pixel))
        rows, cols = np.mgrid[0 : grid.size_hw[0], 0 : grid.size_hw[1]]
        east, north = grid.pixel_to_en(cols, rows)
        image = np.empty(grid.size_hw + (3,), np.uint8)
        for key, (e_sign, n_sign) in {"nw": (-1, 1), "ne": (1, 1), "sw": (-1, -1), "se": (1, -1)}.items():
            image[(np.sign(east) == e_sign) & (np.sign(north) == n_sign)] = QUADRANT_RGB[key]
        return SatelliteTile(image, grid)

    def covers(self, grid) -> bool:
        return True


def _png_rgb(fig) -> np.ndarray:
    """(H, W, 3) RGB of the figure rendered as the writers render it."""
    bgr = cv2.imdecode(np.frombuffer(plots.figure_png(fig), np.uint8), cv2.IMREAD_COLOR)
    return bgr[:, :, ::-1]


def _pixel(fig, ax, east: float, north: float) -> tuple[int, int]:
    """(row, col) of the PNG pixel under data point (east, north), after a render (display y grows upwards)."""
    x, y = ax.transData.transform((east, north))
    return int(fig.bbox.height - y), int(x)


def _near(rgb: np.ndarray, row: int, col: int, colour, tolerance: int = 12, radius: int = 1) -> bool:
    """Whether some pixel within ``radius`` of (row, col) has ``colour`` (RGB, each channel within ``tolerance``)."""
    patch = rgb[row - radius : row + radius + 1, col - radius : col + radius + 1].astype(int)
    return bool(np.any(np.all(np.abs(patch - np.asarray(colour)) <= tolerance, axis=-1)))


def _text_of(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


# Scale bar -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extent_m", "length_m"), [(100, 20), (250, 50), (40, 10), (110, 20), (399, 50), (400, 100), (7, 1), (0.8, 0.2), (3000, 500)]
)
def test_scale_bar_is_the_largest_1_2_5_length_within_a_quarter_of_the_extent(extent_m, length_m):
    assert plots.scale_bar_length_m(extent_m) == pytest.approx(length_m)


def test_scale_bar_refuses_an_empty_extent():
    with pytest.raises(ValueError, match="positive"):
        plots.scale_bar_length_m(0.0)


# Trajectories over the map -----------------------------------------------------------------------------------

GT = np.stack([np.linspace(-30, 30, 61), np.full(61, 10.0), np.zeros(61)], axis=1)  # east along north = 10 m
PER_FRAME = np.array([[-20.0, -10.0, 0.0], [np.nan, np.nan, np.nan], [0.0, 0.0, 0.0], [20.0, 15.0, 0.0]])


@pytest.fixture(scope="module")
def trajectory_plot():
    """The trajectory figure over the quadrant map, rendered once: (figure, axes, RGB pixels)."""
    fig = plots.trajectory_figure(QuadrantMap(), {"ground_truth": GT, "per_frame": PER_FRAME, "fused": None}, margin_m=25.0)
    rgb = _png_rgb(fig)
    return fig, fig.axes[0], rgb


def test_trajectory_axes_span_the_positions_plus_the_margin_in_metres(trajectory_plot):
    _, ax, _ = trajectory_plot
    # Positions span east -30..30, north -10..15; 25 m around: east -55..55 (110 m), north -35..40 (75 m, over 0.4 x 110).
    assert ax.get_xlim() == pytest.approx((-55.0, 55.0))
    assert ax.get_ylim() == pytest.approx((-35.0, 40.0))
    assert ax.get_aspect() == 1.0  # equal: a metre is a metre both ways
    assert ax.get_xlabel() == "east (m)" and ax.get_ylabel() == "north (m)"


def test_a_straight_road_gets_a_map_around_it_not_a_strip():
    road = np.stack([np.linspace(0, 500, 11), np.zeros(11), np.zeros(11)], axis=1)
    ax = plots.trajectory_figure(QuadrantMap(), {"fused": road}, margin_m=25.0).axes[0]
    assert ax.get_xlim() == pytest.approx((-25.0, 525.0))
    assert ax.get_ylim() == pytest.approx((-0.4 * 550 / 2, 0.4 * 550 / 2))  # widened to 0.4 of the width about north 0


def test_trajectory_legend_names_the_drawn_rows_and_per_frame_is_dots(trajectory_plot):
    _, ax, _ = trajectory_plot
    assert _text_of(ax) == ["ground truth", "per frame"]  # None rows are skipped
    gt_line, dots = ax.get_lines()
    assert gt_line.get_color() == pytest.approx(np.array(plots.ROW_COLOURS["ground_truth"]) / 255)
    assert dots.get_linestyle() == "None" and dots.get_marker() == "o"
    np.testing.assert_allclose(dots.get_xydata(), PER_FRAME[[0, 2, 3], :2])  # the NaN row left out


def test_trajectory_scale_bar_is_20_m_of_the_110_m_plot_and_that_long_in_pixels(trajectory_plot):
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    fig, ax, rgb = trajectory_plot
    (bar,) = [a for a in ax.artists if isinstance(a, AnchoredSizeBar)]
    (rect,) = bar.size_bar.get_children()
    assert rect.get_width() == 20.0 and bar.txt_label.get_text() == "20 m"
    px_per_m = ax.transData.transform((1.0, 0.0))[0] - ax.transData.transform((0.0, 0.0))[0]
    box = rect.get_window_extent()
    assert box.width == pytest.approx(20.0 * px_per_m, abs=1.0)
    assert _near(rgb, int(fig.bbox.height - (box.y0 + box.y1) / 2), int((box.x0 + box.x1) / 2), (255, 255, 255), tolerance=3)


def test_trajectory_lands_on_its_metres_in_the_png(trajectory_plot):
    fig, ax, rgb = trajectory_plot
    assert rgb.shape[:2] == (round(fig.bbox.height), round(fig.bbox.width))
    for east in (-25.0, 0.0, 25.0):
        assert _near(rgb, *_pixel(fig, ax, east, 10.0), plots.ROW_COLOURS["ground_truth"]), east
    assert _near(rgb, *_pixel(fig, ax, 20.0, 15.0), plots.ROW_COLOURS["per_frame"])  # a dot


def test_the_map_sits_north_up_east_right_under_the_trajectories(trajectory_plot):
    fig, ax, rgb = trajectory_plot
    # Away from the lines, the legend (upper left) and the scale bar (lower right).
    for key, (east, north) in {"nw": (-15.0, 30.0), "ne": (45.0, 30.0), "sw": (-45.0, -28.0), "se": (15.0, -28.0)}.items():
        darkened = np.floor(plots.MAP_DARKENING * np.asarray(QUADRANT_RGB[key], float))
        assert _near(rgb, *_pixel(fig, ax, east, north), darkened, tolerance=3, radius=0), key


def test_trajectory_plot_refuses_when_nothing_is_finite(tmp_path):
    with pytest.raises(ValueError, match="finite"):
        plots.write_trajectory_plot(tmp_path / "t.png", QuadrantMap(), {"fused": np.full((3, 3), np.nan), "gps_prior": None})


# Error curves ---------------------------------------------------------------------------------------------------


def test_error_curves_give_the_share_within_each_error_per_panel_with_units():
    gt = np.zeros((4, 3))  # heading east: longitudinal = east error, lateral = north error
    est = np.stack([[1.0, 1.0, 1.0, 9.0], [0.5, 1.5, 2.5, 3.5], np.deg2rad([0.1, 0.2, 4.0, 6.0])], axis=1)
    fig = plots.error_curves_figure({"fused": est, "per_frame": np.full((4, 3), np.nan)}, gt, max_error=10.0)
    lateral, longitudinal, yaw = fig.axes
    assert [a.get_xlabel() for a in fig.axes] == ["lateral error (m)", "longitudinal error (m)", "yaw error (deg)"]
    assert lateral.get_ylabel() == "share of frames within the error"
    assert _text_of(lateral) == ["fused"]  # the row without any estimate is left out

    def share_at(ax, error):
        (line,) = ax.get_lines()
        x, y = line.get_data()
        return y[np.argmin(np.abs(x - error))]

    assert share_at(lateral, 2.0) == 0.5 and share_at(lateral, 4.0) == 1.0
    assert share_at(longitudinal, 1.0) == 0.75 and share_at(longitudinal, 0.95) == 0.0
    assert share_at(yaw, 5.0) == 0.75
    assert lateral.get_lines()[0].get_color() == pytest.approx(np.array(plots.ROW_COLOURS["fused"]) / 255)
    assert lateral.get_xlim() == (0.0, 10.0)


# NEES and consistency -----------------------------------------------------------------------------------------------

COV = np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 0.04]])  # position block inverse: [[2, -1], [-1, 2]] / 3


def _nees_case():
    """Four frames with the error (1, 1, 0.2) under COV: position NEES 2/3, yaw 1, so 5/3 of (x, y, yaw); the yaw
    error crosses +-pi. A fifth frame has no pose."""
    gt = np.array([[0.0, 0.0, 3.1]] * 5)
    poses = gt + [1.0, 1.0, 0.2]
    poses[:, 2] -= 2 * np.pi  # 3.3 wrapped: still a 0.2 rad error
    poses[4] = np.nan
    return poses, np.tile(COV, (5, 1, 1)), gt


def test_nees_plot_shows_the_hand_computed_means_and_the_chi_square_bounds():
    poses, cov, gt = _nees_case()
    times = 1.3e9 + 0.1 * np.arange(5)
    ax = plots.nees_figure(times, poses, cov, gt).axes[0]
    legend = " ".join(_text_of(ax))
    assert re.search(r"NEES of \(x, y, yaw\)\nmean 1\.67", legend) and re.search(r"NEES of position\nmean 0\.67", legend)
    assert "7.82" in legend and "5.99" in legend
    series3, bound3, series2, bound2 = ax.get_lines()
    assert bound3.get_ydata()[0] == pytest.approx(plots.CHI2_3DOF_95) and bound2.get_ydata()[0] == pytest.approx(5.991)
    np.testing.assert_allclose(series3.get_ydata(), 5 / 3)
    np.testing.assert_allclose(series2.get_ydata(), 2 / 3)
    np.testing.assert_allclose(series3.get_xdata(), [0.0, 0.1, 0.2, 0.3], atol=1e-6)  # s since the first frame; no NaN frame
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "time since the first frame (s)"
    assert ax.get_ylim() == pytest.approx((0.1, 10.0))  # whole decades around 2/3 .. 7.82: a labelled tick at each end
    assert "100.0 % and 100.0 %" in ax.get_title()


def test_nees_plot_counts_frames_when_given_no_times_and_floors_zero():
    gt = np.zeros((3, 3))
    ax = plots.nees_figure(None, gt.copy(), np.tile(np.eye(3), (3, 1, 1)), gt).axes[0]
    assert ax.get_xlabel() == "frame"
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), plots.NEES_FLOOR)  # a perfect estimate stays on the log axis
    assert "mean 0.00" in " ".join(_text_of(ax))


def test_consistency_plot_titles_the_mean_nees_and_the_95_percent_coverage():
    poses, cov, gt = _nees_case()
    poses[3] = gt[3] + [10.0, 0.0, 0.0]  # position NEES 10 * 10 * 2 / 3 = 66.67: outside the 95 % ellipse
    ax = plots.consistency_figure(poses, cov, gt).axes[0]
    mean = (3 * 5 / 3 + 200 / 3) / 4  # 17.92
    assert f"mean NEES {mean:.2f}" in ax.get_title() and "75.0 % inside the 95 % ellipse" in ax.get_title()
    series, bound = ax.get_lines()
    np.testing.assert_allclose(series.get_ydata(), [2 / 3, 2 / 3, 2 / 3, 200 / 3])
    assert bound.get_ydata()[0] == pytest.approx(5.991) and ax.get_yscale() == "log"
    assert ax.get_ylim() == pytest.approx((0.1, 100.0))


@pytest.mark.parametrize(
    ("values", "limits"),
    [([1.0, 5.99], (1.0, 10.0)), ([0.3, 5.99, 30.0], (0.1, 100.0)), ([0.0, 5.99], (1e-4, 10.0)), ([10.0], (10.0, 100.0))],
)
def test_decade_limits_are_whole_decades_around_the_values(values, limits):
    assert plots.decade_limits(np.array(values)) == pytest.approx(limits)


# Similarity map --------------------------------------------------------------------------------------------------------

CROP_RC, CELL_M = (5, 6), 0.5


def _similarity() -> np.ndarray:
    sim = np.zeros((12, 16), np.float32)
    sim[3, 10] = 1.0  # the peak: east (10 - 6) * 0.5 = 2.0 m, north -(3 - 5) * 0.5 = 1.0 m
    sim[9, 2] = 0.999  # a bright cell south-west of the centre: east -2.0 m, north -2.0 m
    return sim


def test_similarity_plot_marks_the_peak_at_its_metres_and_the_map_in_metres():
    fig = plots.similarity_figure(_similarity(), CELL_M, CROP_RC, truth_offset_m=(-1.0, 0.5))
    ax, bar = fig.axes[1], fig.axes[0]
    peak, truth = ax.get_lines()
    np.testing.assert_allclose(peak.get_xydata(), [[2.0, 1.0]])
    np.testing.assert_allclose(truth.get_xydata(), [[-1.0, 0.5]])
    assert _text_of(ax) == ["peak (2.00, 1.00) m", "truth (-1.00, 0.50) m"]
    # Cell edges: columns -0.5 .. 15.5 and rows -0.5 .. 11.5 around crop (5, 6), 0.5 m each.
    assert ax.get_images()[0].get_extent() == pytest.approx([-3.25, 4.75, -3.25, 2.75])
    assert bar.get_ylabel() == "similarity (NCC)"
    assert ax.get_xlabel() == "east of the tile centre (m)" and ax.get_ylabel() == "north of the tile centre (m)"


def test_similarity_plot_takes_a_given_peak_and_no_truth():
    ax = plots.similarity_figure(_similarity(), CELL_M, CROP_RC, peak_offset_m=(2.2, 0.9)).axes[1]
    (peak,) = ax.get_lines()
    np.testing.assert_allclose(peak.get_xydata(), [[2.2, 0.9]])


def test_similarity_cells_land_north_up_east_right_in_the_png():
    fig = plots.similarity_figure(_similarity(), CELL_M, CROP_RC)
    ax = fig.axes[1]
    rgb = _png_rgb(fig)
    bright, dark = (253, 231, 37), (68, 1, 84)  # viridis at 1 and at 0
    assert _near(rgb, *_pixel(fig, ax, -2.0, -2.0), bright, tolerance=4, radius=0)  # cell (9, 2)
    assert _near(rgb, *_pixel(fig, ax, 2.0, -2.0), dark, tolerance=4, radius=0)  # cell (9, 10): mirrored east-west
    assert _near(rgb, *_pixel(fig, ax, -2.0, 2.0), dark, tolerance=4, radius=0)  # cell (1, 2): mirrored north-south


# Writing ---------------------------------------------------------------------------------------------------------------


def test_every_writer_leaves_one_png_and_holds_no_figure(tmp_path):
    poses, cov, gt = _nees_case()
    ok = np.all(np.isfinite(poses), axis=1)
    written = [
        plots.write_trajectory_plot(tmp_path / "trajectories.png", QuadrantMap(), {"ground_truth": GT}),
        plots.write_error_curves(tmp_path / "errors.png", {"fused": poses}, gt),
        plots.write_consistency_plot(tmp_path / "consistency.png", poses[ok], cov[ok], gt[ok]),
        plots.write_nees_plot(tmp_path / "nees.png", None, poses, cov, gt),
        plots.write_similarity_plot(tmp_path / "similarity.png", _similarity(), CELL_M, CROP_RC),
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written)  # no temporary files left
    for path in written:
        image = cv2.imread(str(path))
        assert image is not None and image.shape[0] > 300 and image.std() > 5, path.name
    pyplot = sys.modules.get("matplotlib.pyplot")
    assert pyplot is None or pyplot.get_fignums() == []  # nothing went through pyplot's global figures


def test_a_written_figure_is_freed_with_its_last_reference(tmp_path):
    fig = plots.similarity_figure(_similarity(), CELL_M, CROP_RC)
    ref = weakref.ref(fig)
    plots.write_figure(tmp_path / "s.png", fig)
    del fig
    gc.collect()
    assert ref() is None
