"""Can the rotation stage's regressor learn rotation at all? The decisive experiment on fixed features.

Only the Swin regressor trains; the features are fixed and cached, so a variant costs minutes on a CPU:

- ``gradients``: pooled image gradients at each feature cell (gx, gy, the double-angle terms gx^2 - gy^2 and
  2 gx gy, the magnitude and the grey level, each averaged over the cell's 4 x 4 pixels);
- ``extractor``: the frozen rotation-stage extractor of a checkpoint (the shipped one by default).

Satellite-satellite pairs are cut as the rotation stage's training cuts them (``localizer.rotation_pairs``) from
the orthophotos of the training towns around their frames' priors; held-out pairs come from other towns. The
regressor outputs the yaw alone (L1 in units of the prior's 10 deg). Variants:

- residual ``paper``: the query masked to its wedge and each side normalised over its whole C x H x W (the
  reference unmasked), as ``RotationEstimator.from_features``; ``masked``: both sides masked to the wedge and
  each scaled to unit RMS over the wedge's cells;
- shift ``20``: the query seen from up to +-20 m away (the prior's range, as deployed); ``0``: from the prior;
- layout ``north``: north-up grids, the wedge pointing anywhere; ``aligned``: grids turned to the prior heading,
  the wedge always ahead.

Baselines on the same held-out pairs: predicting zero, and the edge-orientation histogram of
``localizer.structure_heading`` between the query (within its wedge) and the reference.

    python benchmarks/rotation_experiment.py --train T1 T2 ... --held-out V1 V2 [--features gradients extractor]

Prints one table: the share of held-out pairs within 1 and 3 deg and the median error. The wedge reaches the
whole grid in both layouts here (the stage's ``aligned`` layout keeps only the disc inside the grid).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from localizer.checkpoint import load_checkpoint
from localizer.config import LocalizerConfig
from localizer.data import FrameIndex, open_datasets
from localizer.model import RotationEstimator, rotation_residual, unit_rms
from localizer.pose_regressor import PoseRegressor, PoseRegressorConfig
from localizer.projection import OverheadGrid
from localizer.rotation_pairs import fov_wedge_mask, grid_turn_rad, warp_north_up
from localizer.structure_heading import angle_histogram, edge_normals, histogram_rotation_deg
from localizer.train import rotation_tile_px

ROOT = Path(__file__).resolve().parents[1]
LAYOUTS = ("north", "aligned")
SHIFTS = (0.0, 20.0)  # the baselines' shifts (m); the variants name their own


@dataclass
class PairSet:
    """Images of the pairs (N, 3, S, S) uint8, their wedge masks (N, 1, S, S) and yaw targets (N,) in prior units."""

    reference: dict[str, torch.Tensor]  # by layout
    query: dict[tuple[str, float], torch.Tensor]  # by (layout, shift)
    mask: dict[str, torch.Tensor]  # by layout
    target: torch.Tensor


def cut_pairs(
    folders: list[Path], config: LocalizerConfig, n: int, seed: int, half_fov_rad: float, sets: set[tuple[str, float]]
) -> PairSet:
    """``n`` pairs from random frames of ``folders`` (with repetition), each with its own shift and rotation; only the
    query ``sets`` (layout, shift) asked for, and their layouts' references."""
    g = config.geometry
    index = FrameIndex(open_datasets(folders, g), g, rotation_tile_px(config))
    rng = np.random.default_rng(seed)
    grid = OverheadGrid((g.satellite_px, g.satellite_px), g.satellite_mpp)
    frames = rng.integers(0, len(index), n)
    unit = torch.from_numpy(rng.uniform(-1, 1, (n, 3))).float()
    layouts = sorted({lay for lay, _ in sets})
    side = (n, 3, g.satellite_px, g.satellite_px)
    refs = {lay: torch.empty(side, dtype=torch.uint8) for lay in layouts}
    queries = {k: torch.empty(side, dtype=torch.uint8) for k in sets}
    masks = {lay: torch.empty((n, 1, g.satellite_px, g.satellite_px), dtype=torch.bool) for lay in layouts}
    for j in range(n):
        s = index.sample(int(frames[j]), g, tile_px=rotation_tile_px(config))
        sat = s.satellite[None]
        psi = s.prior[2:3].float()
        dtheta = unit[j : j + 1, 2] * math.radians(config.prior.max_yaw_deg)
        for lay in layouts:
            turn = grid_turn_rad(lay, psi)
            ahead = psi if lay == "north" else torch.full((1,), math.pi / 2)
            masks[lay][j] = fov_wedge_mask(grid, ahead, half_fov_rad, g.min_ground_range_m)[0].bool()
            refs[lay][j] = _u8(warp_north_up(sat, g.satellite_mpp, grid, torch.zeros(1, 2), turn))[0]
            for shift in sorted({sh for la, sh in sets if la == lay}):
                if (lay, shift) in sets:
                    t = unit[j : j + 1, :2] * shift
                    queries[(lay, shift)][j] = _u8(warp_north_up(sat, g.satellite_mpp, grid, t, turn + dtheta))[0]
    return PairSet(refs, queries, masks, unit[:, 2].clone())


