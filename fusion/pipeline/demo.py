"""``g2s demo``: the main job on an embedded default, with no arguments.

1. A synthetic town from a seed no shipped model was trained on, with one drive through its streets
   (turns at junctions), written in the KITTI raw layout with its GeoTIFF orthophoto (reused when present).
2. ``g2s refine`` on it: the shipped, calibrated weights; KISS-ICP on its lidar; the factor graph.
3. The comparison table, and where the recording, plots and trajectory were written.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from fusion.pipeline.refine import RefineConfig, RefineResult, refine
from fusion.viz.rerun import NullRecorder, RerunRecorder
from sequences.synthetic.synth import synthesize

DEMO_SEED = 4242  # no shipped model was trained or calibrated on this town
DEMO_FRAMES = 150
DEMO_TOWN_SIZE_M = 400.0  # smaller than the cpu preset's 600 m: generated in about half the time


@dataclass(frozen=True)
class DemoResult:
    town: Path
    refined: RefineResult
    seconds: float
    town_seconds: float


def demo_town(out: Path, frames: int, seed: int, progress=None, town_size_m: float = DEMO_TOWN_SIZE_M) -> tuple[Path, float]:
    """The demo town (generated once) -> (its drive folder, seconds spent generating it)."""
    town = Path(out) / f"town_{seed}_{frames}_{town_size_m:.0f}m"
    started = time.perf_counter()
    if not (town / "town.json").is_file():
        synthesize(town, seed=seed, frames=frames, drives=1, preset="cpu", town_size_m=town_size_m, progress=progress)
    drive = next((town / "raw").glob("*/*_drive_*_sync"))
    return drive, time.perf_counter() - started


def run_demo(
    out: Path = Path("g2s-demo"),
    frames: int = DEMO_FRAMES,
    seed: int = DEMO_SEED,
    record: bool = True,
    checkpoint: Path | None = None,
    progress=None,
) -> DemoResult:
    started = time.perf_counter()
    drive, town_seconds = demo_town(out, frames, seed, progress)
    town = drive.parents[2]
    name = "" if (seed, frames) == (DEMO_SEED, DEMO_FRAMES) else f"_{seed}_{frames}"  # each setting its own folder
    recorder = RerunRecorder(save=Path(out) / f"demo{name}.rrd") if record else NullRecorder()
    refined = Path(out) / f"refined{name}"
    result = refine(drive, town / "map" / "orthophoto.tif", refined, checkpoint, RefineConfig(), progress=progress, recorder=recorder)
    return DemoResult(town, result, time.perf_counter() - started, town_seconds)
