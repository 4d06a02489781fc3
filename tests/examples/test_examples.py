"""Every example runs, with small arguments, and prints what it teaches."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from fusion.viz import entity_paths

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _run(script: str, *args: str, timeout: float = 600) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_factor_graph_experiments_compare_kernels_and_spacing(kitti_odometry_00):
    out = _run(
        "factor_graph_experiments.py", "--data", str(kitti_odometry_00), "--frames", "600", "--outlier-rate", "0.3", "--outlier-max-m", "30"
    )
    rows = {(m[1], int(m[2])): float(m[3]) for m in re.finditer(r"^(\w+)\s+(\d+)\s+([\d.]+)", out, re.M)}
    assert len(rows) == 7
    # Against 30 % confident outliers, every robust choice beats the plain Gaussian graph.
    for kernel in ("huber", "cauchy", "gnc"):
        assert rows[(kernel, 1)] < rows[("none", 1)]


@pytest.mark.slow
def test_refine_drive_log_runs_the_whole_pipeline(tmp_path):
    out = _run("refine_drive_log.py", "--out", str(tmp_path), "--frames", "16", "--odometry", "oxts", "--every", "2")
    assert "poses refined" in out and "fused" in out and "gps_odometry" in out
    assert (tmp_path / "refined" / "fused.tum").is_file()


@pytest.mark.slow
def test_rerun_timeline_logs_each_frame(tiny_town, tmp_path):
    town = tiny_town
    rrd = tmp_path / "t.rrd"
    out = _run("rerun_timeline.py", "--log", str(town.drives[0]), "--map", str(town.orthophoto), "--rrd", str(rrd), "--frames", "3")
    assert "logged 3 frames" in out
    paths = set(entity_paths(rrd))
    for entity in ("/camera/image", "/camera/confidence", "/satellite/tile", "/satellite/similarity", "/satellite/positions"):
        assert entity in paths


@pytest.mark.slow
def test_train_on_synthetic_towns_trains_both_stages_and_evaluates(tmp_path):
    out = _run("train_on_synthetic_towns.py", "--out", str(tmp_path), "--rotation-steps", "4", "--translation-steps", "4", "--frames", "6")
    assert re.search(r"^rotation\s+4 steps", out, re.M) and re.search(r"^translation\s+4 steps", out, re.M)
    assert re.search(r"^method\s", out, re.M) and re.search(r"^baseline_raw_ncc\s", out, re.M)
