"""The two training stages end to end on tiny synthetic towns, then the paper's table on a held-out town.

Teaches: ``synthesize`` -> ``train("rotation")`` (self-supervised, satellite-satellite pairs) ->
``train("translation")`` (weakly supervised: noisy GPS labels only, contrastive loss) -> ``evaluate``.
The defaults finish in a few minutes on two CPU cores; they show the mechanics, not the accuracy (for that,
see docs/results.md and weights/cpu/README.md, whose retrain.sh trains the shipped weights).

    python examples/train_on_synthetic_towns.py --out tiny/ [--rotation-steps 20 --translation-steps 20]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from localizer.config import cpu_config
from localizer.evaluate import evaluate, format_table
from localizer.train import train
from sequences.synthetic.synth import synthesize


def tiny_config(rotation_steps: int, translation_steps: int):
    cfg = cpu_config()
    geometry = dataclasses.replace(cfg.geometry, ground_size_wh=(256, 64), satellite_px=128, satellite_mpp=0.6)
    training = dataclasses.replace(
        cfg.training, batch_size=3, learning_rate=1e-3, checkpoint_every=10, min_negative_distance_m=20.0
    )  # tiny towns: 20 m stands in for the paper's 60 m
    prior = dataclasses.replace(cfg.prior, max_shift_m=10.0)
    base = dataclasses.replace(cfg, geometry=geometry, training=training, prior=prior)
    return (
        dataclasses.replace(base, training=dataclasses.replace(training, steps=rotation_steps)),
        dataclasses.replace(base, training=dataclasses.replace(training, steps=translation_steps)),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--rotation-steps", type=int, default=20)
    parser.add_argument("--translation-steps", type=int, default=20)
    parser.add_argument("--frames", type=int, default=10, help="frames per drive")
    args = parser.parse_args()

    towns = [synthesize(args.out / f"train_{s}", seed=s, frames=args.frames, drives=3, town_size_m=400).out for s in (31, 32)]
    held_out = synthesize(args.out / "test_33", seed=33, frames=args.frames, drives=1, town_size_m=400).out
    rot_cfg, tr_cfg = tiny_config(args.rotation_steps, args.translation_steps)
    rotation = train("rotation", towns, args.out / "run_rotation", rot_cfg)
    translation = train("translation", towns, args.out / "run_translation", tr_cfg, rotation_run=rotation.run_dir)
    for name, result in (("rotation", rotation), ("translation", translation)):
        k = max(1, len(result.losses) // 4)
        first, last = sum(result.losses[:k]) / k, sum(result.losses[-k:]) / k
        print(f"{name:11} {result.steps} steps: loss {first:.3f} (first quarter) -> {last:.3f} (last quarter)")
    print(format_table(evaluate([held_out], translation.run_dir, prior="uniform")))


if __name__ == "__main__":
    main()
