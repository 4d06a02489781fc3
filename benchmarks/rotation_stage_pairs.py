"""A trained rotation stage on held-out satellite-satellite pairs, and swapped into a translation-stage checkpoint.

For each pair shift asked for, pairs are cut from the towns' orthophotos as training cuts them
(``make_pseudo_pairs`` with the stage's own layout), two draws per every other frame. Printed: the share of
pairs within 1 and 3 deg, the median yaw error, predicting zero's shares on the same pairs, and the L1 loss with
BatchNorm in training mode (the batch's statistics) and in inference mode (the running ones).

    python benchmarks/rotation_stage_pairs.py --rotation RUN --towns V1 V2 [--shifts 0 3 20] [--combine-into OUT]

``--combine-into OUT`` writes ``OUT/checkpoint.pt``: the translation checkpoint ``--translation`` (the shipped
weights by default) with this rotation stage in place of its own, for ``g2s evaluate --heading regressor``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from localizer.checkpoint import load_checkpoint, save_checkpoint
from localizer.config import LocalizerConfig
from localizer.data import FrameIndex, collate, open_datasets
from localizer.losses import rotation_l1_loss
from localizer.model import RotationEstimator
from localizer.projection import OverheadGrid
from localizer.rotation_pairs import make_pseudo_pairs
from localizer.train import rotation_tile_px

ROOT = Path(__file__).resolve().parents[1]


def load_stage(path: Path) -> tuple[LocalizerConfig, RotationEstimator, dict]:
    ckpt = load_checkpoint(path)
    config = LocalizerConfig.from_dict(ckpt["config"])
    model = RotationEstimator(config)
    model.load_state_dict({k: v.float() for k, v in ckpt["rotation"].items()})
    return config, model.eval(), ckpt


def pair_scores(config: LocalizerConfig, model: RotationEstimator, towns: list[Path], shift_m: float, seed: int = 5) -> dict[str, float]:
    """Yaw errors (deg) of ``model`` on pairs of ``towns`` shifted by up to ``shift_m`` per axis."""
    g = config.geometry
    index = FrameIndex(open_datasets(towns, g), g, rotation_tile_px(config))
    frames = list(range(0, len(index), 2))
    grid = OverheadGrid((g.satellite_px, g.satellite_px), g.satellite_mpp)
    stage = dataclasses.replace(config.rotation, pair_shift_m=shift_m)
    yaw_only = slice(2, 3) if config.rotation.outputs == "yaw" else slice(0, 3)
    generator = torch.Generator().manual_seed(seed)
    errors, truths, losses = [], [], []
    for start in range(0, len(frames), 8):
        s = collate([index.sample(j, g, tile_px=rotation_tile_px(config)) for j in frames[start : start + 8]])
        half_fov = float(torch.atan(torch.tensor(g.ground_size_wh[0] / 2) / s.K[0, 0, 0]))
        for _ in range(2):
            q, r, mask, target = make_pseudo_pairs(
                s.satellite, g.satellite_mpp, grid, s.prior[:, 2], config.prior, half_fov, generator, stage, g.min_ground_range_m
            )
            with torch.no_grad():
                inference = model.eval()(q, mask, r)
                training = model.train()(q, mask, r)
            model.eval()
            losses.append(
                (
                    float(rotation_l1_loss(training[:, yaw_only], target[:, yaw_only])),
                    float(rotation_l1_loss(inference[:, yaw_only], target[:, yaw_only])),
                )
            )
            errors.append((inference[:, 2] - target[:, 2]).numpy() * config.prior.max_yaw_deg)
            truths.append(target[:, 2].numpy() * config.prior.max_yaw_deg)
    e, z = np.abs(np.concatenate(errors)), np.abs(np.concatenate(truths))
    train_loss, eval_loss = np.mean(losses, axis=0)
    return {
        "pairs": len(e),
        "within_1": float((e <= 1).mean() * 100),
        "within_3": float((e <= 3).mean() * 100),
        "median": float(np.median(e)),
        "zero_within_1": float((z <= 1).mean() * 100),
        "zero_within_3": float((z <= 3).mean() * 100),
        "loss_training_mode": float(train_loss),
        "loss_inference_mode": float(eval_loss),
    }


def combine(rotation_ckpt: dict, translation_path: Path, out: Path) -> Path:
    """The translation checkpoint with ``rotation_ckpt``'s stage (and its config sections) in place of its own."""
    ckpt = load_checkpoint(translation_path)
    config = dict(ckpt["config"])
    for key in ("rotation", "rotation_features", "regressor"):
        config[key] = rotation_ckpt["config"][key]
    payload = {
        "stage": "translation",
        "config": config,
        "step": ckpt["step"],
        "rotation": rotation_ckpt["rotation"],
        "translation": ckpt["translation"],
    }
    return save_checkpoint(Path(out) / "checkpoint.pt", payload)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rotation", type=Path, required=True, help="a rotation-stage run (or checkpoint)")
    p.add_argument("--towns", nargs="+", type=Path, required=True, help="towns the pairs are cut from")
    p.add_argument("--shifts", nargs="+", type=float, default=[0.0, 3.0, 20.0], help="pair shift ranges, metres per axis")
    p.add_argument("--translation", type=Path, default=ROOT / "weights" / "cpu" / "checkpoint.pt")
    p.add_argument("--combine-into", type=Path, help="write the translation checkpoint with this rotation stage here")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    config, model, ckpt = load_stage(args.rotation)
    print("| pairs' shift | pairs | within 1 deg | within 3 deg | median | zero: within 1 / 3 deg | loss, training / inference mode |")
    print("|---|---|---|---|---|---|---|")
    for shift in args.shifts:
        r = pair_scores(config, model, args.towns, shift)
        print(
            f"| {shift:g} m | {r['pairs']} | {r['within_1']:.1f} % | {r['within_3']:.1f} % | {r['median']:.2f} deg | "
            f"{r['zero_within_1']:.1f} / {r['zero_within_3']:.1f} % | {r['loss_training_mode']:.3f} / {r['loss_inference_mode']:.3f} |",
            flush=True,
        )
    if args.combine_into:
        print(f"wrote {combine(ckpt, args.translation, args.combine_into)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
