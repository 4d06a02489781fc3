"""How long ``g2s synth`` takes for one drive at each preset and generator version, step by step.

    python benchmarks/synth_speed.py --frames 500 --presets cpu kitti
    python benchmarks/synth_speed.py --frames 200 --presets cpu --versions 2 3

Prints a table: preset, generator version, frames, town + orthophoto seconds, per-frame seconds, total seconds,
and the per-frame time against the first version's of the same preset (issue 23 asks version 3 for <= 1.5x).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from sequences.synthetic.synth import synthesize


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--presets", nargs="+", default=["cpu", "kitti"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--versions", nargs="+", type=int, default=[2], help="generator versions, each run in turn")
    args = parser.parse_args()
    rows = []
    for preset, version in ((p, v) for p in args.presets for v in args.versions):
        first_frame: dict[str, float] = {}
        started = time.perf_counter()

        def progress(step: str, done: int, total: int, first_frame: dict[str, float] = first_frame) -> None:
            first_frame.setdefault("t", time.perf_counter())

        with tempfile.TemporaryDirectory() as tmp:
            summary = synthesize(
                Path(tmp) / "town", seed=args.seed, frames=args.frames, preset=preset, progress=progress, generator_version=version
            )
            size_mb = sum(p.stat().st_size for p in (Path(tmp) / "town").rglob("*") if p.is_file()) / 1e6
        total = time.perf_counter() - started
        # Progress reports after each frame: the first report ends the town, the map and frame 1.
        per_frame = (started + total - first_frame["t"]) / max(args.frames - 1, 1)
        setup = first_frame["t"] - started - per_frame
        rows.append((preset, version, args.frames, setup, per_frame, total, size_mb))
        del summary
    print(f"{'preset':8} {'version':>7} {'frames':>6} {'town+map s':>11} {'per frame s':>12} {'x first':>8} {'total s':>9} {'MB':>8}")
    first: dict[str, float] = {}
    for preset, version, n, setup, per_frame, total, size_mb in rows:
        ratio = per_frame / first.setdefault(preset, per_frame)
        print(f"{preset:8} {version:7d} {n:6d} {setup:11.1f} {per_frame:12.3f} {ratio:8.2f} {total:9.1f} {size_mb:8.1f}")


if __name__ == "__main__":
    main()