def _u8(images: torch.Tensor) -> torch.Tensor:
    return (images.clamp(0, 1) * 255).round().to(torch.uint8)


def gradient_features(images_u8: torch.Tensor) -> torch.Tensor:
    """(N, 3, S, S) uint8 -> (N, 6, S/4, S/4) pooled gradient features (float16)."""
    out = []
    for img in images_u8:
        gray = img.float().mean(0).numpy() / 255.0
        gx = cv2.Scharr(gray, cv2.CV_32F, 1, 0) / 16.0
        gy = -cv2.Scharr(gray, cv2.CV_32F, 0, 1) / 16.0  # rows grow southwards
        mag = np.hypot(gx, gy)
        stack = np.stack([gx, gy, (gx * gx - gy * gy) / (mag + 1e-3), 2 * gx * gy / (mag + 1e-3), mag, gray])
        out.append(F.avg_pool2d(torch.from_numpy(stack)[None], 4)[0].half())
    return torch.stack(out)


def extractor_features(images_u8: torch.Tensor, extractor: torch.nn.Module, batch: int = 16) -> torch.Tensor:
    """(N, 3, S, S) uint8 -> (N, C, S/4, S/4) features of the frozen extractor (float16)."""
    out = []
    with torch.no_grad():
        for i in range(0, len(images_u8), batch):
            feats, _ = extractor(images_u8[i : i + batch].float() / 255.0)
            out.append(feats.half())
    return torch.cat(out)


def cell_mask(mask: torch.Tensor) -> torch.Tensor:
    """(N, 1, S, S) pixel wedge -> (N, 1, S/4, S/4) fraction of each cell inside it."""
    return F.avg_pool2d(mask.float(), 4)


