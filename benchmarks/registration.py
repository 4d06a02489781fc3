"""Per-frame registration, broken into its parts, beside the network's arithmetic and this machine's throughput.

    python benchmarks/registration.py [--presets cpu shipped paper] [--repeats 3] [--town TOWN [--town-every K]]

For each preset (``cpu``: the small encoder at 512x128 / 256 px; ``shipped``: the weights under weights/cpu;
``paper``: VGG16 at 1024x256 / 512 px) it times, on random inputs of the right size (best of ``--repeats``):
the rotation stage (its extractor on ground and satellite, the regressor), the translation stage's ground
features, satellite features, projection, correlation, sub-cell peak and the measurement's covariance; it
counts the convolutions' floating-point operations (multiply-add = 2) and measures a 3x3 convolution's
throughput through torch, so each extractor's time can be read against the machine's limit.

Then, for each preset but ``paper``, a drive log (``--drive-frames`` frames a metre apart over a random
GeoTIFF map): ``Localizer.register`` per pair (each frame's tile through the extractors) against the same
with the satellite features computed once per map area (``Localizer.area_features``, block computations
included), side by side. The random map and images are no town: the edge alignment is rarely trusted on them.

With ``--town`` (a folder from ``g2s synth``), the shipped weights register every K-th frame of its drive as
``g2s refine`` does, whole (tiles cut from the map at the GPS prior): the figure a user sees per frame.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from timing import best_of

import localizer.registration as registration_module
from fusion.measurement import MeasurementRules, measurement_from_registration
from localizer.allocator import keep_freed_memory
from localizer.checkpoint import SHIPPED_WEIGHTS
from localizer.config import HEADINGS_FROM_TILE_PIXELS, LocalizerConfig, cpu_config, paper_config
from localizer.correlation import subpixel_peak
from localizer.data import open_datasets
from localizer.edge_alignment import SWEEPS, heading_within_prior_rad, resample_tile
from localizer.inference import to_inference_form
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.registration import Localizer, Registration
from localizer.structure_heading import structure_heading_rad
from sequences.drive_log import Frame
from sequences.geometry import PlanarPose
from sequences.geotiff import write_geotiff
from sequences.local_frame import LocalFrame
from sequences.satellite_map import GeoTiffMap

NOT_IN_TOTAL = " (fallback; not in the total)"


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


def real_dft_flops(rows: int, cols: int) -> float:
    """Floating-point operations of one real 2-D DFT of this size, the usual model: 2.5 N log2 N (half a complex one)."""
    n = rows * cols
    return 2.5 * n * math.log2(n)


def correlation_floor(align, seconds: float, repeats: int) -> str:
    """The edge alignment's correlations against the machine's DFT: each OpenCV ``matchTemplate`` call of one
    ``align()`` recorded, counted as three real DFTs (image, template, inverse) at the image's optimal DFT size and
    a complex product, and timed at that rate through ``cv2.dft`` on the commonest size. A floor by arithmetic only:
    OpenCV tiles large images into smaller DFTs, which this model does not see."""
    import cv2

    calls: list[tuple[int, int]] = []
    real = cv2.matchTemplate

    def recording(image, template, method):
        calls.append(image.shape[:2])
        return real(image, template, method)

    cv2.matchTemplate = recording
    try:
        align()
    finally:
        cv2.matchTemplate = real
    sizes = [(cv2.getOptimalDFTSize(r), cv2.getOptimalDFTSize(c)) for r, c in calls]
    flops = sum(3 * real_dft_flops(r, c) + 3 * r * c for r, c in sizes)  # 3 DFTs, the product (6 flops per complex bin)
    commonest = max(set(sizes), key=sizes.count)
    x = np.random.default_rng(0).random(commonest).astype(np.float32)
    dft_gflops = real_dft_flops(*commonest) / best_of(lambda: cv2.dft(x), repeats, warm_up=True) / 1e9
    floor = flops / (dft_gflops * 1e9)
    return (
        f"edge alignment's correlations: {len(calls)} matchTemplate calls, {flops / 1e9:.2f} GFLOP as DFTs; cv2.dft of "
        f"{commonest[0]}x{commonest[1]} runs at {dft_gflops:.1f} GFLOP/s here, so their floor is {1e3 * floor:.1f} ms "
        f"of the alignment's {1e3 * seconds:.1f} ms ({floor / seconds:.0%})"
    )


def machine_conv_gflops(repeats: int) -> float:
    x = torch.randn(1, 64, 256, 256)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False)
    with torch.no_grad():
        t = best_of(lambda: conv(x), repeats, warm_up=True)
    return 2.0 * 64 * 9 * 64 * 256 * 256 / t / 1e9


def bench(
    name: str, config: LocalizerConfig, weights: Path | None, repeats: int, peak_gflops: float
) -> list[tuple[str, float, float | None]]:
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
        if config.heading == "regressor":  # otherwise a registration does not run the rotation stage
            rows.append(
                (
                    "rotation stage (extractor x2 + regressor)",
                    best_of(lambda: rot.forward_ground(ground, K, T, hb, yaw, sat), repeats, warm_up=True),
                    conv_flops(rot.extractor, ground) + conv_flops(rot.extractor, sat),
                )
            )
        # The extractors as a registration runs them (localizer.inference: BatchNorm folded in, channels-last),
        # and beside them as trained (not in the total).
        fast = copy.deepcopy(tr)
        to_inference_form(fast, ("ground_extractor", "satellite_extractor"))
        ground_flops, sat_flops = conv_flops(tr.ground_extractor, ground), conv_flops(tr.satellite_extractor, sat)
        for label, model, suffix in ((" (inference form)", fast, ""), (", as trained (BatchNorm apart)", tr, NOT_IN_TOTAL)):
            rows.append(
                (
                    f"ground features{label}{suffix}",
                    best_of(lambda m=model: m.ground_extractor(ground), repeats, warm_up=True),
                    ground_flops,
                )
            )
            rows.append(
                (f"satellite features{label}{suffix}", best_of(lambda m=model: m.satellite_features(sat), repeats, warm_up=True), sat_flops)
            )
        tr = fast
        feats, conf = tr.ground_extractor(ground)
        sat_feats = tr.satellite_features(sat)
        rows.append(
            (
                "projection (homography, grid_sample)",
                best_of(lambda: tr.kernels_from_features(feats, conf, (h, w), K, T, hb, yaw), repeats, warm_up=True),
                None,
            )
        )
        kernels, mask, _, _ = tr.kernels_from_features(feats, conf, (h, w), K, T, hb, yaw)
        rows.append(
            ("correlation (FFT weighted NCC)", best_of(lambda: tr.similarity(kernels, mask, sat_feats), repeats, warm_up=True), None)
        )
        sim = tr.similarity(kernels, mask, sat_feats)[0, 0]
        rows.append(("sub-cell peak", best_of(lambda: subpixel_peak(sim), repeats, warm_up=True), None))
    if config.heading in HEADINGS_FROM_TILE_PIXELS:  # a no-learning heading replaces the regressor's (numpy and OpenCV)
        image_u8 = (ground[0].permute(1, 2, 0) * 255).to(torch.uint8).numpy()
        tile_u8 = (sat[0].permute(1, 2, 0) * 255).to(torch.uint8).numpy()
        # With the prior sweep the histogram heading is only the fallback, computed where the alignment fails.
        fallback_only = config.heading == "edges" and config.edge_alignment.sweep == "prior"
        rows.append(
            (
                f"structure heading (edge orientations){NOT_IN_TOTAL if fallback_only else ''}",
                best_of(
                    lambda: structure_heading_rad(
                        image_u8,
                        K[0].numpy(),
                        T[0].numpy(),
                        0.93,
                        0.3,
                        tile_u8,
                        g.satellite_mpp,
                        config.prior.max_yaw_deg,
                        config.structure_heading,
                    ),
                    repeats,
                    warm_up=True,
                ),
                None,
            )
        )
    floor_notes: list[str] = []
    if config.heading == "edges":  # the sweep of dense edge alignments (its acceptance does not change the work)
        ea = config.edge_alignment
        crop = resample_tile(tile_u8, g.satellite_mpp, ea.tile_px, ea.grid_mpp)

        def sweep_seconds(swept) -> float:
            return best_of(
                lambda: heading_within_prior_rad(
                    image_u8, K[0].numpy(), T[0].numpy(), 0.93, 0.3, 0.3, crop, config.prior.max_yaw_deg, swept
                ),
                repeats,
                warm_up=True,
            )

        # Side by side: the config's sweep (in the total), the other sweep, the weights-12 sweep (coarse steps of
        # 1 deg, the fine sweep searching every translation) and the weights-11 sweep (its coarse sweep on the fine cells too).
        fine_search = "every translation" if ea.fine_search_m is None else f"+-{ea.fine_search_m:g} m about {ea.fine_peaks}"
        coarse = f"coarse cells {ea.coarse_grid_mpp or ea.grid_mpp} m by {ea.coarse_step_deg:g} deg, {ea.coarse_halvings} halvings"
        own = f"{ea.sweep}, {coarse}, fine steps {ea.step_deg} deg searching {fine_search}"
        own_seconds = sweep_seconds(ea)
        rows.append((f"edge alignment ({own})", own_seconds, None))
        other = next(s for s in SWEEPS if s != ea.sweep)
        rows.append((f"edge alignment, sweep {other}{NOT_IN_TOTAL}", sweep_seconds(dataclasses.replace(ea, sweep=other)), None))
        w12 = dataclasses.replace(ea, fine_search_m=None, coarse_step_deg=1.0, coarse_halvings=0)
        if w12 != ea:
            label = "coarse steps 1 deg, the fine sweep searching every translation"
            rows.append((f"edge alignment, weights 12's ({label}){NOT_IN_TOTAL}", sweep_seconds(w12), None))
        w11 = dataclasses.replace(w12, coarse_grid_mpp=None, step_deg=0.25)
        rows.append(
            (f"edge alignment, weights 11's (coarse cells {w11.grid_mpp} m, fine steps 0.25 deg){NOT_IN_TOTAL}", sweep_seconds(w11), None)
        )
        floor_notes.append(
            correlation_floor(
                lambda: heading_within_prior_rad(image_u8, K[0].numpy(), T[0].numpy(), 0.93, 0.3, 0.3, crop, config.prior.max_yaw_deg, ea),
                own_seconds,
                repeats,
            )
        )
    pose = PlanarPose(0.0, 0.0, 0.3)
    reg = Registration(0, sim.numpy(), tr.grid, (0.0, 0.0), pose, 0.3, pose, pose)
    rows.append(
        (
            "measurement covariance",
            best_of(lambda: measurement_from_registration(reg, 0.0, MeasurementRules()), repeats, warm_up=True),
            None,
        )
    )
    total = sum(t for part, t, _ in rows if not part.endswith(NOT_IN_TOTAL))
    print(f"\n== {name}: ground {w}x{h}, satellite {g.satellite_px} px, encoder {config.translation_features.backbone}")
    width = max(42, *(len(part) for part, _, _ in rows))
    print(f"{'part':{width}} {'ms':>9} {'share':>7} {'GFLOP':>8} {'GFLOP/s':>8} {'of peak':>8}")
    for part, t, flops in rows:
        extra = f"{flops / 1e9:8.2f} {flops / t / 1e9:8.1f} {flops / t / 1e9 / peak_gflops:7.0%}" if flops else f"{'':8} {'':8} {'':8}"
        print(f"{part:{width}} {1e3 * t:9.1f} {t / total:7.1%} {extra}")
    beyond = sum(
        t
        for part, t, _ in rows
        if not part.startswith(("ground features", "satellite features", "rotation")) and not part.endswith(NOT_IN_TOTAL)
    )
    print(f"{'total per frame':{width}} {1e3 * total:9.1f}")
    print(f"beyond the feature extractors: {beyond / total:.1%} of the frame (target <= 15 %)")
    for note in floor_notes:
        print(note)
    return rows


def drive_log_cost(name: str, localizer: Localizer, frames: int) -> tuple[float, float]:
    """Seconds per frame over a drive: per pair, and with satellite features once per map area."""
    g = localizer.config.geometry
    frame_ll = LocalFrame(48.0, 9.0)  # UTM zone 32N
    origin = frame_ll.transformer_to(32632).transform(0.0, 0.0)  # the local origin in UTM metres
    side = int(2 * (frames + 200) / g.satellite_mpp)
    rng = np.random.default_rng(0)
    tmp = tempfile.TemporaryDirectory()  # read lazily by the map: kept until the drive is done
    path = write_geotiff(
        Path(tmp.name) / "map.tif",
        rng.integers(0, 255, (side, side, 3), dtype=np.uint8),
        32632,
        (origin[0] - side * g.satellite_mpp / 2, origin[1] + side * g.satellite_mpp / 2),
        g.satellite_mpp,
    )
    satellite = GeoTiffMap(path, frame_ll)
    w, h = g.ground_size_wh
    fx = w / 2 / np.tan(np.radians(41))
    K = np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]])
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0.72], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    drive = []
    for k in range(frames):  # a metre apart, gently curving
        yaw = 0.4 * math.sin(k / 40)
        drive.append(
            Frame(
                k,
                0.1 * k,
                rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
                K,
                T,
                1.65,
                PlanarPose(k - frames / 2, 10 * math.sin(k / 40), yaw),
                None,
            )
        )
    localizer.register(drive[0], satellite.cut_tile((drive[0].prior.x_m, drive[0].prior.y_m), g.satellite_px, g.satellite_mpp))
    # The two modes frame by frame in turn, so that the machine's drift during the run falls on both alike; the
    # per-area mode's blocks are computed as the drive reaches them, inside its own timings.
    per_pair = per_area = 0.0
    start = time.perf_counter()
    area = localizer.area_features(satellite)
    per_area += time.perf_counter() - start
    for f in drive:
        start = time.perf_counter()
        tile = satellite.cut_tile((f.prior.x_m, f.prior.y_m), g.satellite_px, g.satellite_mpp)
        localizer.register(f, tile, detail_tile=localizer.detail_tile(satellite, tile))
        middle = time.perf_counter()
        features = area.tile((f.prior.x_m, f.prior.y_m), rotation=localizer.config.heading == "regressor")
        # The no-learning headings read the tile's pixels: cut at the features' lattice point, as g2s refine does.
        tile = (
            satellite.cut_tile(features.centre_en, g.satellite_px, g.satellite_mpp)
            if localizer.config.heading in HEADINGS_FROM_TILE_PIXELS
            else None
        )
        localizer.register(f, tile, features=features, detail_tile=None if tile is None else localizer.detail_tile(satellite, tile))
        per_pair += middle - start
        per_area += time.perf_counter() - middle
    per_pair, per_area = per_pair / frames, per_area / frames
    print(
        f"\n== {name}: a drive log of {frames} frames a metre apart (satellite features once per map area: "
        f"{area.blocks_computed} blocks of {area.block_side_m:.0f} m)"
    )
    print(f"{'mode':52} {'ms per frame':>12} {'of per pair':>12}")
    print(f"{'per pair (each tile through the extractors)':52} {1e3 * per_pair:12.1f} {1.0:12.0%}")
    print(f"{'satellite features once per map area':52} {1e3 * per_area:12.1f} {per_area / per_pair:12.0%}")
    print(f"per-area cost {per_area / per_pair:.0%} of the per-pair cost (target <= 60 %)")
    tmp.cleanup()
    return per_pair, per_area


def town_cost(localizer: Localizer, town: Path, every: int) -> None:
    """Whole registrations of a synthetic town's drive (``g2s synth``): every ``every``-th frame, its tile and the
    alignment's crop cut at its GPS prior as ``g2s refine`` cuts them; then the same frames again with the parts
    timed, summed over the drive."""
    g = localizer.config.geometry
    item = open_datasets([town], g, prior="file")[0]
    frames = [item.log[i] for i in range(0, len(item.log), every)]
    parts: dict[str, float] = {}

    def timed(name: str, fn):
        def run(*args, **kwargs):
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            parts[name] = parts.get(name, 0.0) + time.perf_counter() - start
            return out

        return run

    def register_all(cut) -> float:
        start = time.perf_counter()
        for frame in frames:
            p = frame.prior
            tile = cut((p.x_m, p.y_m), g.satellite_px, g.satellite_mpp)
            localizer.register(frame, tile, detail_tile=localizer.detail_tile(item.satellite, tile))
        return time.perf_counter() - start

    register_all(item.satellite.cut_tile)  # warm-up
    whole = register_all(item.satellite.cut_tile)
    real = (registration_module.heading_within_prior_rad, localizer._similarity_at, localizer.translation.satellite_features)
    registration_module.heading_within_prior_rad = timed("edge alignment", real[0])
    localizer._similarity_at = timed("projection, correlation", real[1])
    localizer.translation.satellite_features = timed("satellite features", real[2])
    try:
        with_parts = register_all(timed("the tile and the alignment's crop cut from the map", item.satellite.cut_tile))
    finally:
        registration_module.heading_within_prior_rad, localizer._similarity_at, localizer.translation.satellite_features = real
    n = len(frames)
    print(f"\n== {town.name}: whole registrations of {n} frames (every {every}th, at the GPS prior)")
    print(f"{'part':60} {'ms a frame':>10}")
    print(f"{'registration (Localizer.register and the tiles cut for it)':60} {1e3 * whole / n:10.1f}")
    for name, t in parts.items():
        print(f"  {name:58} {1e3 * t / n:10.1f}")
    print(f"  {'ground features and the rest (second pass, less its parts)':58} {1e3 * (with_parts - sum(parts.values())) / n:10.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["cpu", "shipped", "paper"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--drive-frames", type=int, default=100, help="frames of the drive-log comparison (0: skip it)")
    parser.add_argument("--default-malloc", action="store_true", help="leave glibc's allocator as it is (g2s tunes it)")
    parser.add_argument("--town", type=Path, default=None, help="a town from g2s synth: whole registrations of its drive (shipped)")
    parser.add_argument("--town-every", type=int, default=5, help="every k-th frame of --town")
    args = parser.parse_args()
    if not args.default_malloc:
        keep_freed_memory()  # as the g2s command does (localizer.allocator)
    if args.threads:
        torch.set_num_threads(args.threads)
    peak = machine_conv_gflops(args.repeats)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; 3x3 convolution (64 -> 64 channels, 256x256): {peak:.0f} GFLOP/s")
    for name in args.presets:
        if name == "cpu":
            bench(name, cpu_config(), None, args.repeats, peak)
            if args.drive_frames:
                torch.manual_seed(0)
                drive_log_cost(
                    name, Localizer(cpu_config(), RotationEstimator(cpu_config()), TranslationEstimator(cpu_config())), args.drive_frames
                )
        elif name == "paper":
            bench(name, paper_config(), None, args.repeats, peak)
        elif name == "shipped":
            if not (SHIPPED_WEIGHTS / "checkpoint.pt").is_file():
                print("\n== shipped: no weights under weights/cpu")
                continue
            config = LocalizerConfig.from_dict(torch.load(SHIPPED_WEIGHTS / "checkpoint.pt", weights_only=True)["config"])
            bench(name, config, SHIPPED_WEIGHTS, args.repeats, peak)
            if args.drive_frames:
                drive_log_cost(name, Localizer.from_checkpoint(SHIPPED_WEIGHTS), args.drive_frames)
            if args.town is not None:
                town_cost(Localizer.from_checkpoint(SHIPPED_WEIGHTS), args.town, args.town_every)


if __name__ == "__main__":
    main()
