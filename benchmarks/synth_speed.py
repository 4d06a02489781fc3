"""How long ``g2s synth`` takes for one drive at each preset, step by step.

    python benchmarks/synth_speed.py --frames 500 --presets cpu kitti

Prints a table: preset, frames, town + orthophoto seconds, per-frame seconds, total seconds.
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
    args = parser.parse_args()
    rows = []
    for preset in args.presets:
        first_frame: dict[str, float] = {}
        started = time.perf_counter()

        def progress(step: str, done: int, total: int, first_frame: dict[str, float] = first_frame) -> None:
            first_frame.setdefault("t", time.perf_counter())

        with tempfile.TemporaryDirectory() as tmp:
            summary = synthesize(Path(tmp) / "town", seed=args.seed, frames=args.frames, preset=preset, progress=progress)
            size_mb = sum(p.stat().st_size for p in (Path(tmp) / "town").rglob("*") if p.is_file()) / 1e6
        total = time.perf_counter() - started
        # Progress reports after each frame: the first report ends the town, the map and frame 1.
        per_frame = (started + total - first_frame["t"]) / max(args.frames - 1, 1)
        setup = first_frame["t"] - started - per_frame
        rows.append((preset, args.frames, setup, per_frame, total, size_mb))
        del summary
    print(f"{'preset':8} {'frames':>6} {'town+map s':>11} {'per frame s':>12} {'total s':>9} {'MB':>8}")
    for preset, n, setup, per_frame, total, size_mb in rows:
        print(f"{preset:8} {n:6d} {setup:11.1f} {per_frame:12.3f} {total:9.1f} {size_mb:8.1f}")


if __name__ == "__main__":
    main()