def log_spectrum(features: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> log(1 + |FFT|) per channel, zero frequency at the centre: invariant to a (circular) shift,
    turned with the content."""
    spectrum = torch.fft.fftshift(torch.fft.fft2(features.float()).abs(), dim=(-2, -1))
    return torch.log1p(spectrum)


def residual(query: torch.Tensor, reference: torch.Tensor, mask: torch.Tensor, kind: str) -> torch.Tensor:
    """Features (B, C, h, w), the wedge (B, 1, h, w) -> the regressor's input: the stage's own residuals
    (``localizer.model.rotation_residual``: paper, masked, concat), or ``spectrum``, the difference of the two
    sides' log power spectra within the wedge (a shift leaves them unchanged)."""
    if kind != "spectrum":
        return rotation_residual(query, mask, reference, kind)
    everywhere = torch.ones_like(mask)
    return unit_rms(log_spectrum(query * mask), everywhere) - unit_rms(log_spectrum(reference * mask), everywhere)


def histogram_baseline(pairs: PairSet, layout: str, shift: float, config: LocalizerConfig) -> np.ndarray:
    """The edge-orientation histogram's yaw (deg) for each pair: query within its (eroded) wedge, reference within
    50 m of the centre (``StructureHeadingConfig``'s defaults: 0.25-deg bins smoothed by 1 deg)."""
    out = []
    size = pairs.reference[layout].shape[-1]
    rows, cols = np.mgrid[0:size, 0:size]
    disc = np.hypot(cols - size / 2 + 0.5, rows - size / 2 + 0.5) < 50.0 / config.geometry.satellite_mpp
    for j in range(len(pairs.target)):
        q = pairs.query[(layout, shift)][j].float().mean(0).numpy() / 255.0
        r = pairs.reference[layout][j].float().mean(0).numpy() / 255.0
        used_q = cv2.erode(pairs.mask[layout][j, 0].numpy().astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
        hq = angle_histogram(*_degrees(edge_normals(q, used_q)), 0.25, 1.0)
        hr = angle_histogram(*_degrees(edge_normals(r, disc)), 0.25, 1.0)
        out.append(histogram_rotation_deg(hq, hr, config.prior.max_yaw_deg, 0.25))
    return np.asarray(out)


def _degrees(normals: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.degrees(normals[0]), normals[1]


def scores(error_deg: np.ndarray) -> dict[str, float]:
    e = np.abs(error_deg)
    return {"within_1": float((e <= 1).mean() * 100), "within_3": float((e <= 3).mean() * 100), "median": float(np.median(e))}


def feature_cache(pairs: PairSet, sets: set[tuple[str, float]], extractor: torch.nn.Module | None) -> dict:
    """The pairs' fixed features: pooled gradients (``extractor`` None) or the frozen extractor's; the query sets
    ``sets`` (layout, shift), their layouts' references and every layout's cell mask."""

    def feats(images: torch.Tensor) -> torch.Tensor:
        return gradient_features(images) if extractor is None else extractor_features(images, extractor)

    return {
        "ref": {lay: feats(pairs.reference[lay]) for lay in {lay for lay, _ in sets}},
        "query": {k: feats(pairs.query[k] * pairs.mask[k[0]]) for k in sets},
        "mask": {lay: cell_mask(m) for lay, m in pairs.mask.items()},
    }


def regressor_inputs(cache: dict, key: tuple[str, float], kind: str, chunk: int = 256) -> torch.Tensor:
    """The residuals (N, C', h, w) float16 of the cached query set ``key`` (layout, shift) against its layout's
    references."""
    lay = key[0]
    n = len(cache["mask"][lay])
    parts = [
        residual(
            cache["query"][key][i : i + chunk].float(), cache["ref"][lay][i : i + chunk].float(), cache["mask"][lay][i : i + chunk], kind
        )
        for i in range(0, n, chunk)
    ]
    return torch.cat([p.half() for p in parts])


def train_regressor(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    test_x: torch.Tensor,
    steps: int,
    batch: int,
    lr: float,
    seed: int,
    reg_config: PoseRegressorConfig,
) -> tuple[np.ndarray, float]:
    """Train the Swin regressor's yaw output on residuals (N, C, h, w) -> (held-out yaw in prior units, seconds)."""
    torch.manual_seed(seed)
    model = PoseRegressor(replace(reg_config, in_channels=train_x.shape[1]))
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    rng = np.random.default_rng(seed)
    start = time.time()
    model.train()
    for _ in range(steps):
        idx = torch.from_numpy(rng.integers(0, len(train_x), batch))
        pred = model(train_x[idx].float())[:, 2]
        loss = (pred - train_y[idx]).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    with torch.no_grad():
        pred = torch.cat([model(test_x[i : i + 64].float())[:, 2] for i in range(0, len(test_x), 64)])
    return pred.numpy(), time.time() - start


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--train", nargs="+", type=Path, required=True, help="training towns (their orthophotos and priors)")
    p.add_argument("--held-out", nargs="+", type=Path, required=True, help="towns the held-out pairs come from")
    p.add_argument("--checkpoint", type=Path, default=ROOT / "weights" / "cpu" / "checkpoint.pt")
    p.add_argument("--features", nargs="+", default=["gradients", "extractor"], choices=["gradients", "extractor"])
    p.add_argument(
        "--variants",
        nargs="+",
        default=["paper/20/north", "paper/0/north", "masked/20/north", "masked/0/north", "masked/20/aligned", "masked/0/aligned"],
    )
    p.add_argument("--pairs", type=int, default=2000)
    p.add_argument("--held-out-pairs", type=int, default=400)
    p.add_argument("--satellite-px", type=int, default=384, help="pair side in pixels (at the checkpoint's m/px)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=int, help="the regressor's attention window in tokens (default: the checkpoint's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--json", type=Path, help="also write the rows here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    ckpt = load_checkpoint(args.checkpoint)
    config = LocalizerConfig.from_dict(ckpt["config"])
    config = replace(config, geometry=replace(config.geometry, satellite_px=args.satellite_px))
    index = FrameIndex(open_datasets(args.train[:1], config.geometry), config.geometry, rotation_tile_px(config))
    s0 = index.sample(0, config.geometry)
    half_fov = math.atan(config.geometry.ground_size_wh[0] / 2 / float(s0.K[0, 0]))
    del index
    t0 = time.time()
    sets = {(v.split("/")[2], float(v.split("/")[1])) for v in args.variants}
    train_pairs = cut_pairs(args.train, config, args.pairs, args.seed, half_fov, sets)
    test_pairs = cut_pairs(
        args.held_out, config, args.held_out_pairs, args.seed + 1, half_fov, {(lay, s) for lay in LAYOUTS for s in SHIFTS} | sets
    )
    print(
        f"cut {args.pairs} + {args.held_out_pairs} pairs in {time.time() - t0:.0f} s (half FoV {math.degrees(half_fov):.1f} deg)",
        file=sys.stderr,
    )

    truth_deg = test_pairs.target.numpy() * config.prior.max_yaw_deg
    rows = [{"features": "-", "variant": "predict zero", **scores(truth_deg)}]
    for lay in LAYOUTS:
        for shift in SHIFTS:
            est = histogram_baseline(test_pairs, lay, shift, config)
            rows.append({"features": "-", "variant": f"edge histogram/{shift:g}/{lay}", **scores(est - truth_deg)})

    reg_config = config.regressor if args.window is None else replace(config.regressor, window_size=args.window)
    rotation = RotationEstimator(config)
    rotation.load_state_dict({k: v.float() for k, v in ckpt["rotation"].items()})
    rotation.eval()
    for kind in args.features:
        t0 = time.time()
        extractor = None if kind == "gradients" else rotation.extractor
        cache = {name: feature_cache(pairs, sets, extractor) for name, pairs in (("train", train_pairs), ("test", test_pairs))}
        print(f"{kind}: features in {time.time() - t0:.0f} s", file=sys.stderr)
        for variant in args.variants:
            res_kind, shift, lay = variant.split("/")
            key = (lay, float(shift))
            train_x, test_x = (regressor_inputs(cache[name], key, res_kind) for name in ("train", "test"))
            pred, secs = train_regressor(train_x, train_pairs.target, test_x, args.steps, args.batch, args.lr, args.seed, reg_config)
            row = {"features": kind, "variant": variant, **scores(pred * config.prior.max_yaw_deg - truth_deg), "train_s": secs}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)

    print(
        f"\n{args.pairs} training pairs from {len(args.train)} towns, {args.held_out_pairs} held-out pairs from {len(args.held_out)} others; "
        f"{args.steps} steps of {args.batch}; yaw within +-{config.prior.max_yaw_deg:g} deg\n"
    )
    print("| features | variant (residual / shift m / layout) | within 1 deg % | within 3 deg % | median deg |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['features']} | {r['variant']} | {r['within_1']:.1f} | {r['within_3']:.1f} | {r['median']:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
