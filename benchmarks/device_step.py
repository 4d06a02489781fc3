"""One registration and one translation-stage training step on a device you name, at a preset's size.

    python benchmarks/device_step.py [--device cpu|cuda] [--presets paper shipped] [--batch 8] [--repeats 3]

For each preset, on random inputs of the preset's size (best of ``--repeats``, after a warm-up): a registration's
network part (ground and satellite features, projection, FFT correlation, sub-cell peak) and a training step
of the translation stage (B ground images against B tiles: the B x B similarity maps, the contrastive loss,
backward, an Adam step). Random weights: the work does not depend on them. On CUDA each timing waits for
the device (``torch.cuda.synchronize``). ``benchmarks/gpu.sh`` runs it on CUDA and on the CPU side by side.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from localizer.checkpoint import SHIPPED_WEIGHTS, load_checkpoint
from localizer.config import LocalizerConfig, cpu_config, paper_config
from localizer.correlation import subpixel_peak
from localizer.losses import translation_loss
from localizer.model import TranslationEstimator


def timed(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """Fastest of ``repeats`` calls after one warm-up, in seconds, waiting for the device each time."""

    def once() -> float:
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    once()
    return min(once() for _ in range(repeats))


def inputs(config: LocalizerConfig, batch: int, device: torch.device) -> tuple[torch.Tensor, ...]:
    g = config.geometry
    w, h = g.ground_size_wh
    fx = w / 2 / np.tan(np.radians(41))
    K = torch.tensor([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]], dtype=torch.float32).expand(batch, 3, 3)
    T = torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0.72], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=torch.float32).expand(batch, 4, 4)
    ground = torch.rand(batch, 3, h, w)
    satellite = torch.rand(batch, 3, g.satellite_px, g.satellite_px)
    height, yaw = torch.full((batch,), 0.93), torch.full((batch,), 0.3)
    return tuple(x.contiguous().to(device) for x in (ground, K, T, height, yaw, satellite))


def registration_rows(model: TranslationEstimator, config: LocalizerConfig, repeats: int, device: torch.device) -> list[tuple[str, float]]:
    ground, K, T, height, yaw, satellite = inputs(config, 1, device)
    model.eval()
    with torch.no_grad():
        feats, conf = model.ground_extractor(ground)
        kernels, mask, _, _ = model.kernels_from_features(feats, conf, ground.shape[-2:], K, T, height, yaw)
        sat = model.satellite_features(satellite)
        sim = model.similarity(kernels, mask, sat)[0, 0]
        rows = [
            ("registration: ground features", timed(lambda: model.ground_extractor(ground), repeats, device)),
            ("registration: satellite features", timed(lambda: model.satellite_features(satellite), repeats, device)),
            (
                "registration: projection",
                timed(lambda: model.kernels_from_features(feats, conf, ground.shape[-2:], K, T, height, yaw), repeats, device),
            ),
            ("registration: correlation", timed(lambda: model.similarity(kernels, mask, sat), repeats, device)),
            ("registration: sub-cell peak", timed(lambda: subpixel_peak(sim), repeats, device)),
        ]
    rows.append(("registration: network part, total", sum(t for _, t in rows)))
    return rows


def training_step_row(
    model: TranslationEstimator, config: LocalizerConfig, batch: int, repeats: int, device: torch.device
) -> tuple[str, float]:
    ground, K, T, height, yaw, satellite = inputs(config, batch, device)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=config.training.learning_rate)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        loss, _ = translation_loss(model(ground, K, T, height, yaw, satellite), None, config.training.alpha)
        loss.backward()
        optimizer.step()

    return (f"training step, translation stage (B = {batch})", timed(step, repeats, device))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--presets", nargs="+", default=["paper"], choices=["paper", "shipped", "cpu"])
    parser.add_argument("--batch", type=int, default=None, help="training batch (default: the preset's)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-training", action="store_true", help="time the registration only")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("device_step: --device cuda, but torch sees no CUDA device (torch.cuda.is_available() is False)")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"torch {torch.__version__} on {name}")
    configs = {"paper": paper_config(), "cpu": cpu_config()}
    if "shipped" in args.presets:  # the shipped weights' architecture (EfficientNet-Lite0 at 512x128 / 512 px)
        configs["shipped"] = LocalizerConfig.from_dict(load_checkpoint(SHIPPED_WEIGHTS)["config"])
    for preset in args.presets:
        config = configs[preset]
        torch.manual_seed(0)
        model = TranslationEstimator(config).to(device)
        rows = registration_rows(model, config, args.repeats, device)
        if not args.no_training:
            rows.append(training_step_row(model, config, args.batch or config.training.batch_size, args.repeats, device))
        g = config.geometry
        print(
            f"\n== {preset} on {device}: ground {g.ground_size_wh[0]}x{g.ground_size_wh[1]}, satellite {g.satellite_px} px, "
            f"encoder {config.translation_features.backbone}"
        )
        print(f"{'part':52} {'ms':>10}")
        for part, seconds in rows:
            print(f"{part:52} {1e3 * seconds:10.1f}")


if __name__ == "__main__":
    main()
