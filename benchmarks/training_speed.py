"""Training throughput: samples per second of each stage at a preset, on towns you name (or a new one).

    python benchmarks/training_speed.py --data TOWN [--data TOWN ...] [--steps 10] [--backbone small efficientnet-lite0]

Each stage runs ``--steps`` steps of batch B (the preset's, 8) from scratch in a temporary folder; the first
step (model build, data warm-up) is excluded from the rate. The translation stage's rotation estimator is
the rotation run just made. Without ``--data`` a 4-drive town is generated first (not timed).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from localizer.allocator import keep_freed_memory
from localizer.config import cpu_config
from localizer.train import train
from sequences.synthetic.synth import synthesize


def timed_steps(stage: str, data: list[Path], out: Path, config, steps: int, rotation_run: Path | None = None) -> float:
    """Seconds per step after the first."""
    stamps: list[float] = []
    train(
        stage,
        data,
        out,
        dataclasses.replace(config, training=dataclasses.replace(config.training, steps=steps, checkpoint_every=steps)),
        rotation_run=rotation_run,
        progress=lambda _s, done, _t: stamps.append(time.perf_counter()),
    )
    return (stamps[-1] - stamps[0]) / max(len(stamps) - 1, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, action="append", default=None)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--backbone", nargs="+", default=["small", "efficientnet-lite0"])
    parser.add_argument("--default-malloc", action="store_true", help="leave glibc's allocator as it is (g2s tunes it)")
    args = parser.parse_args()
    if not args.default_malloc:
        keep_freed_memory()  # as the g2s command does (localizer.allocator)
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or [synthesize(Path(tmp) / "town", seed=9001, frames=60, drives=4).out]
        base = cpu_config()
        b = base.training.batch_size
        rot_dir = Path(tmp) / "rot"
        rot = timed_steps("rotation", data, rot_dir, base, args.steps)
        print(f"{'stage':12} {'encoder':18} {'s/step':>8} {'samples/s':>10}  (B = {b}, cpu preset, {args.steps} steps)")
        print(f"{'rotation':12} {base.rotation_features.backbone:18} {rot:8.2f} {b / rot:10.1f}")
        for backbone in args.backbone:
            feats = dataclasses.replace(base.translation_features, backbone=backbone)
            config = dataclasses.replace(base, translation_features=feats)
            t = timed_steps("translation", data, Path(tmp) / f"tr_{backbone}", config, args.steps, rotation_run=rot_dir)
            print(f"{'translation':12} {backbone:18} {t:8.2f} {b / t:10.1f}")


if __name__ == "__main__":
    main()
