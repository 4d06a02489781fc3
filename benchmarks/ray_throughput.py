"""Registration throughput in one process against Ray workers, and what stays on the driver (docs/scaling.md).

    g2s synth --seed 301 --frames 50 --drives 2 --out /tmp/scaling/town
    python benchmarks/ray_throughput.py /tmp/scaling/town --workers 2 --out /tmp/scaling/runs

Refines every drive of the town three times into fresh folders: in this one process with torch's threads, in this
one process on one thread, and with the registrations on a local Ray cluster of ``--workers`` CPUs (one thread
each). Prints the registrations' wall time and frames per second each way (Ray's: the cluster's and the workers'
start-up included) with the CPU time a frame took (the main process's, or the workers'), and, per log, the
driver's steps after the registrations: the odometry (``--odometry``, KISS-ICP by default as in ``g2s refine``)
with the measurements, the factor graph, and the outputs.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import time
from pathlib import Path

import torch

from fusion.pipeline import ray_registration
from fusion.pipeline.refine import RefineConfig, RefinePipeline, log_names
from localizer.allocator import tune_from_environment


def _pipelines(logs: list[Path], ortho: Path, out: Path, config: RefineConfig, progress) -> list[RefinePipeline]:
    return [RefinePipeline(log, ortho, out / name, None, config, progress) for log, name in zip(logs, log_names(logs))]


def run(logs: list[Path], ortho: Path, out: Path, config: RefineConfig, workers: int) -> dict:
    """One refinement of ``logs`` with its steps timed: -> wall seconds of each (CPU seconds of the registrations)."""
    marks: dict[str, tuple[float, float]] = {}

    def progress(step: str, done: int, total: int) -> None:
        if step in ("register", ray_registration.PROGRESS_STEP) and done == total:
            marks[step] = (time.perf_counter(), time.process_time())

    pipelines = _pipelines(logs, ortho, out, config, progress)
    seconds: dict = {"register": 0.0, "register_cpu": 0.0, "odometry_and_rest": [], "fuse": [], "finish": []}
    t = time.perf_counter()
    localizer = None
    for p in pipelines:  # as refine_logs does: the model loaded once
        p.open(localizer)
        localizer = p.inputs.localizer
    seconds["open"] = time.perf_counter() - t
    ray_pass = ray_registration.register_ahead(pipelines, workers, None, progress)
    if ray_pass is not None:
        seconds["register"], seconds["register_cpu"] = ray_pass.seconds, ray_pass.worker_cpu_s
    for p in pipelines:
        t, cpu = time.perf_counter(), time.process_time()
        p.prepare()  # registrations (in this process, or read from the cache), measurements, odometry
        if ray_pass is None:
            seconds["register"] += marks["register"][0] - t
            seconds["register_cpu"] += marks["register"][1] - cpu
            seconds["odometry_and_rest"].append(time.perf_counter() - marks["register"][0])
        else:
            seconds["odometry_and_rest"].append(time.perf_counter() - t)
        t = time.perf_counter()
        p._fuse()
        seconds["fuse"].append(time.perf_counter() - t)
        t = time.perf_counter()
        p.finish()
        seconds["finish"].append(time.perf_counter() - t)
    seconds["frames"] = sum(len(p.inputs.keyframes) for p in pipelines)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("town", type=Path, help="a g2s synth folder (its raw/ drives and map/orthophoto.tif)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--odometry", default="kiss-icp")
    parser.add_argument("--out", type=Path, required=True, help="a scratch folder (its one/, one_thread/ and ray/ are replaced)")
    args = parser.parse_args()
    tune_from_environment()  # the allocator tuning the g2s command applies (and each Ray worker)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")  # as the g2s command logs
    logs = sorted(args.town.glob("raw/*/*_sync"))
    ortho = args.town / "map" / "orthophoto.tif"
    config = RefineConfig(odometry=args.odometry)
    threads = torch.get_num_threads()
    modes = ((f"one process, {threads} threads", "one", 1, threads), ("one process, 1 thread", "one_thread", 1, 1))
    modes += ((f"ray, {args.workers} workers (1 thread each)", "ray", args.workers, threads),)
    rows = {}
    for name, folder, workers, torch_threads in modes:
        shutil.rmtree(args.out / folder, ignore_errors=True)
        torch.set_num_threads(torch_threads)
        rows[name] = run(logs, ortho, args.out / folder, config, workers)
    torch.set_num_threads(threads)
    print(f"{len(logs)} logs, {rows[modes[0][0]]['frames']} keyframes, odometry {args.odometry}; load average {os.getloadavg()[0]:.2f}")
    for name, s in rows.items():
        n = s["frames"]
        print(
            f"{name}: registrations {s['register']:.1f} s wall = {n / s['register']:.2f} frames/s "
            f"({'Ray start-up included; ' if 'ray' in name else ''}CPU {1000 * s['register_cpu'] / n:.0f} ms a frame)"
        )
    for name, s in rows.items():
        print(
            f"{name}: driver per log: open {s['open'] / len(logs):.1f} s, odometry and measurements "
            + ", ".join(f"{v:.1f}" for v in s["odometry_and_rest"])
            + " s, graph "
            + ", ".join(f"{v:.2f}" for v in s["fuse"])
            + " s, outputs "
            + ", ".join(f"{v:.1f}" for v in s["finish"])
            + " s"
        )


if __name__ == "__main__":
    main()
