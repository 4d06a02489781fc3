"""Confidence-weighted NCC for the B x B contrastive batch: FFT (ours) vs direct convolution vs OpenCV.

    python benchmarks/correlation.py [--batch 8 --channels 64 --size 128 --kernel 51 --repeats 3]

The paper's sizes by default: 128 x 128 satellite features, a 51 x 51 overhead kernel, 64 channels, B = 8
(64 maps). OpenCV's matchTemplate is run per channel and summed (what the tests use as the reference).
Prints seconds per batch and the speed-up of the FFT over each. The FFT is timed three times: with glibc's
default allocator settings (every large temporary page-faulted in afresh), with blocks up to 32 MB served from
the heap and reused (``localizer.allocator.keep_freed_memory``, what ``g2s refine`` applies), and with every
block reused (what ``g2s train`` applies); the other rows run after the last. A second table breaks the FFT
path's time into its operations (torch's profiler, self time per call): the transforms and the batched product
are the floor of this method; the layout copies between them are what keeps it from that floor.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch
from timing import best_of

from localizer.allocator import keep_freed_memory
from localizer.correlation import direct_weighted_ncc, weighted_ncc


def opencv_ncc(sat: np.ndarray, kernels: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """(B, C, H, W), (B, C, k, k), (B, 1, k, k) -> (B, B, h, w) by matchTemplate per channel."""
    b = sat.shape[0]
    out = None
    energy = (sat**2).sum(1)
    for g in range(b):
        knorm = np.linalg.norm(kernels[g])
        for s in range(b):
            num = sum(cv2.matchTemplate(sat[s, c], kernels[g, c], cv2.TM_CCORR) for c in range(sat.shape[1]))
            den = np.sqrt(np.maximum(cv2.matchTemplate(energy[s], masks[g, 0], cv2.TM_CCORR), 0)) * knorm + 1e-8
            if out is None:
                out = np.empty((b, b) + num.shape, np.float32)
            out[g, s] = num / den
    return out


OPERATION_GROUPS = {
    "aten::_fft_r2c": "forward FFTs (satellite, kernels, energy, masks)",
    "aten::_fft_c2r": "inverse FFTs",
    "aten::bmm": "batched product over channels",
    "aten::copy_": "layout copies (spectra to frequency-major, padding)",
    "aten::fill_": "layout copies (spectra to frequency-major, padding)",
}


def operation_breakdown(fn, repeats: int) -> list[tuple[str, float]]:
    """(group, seconds per call) of ``fn``'s operations, by torch's profiler (self CPU time)."""
    fn()
    with torch.profiler.profile() as prof:
        for _ in range(repeats):
            fn()
    totals: dict[str, float] = {}
    for event in prof.key_averages():
        group = OPERATION_GROUPS.get(event.key, "elementwise and the rest (energy, norms, division)")
        totals[group] = totals.get(group, 0.0) + event.self_cpu_time_total / 1e6 / repeats
    return sorted(totals.items(), key=lambda kv: -kv[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--channels", type=int, default=64)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--kernel", type=int, default=51)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    g = torch.Generator().manual_seed(0)
    sat = torch.randn(args.batch, args.channels, args.size, args.size, generator=g)
    mask = (torch.rand(args.batch, 1, args.kernel, args.kernel, generator=g) > 0.4).float()
    kernels = torch.randn(args.batch, args.channels, args.kernel, args.kernel, generator=g) * mask
    with torch.no_grad():
        fft = weighted_ncc(sat, kernels, mask)
        direct = direct_weighted_ncc(sat, kernels, mask)
        t_fft_default = best_of(lambda: weighted_ncc(sat, kernels, mask), args.repeats)
        tuned = keep_freed_memory()
        t_fft_heap32 = best_of(lambda: weighted_ncc(sat, kernels, mask), args.repeats, warm_up=True)
        keep_freed_memory(every_block=True)
        t_fft = best_of(lambda: weighted_ncc(sat, kernels, mask), args.repeats, warm_up=True)
        t_direct = best_of(lambda: direct_weighted_ncc(sat, kernels, mask), max(1, args.repeats // 3))
    s_np, k_np, m_np = sat.numpy(), kernels.numpy(), mask.numpy()
    ref = opencv_ncc(s_np, k_np, m_np)
    t_cv = best_of(lambda: opencv_ncc(s_np, k_np, m_np), max(1, args.repeats // 3))
    print(
        f"B={args.batch} ({args.batch**2} maps), C={args.channels}, satellite {args.size}x{args.size}, "
        f"kernel {args.kernel}x{args.kernel}, torch threads {torch.get_num_threads()}"
    )
    print(f"{'method':28} {'s per batch':>12} {'FFT speed-up':>13} {'max |diff| vs FFT':>18}")
    print(f"{'FFT, default malloc':28} {t_fft_default:12.4f} {t_fft_default / t_fft:13.1f} {0.0:18.2e}")
    print(
        f"{'FFT, blocks <= 32 MB reused':28} {t_fft_heap32:12.4f} {t_fft_heap32 / t_fft:13.1f} {0.0:18.2e}  (g2s refine; tuning took: {tuned})"
    )
    print(f"{'FFT, every block reused':28} {t_fft:12.4f} {1.0:13.1f} {0.0:18.2e}  (g2s train)")
    print(f"{'direct conv2d':28} {t_direct:12.4f} {t_direct / t_fft:13.1f} {float((direct - fft).abs().max()):18.2e}")
    print(f"{'OpenCV matchTemplate':28} {t_cv:12.4f} {t_cv / t_fft:13.1f} {float(np.abs(ref - fft.numpy()).max()):18.2e}")
    with torch.no_grad():
        parts = operation_breakdown(lambda: weighted_ncc(sat, kernels, mask), args.repeats)
    total = sum(t for _, t in parts)
    print(f"\nFFT path by operation (profiled, every block reused; the profiler adds its own overhead: {total:.4f} s in all)")
    print(f"{'operation':54} {'s per batch':>12} {'share':>7} {'direct / this':>14}")
    for name, t in parts:
        print(f"{name:54} {t:12.4f} {100 * t / total:6.1f}% {t_direct / t:14.1f}")
    floor = sum(t for name, t in parts if not name.startswith(("layout", "elementwise")))
    print(f"{'transforms and product alone (the floor)':54} {floor:12.4f} {100 * floor / total:6.1f}% {t_direct / floor:14.1f}")


if __name__ == "__main__":
    main()
