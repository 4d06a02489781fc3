"""Per-frame registration, broken into its parts, beside the network's arithmetic and this machine's throughput.

    python benchmarks/registration.py [--presets cpu shipped paper] [--repeats 3]

For each preset (``cpu``: the small encoder at 512x128 / 256 px; ``shipped``: the weights under weights/cpu;
``paper``: VGG16 at 1024x256 / 512 px) it times, on random inputs of the right size (best of ``--repeats``):
the rotation stage (its extractor on ground and satellite, the regressor), the translation stage's ground
features, satellite features, projection, correlation, sub-cell peak and the measurement's covariance; it
counts the convolutions' floating-point operations (multiply-add = 2) and measures a 3x3 convolution's
throughput through torch, so each extractor's time can be read against the machine's limit.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from timing import best_of

from fusion.measurement import MeasurementRules, measurement_from_registration
from localizer.checkpoint import SHIPPED_WEIGHTS
from localizer.config import LocalizerConfig, cpu_config, paper_config
from localizer.correlation import subpixel_peak
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.registration import Registration
from sequences.geometry import PlanarPose




def conv_flops(module: torch.nn.Module, *inputs: torch.Tensor) -> float:
    """Floating-point operations of the convolutions and linear layers of one forward pass."""
    total = 0.0

    def conv_hook(m, _inp, out):
        nonlocal total
        k = m.kernel_size[0] * m.kernel_size[1] * (m.in_channels // m.groups)
        total += 2.0 * k * out.numel()

    def linear_hook(m, _inp, out):
        nonlocal total
        total += 2.0 * m.in_features * out.numel()

    hooks = [m.register_forward_hook(conv_hook) for m in module.modules() if isinstance(m, torch.nn.Conv2d)]
    hooks += [m.register_forward_hook(linear_hook) for m in module.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        module(*inputs)
    for h in hooks:
        h.remove()
    return total


def machine_conv_gflops(repeats: int) -> float:
    x = torch.randn(1, 64, 256, 256)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False)
    with torch.no_grad():
        t = best_of(lambda: conv(x), repeats, warm_up=True)
    return 2.0 * 64 * 9 * 64 * 256 * 256 / t / 1e9


def bench(name: str, config: LocalizerConfig, weights: Path | None, repeats: int, peak_gflops: float) -> list[tuple[str, float, float | None]]:
    g = config.geometry
    torch.manual_seed(0)
    rot, tr = RotationEstimator(config).eval(), TranslationEstimator(config).eval()
    if weights is not None:
        ckpt = torch.load(weights / "checkpoint.pt", map_location="cpu", weights_only=True)
        rot.load_state_dict(ckpt["rotation"])
        tr.load_state_dict(ckpt["translation"])
    w, h = g.ground_size_wh
    ground = torch.rand(1, 3, h, w)
    sat = torch.rand(1, 3, g.satellite_px, g.satellite_px)
    fx = w / 2 / np.tan(np.radians(41))
    K = torch.tensor([[[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]]], dtype=torch.float32)
    T = torch.tensor([[[0, -1, 0, 0], [0, 0, -1, 0.72], [1, 0, 0, -0.27], [0, 0, 0, 1]]], dtype=torch.float32)
    hb, yaw = torch.tensor([0.93]), torch.tensor([0.3])
    rows: list[tuple[str, float, float | None]] = []
    with torch.no_grad():
        rows.append(("rotation stage (extractor x2 + regressor)", best_of(lambda: rot.forward_ground(ground, K, T, hb, yaw, sat), repeats, warm_up=True),
                     conv_flops(rot.extractor, ground) + conv_flops(rot.extractor, sat)))
        feats, conf = tr.ground_extractor(ground)
        rows.append(("ground features", best_of(lambda: tr.ground_extractor(ground), repeats, warm_up=True), conv_flops(tr.ground_extractor, ground)))
        rows.append(("satellite features", best_of(lambda: tr.satellite_features(sat), repeats, warm_up=True), conv_flops(tr.satellite_extractor, sat)))
        sat_feats = tr.satellite_features(sat)
        rows.append(("projection (homography, grid_sample)", best_of(lambda: tr.kernels_from_features(feats, conf, (h, w), K, T, hb, yaw), repeats, warm_up=True), None))
        kernels, mask, _, _ = tr.kernels_from_features(feats, conf, (h, w), K, T, hb, yaw)
        rows.append(("correlation (FFT weighted NCC)", best_of(lambda: tr.similarity(kernels, mask, sat_feats), repeats, warm_up=True), None))
        sim = tr.similarity(kernels, mask, sat_feats)[0, 0]
        rows.append(("sub-cell peak", best_of(lambda: subpixel_peak(sim), repeats, warm_up=True), None))
    pose = PlanarPose(0.0, 0.0, 0.3)
    reg = Registration(0, sim.numpy(), tr.grid, (0.0, 0.0), pose, 0.3, pose, pose)
    rows.append(("measurement covariance", best_of(lambda: measurement_from_registration(reg, 0.0, MeasurementRules()), repeats, warm_up=True), None))
    total = sum(t for _, t, _ in rows)
    print(f"\n== {name}: ground {w}x{h}, satellite {g.satellite_px} px, encoder {config.translation_features.backbone}")
    print(f"{'part':42} {'ms':>9} {'share':>7} {'GFLOP':>8} {'GFLOP/s':>8} {'of peak':>8}")
    for part, t, flops in rows:
        extra = f"{flops / 1e9:8.2f} {flops / t / 1e9:8.1f} {flops / t / 1e9 / peak_gflops:7.0%}" if flops else f"{'':8} {'':8} {'':8}"
        print(f"{part:42} {1e3 * t:9.1f} {t / total:7.1%} {extra}")
    beyond = sum(t for part, t, _ in rows if part not in ("ground features", "satellite features") and not part.startswith("rotation"))
    print(f"{'total per frame':42} {1e3 * total:9.1f}")
    print(f"beyond the feature extractors: {beyond / total:.1%} of the frame (target <= 15 %)")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "shipped", "paper"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    peak = machine_conv_gflops(args.repeats)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; 3x3 convolution (64 -> 64 channels, 256x256): {peak:.0f} GFLOP/s")
    for name in args.presets:
        if name == "cpu":
            bench(name, cpu_config(), None, args.repeats, peak)
        elif name == "paper":
            bench(name, paper_config(), None, args.repeats, peak)
        elif name == "shipped":
            if not (SHIPPED_WEIGHTS / "checkpoint.pt").is_file():
                print("\n== shipped: no weights under weights/cpu")
                continue
            config = LocalizerConfig.from_dict(torch.load(SHIPPED_WEIGHTS / "checkpoint.pt", weights_only=True)["config"])
            bench(name, config, SHIPPED_WEIGHTS, args.repeats, peak)


if __name__ == "__main__":
    main()
