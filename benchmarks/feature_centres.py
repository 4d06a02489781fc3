"""Where each feature extractor puts its output cells in its input image (issue 24, "feature geometry").

The geometry (``localizer.model.feature_intrinsics``, the overhead and satellite feature grids) scales pixel
centres, so feature cell ``j`` is taken to show input pixel ``4 j + 1.5`` (pixels counted from 0 at their
centres). This script measures where cell ``j`` really looks: the centroid of the magnitude of the gradient
of the cell's features with respect to the input image, less ``4 j``, averaged over random-noise images and
over the cells of the middle of the map (away from the padding). Two weight sets per encoder: constant
weights (every convolution the mean of its inputs, BatchNorm the identity: the architecture's own centre) and
the trained weights of a checkpoint's two stages.

    python benchmarks/feature_centres.py [--checkpoint weights/cpu/checkpoint.pt] [--images 4]

Prints one table: rows and columns in input pixels, beside the 1.5 the geometry assumes.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import torch

from localizer.checkpoint import load_checkpoint
from localizer.config import LocalizerConfig
from localizer.feature_extractor import FeatureExtractorConfig, UNetFeatureExtractor, build_feature_extractor
from localizer.model import RotationEstimator, TranslationEstimator

ROOT = Path(__file__).resolve().parents[1]
ASSUMED_PX = 1.5  # pixel-centre scaling at stride 4: cell j spans pixels 4j .. 4j + 3


def constant_weights(extractor: UNetFeatureExtractor) -> UNetFeatureExtractor:
    """A copy whose convolutions average their inputs and whose BatchNorms pass them through."""
    net = copy.deepcopy(extractor)
    for m in net.modules():
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.constant_(m.weight, 1.0 / m.weight[0].numel())
            if m.bias is not None:
                torch.nn.init.zeros_(m.bias)
        elif isinstance(m, torch.nn.BatchNorm2d):
            m.reset_parameters()
            m.running_mean.zero_()
            m.running_var.fill_(1.0)
    return net


def cell_centre_px(extractor: UNetFeatureExtractor, images: int, size_px: int = 128, seed: int = 0) -> tuple[float, float]:
    """Mean (row, col) offset in input pixels of the gradient centroid of the middle cells from 4 * (i, j)."""
    extractor.eval()
    generator = torch.Generator().manual_seed(seed)
    cells = size_px // 4
    middle = range(cells // 2 - 2, cells // 2 + 2)
    offsets = []
    coords = torch.arange(size_px, dtype=torch.float64)
    for _ in range(images):
        for i in middle:
            for j in middle:
                x = torch.rand(1, 3, size_px, size_px, generator=generator).requires_grad_(True)
                feats, _ = extractor(x)
                feats[0, :, i, j].sum().backward()
                weight = x.grad[0].abs().sum(0).double()
                weight = weight / weight.sum()
                offsets.append((float((weight.sum(1) * coords).sum()) - 4 * i, float((weight.sum(0) * coords).sum()) - 4 * j))
    rows, cols = zip(*offsets)
    return sum(rows) / len(rows), sum(cols) / len(cols)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, default=ROOT / "weights" / "cpu" / "checkpoint.pt")
    p.add_argument("--images", type=int, default=4, help="random-noise images per cell")
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    ckpt = load_checkpoint(args.checkpoint)
    config = LocalizerConfig.from_dict(ckpt["config"])
    rotation, translation = RotationEstimator(config), TranslationEstimator(config)
    rotation.load_state_dict({k: v.float() for k, v in ckpt["rotation"].items()})
    translation.load_state_dict({k: v.float() for k, v in ckpt["translation"].items()})
    rows = []
    for backbone in ("small", "efficientnet-lite0", "vgg16"):
        net = build_feature_extractor(FeatureExtractorConfig(backbone=backbone, pretrained=False), confidence=False)
        rows.append((backbone, "constant", *cell_centre_px(constant_weights(net), 1)))
    for name, net in (("rotation stage", rotation.extractor), ("translation stage", translation.ground_extractor)):
        backbone = config.rotation_features.backbone if name == "rotation stage" else config.translation_features.backbone
        rows.append((backbone, f"trained ({name})", *cell_centre_px(net, args.images)))

    print(f"Cell j's centre in its input, less 4 j (input pixels; the geometry assumes {ASSUMED_PX}): {args.checkpoint.name}\n")
    print("| encoder | weights | rows | columns |")
    print("|---|---|---|---|")
    for backbone, weights, r, c in rows:
        print(f"| {backbone} | {weights} | {r:+.2f} | {c:+.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
