"""``g2s train rotation|translation``: the two training stages, resumable, seeded, DDP-ready.

Rotation (self-supervised): pseudo pairs cut from the satellite map around each frame's *prior*, the query
masked to the camera's wedge at the prior heading; L1 on the pose. Translation (weakly supervised): the
rotation estimator frozen; batches of frames whose priors lie at least 60 m apart; each ground image's own
tile (centred on its noisy prior, or, with ``training.tile_offset_m``, up to that far from it as a deployment
prior would be) is its positive, the others' tiles its negatives. Neither stage reads a
ground-truth pose: samples are built with ``with_ground_truth=False``.

The schedule (which frames form step s's batch, which random poses its pairs get) is a pure function of
the seed and s, so a run resumed from a checkpoint continues exactly as if it had not stopped. Under
``torchrun`` with W processes each rank takes its own batches of every step (its shard of the schedule) and
DistributedDataParallel averages the gradients; rank 0 alone writes. ``accumulate_batches = k`` averages the
gradients of k batches per step in one process; a step of W processes with k batches each takes the same W*k
batches of the schedule however they are split, and BatchNorm's running statistics are averaged the same way
(``_RunningStats``), so one process with k = 2 trains what two processes with k = 1 train.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.distributed as dist

from localizer.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from localizer.config import HEADINGS_FROM_TILE_PIXELS, LocalizerConfig
from localizer.correlation import CorrelationGrid
from localizer.data import FrameIndex, Sample, collate, draw_separated_batches, open_datasets, open_split
from localizer.edge_alignment import edge_alignment_batch
from localizer.losses import rotation_l1_loss, translation_loss
from localizer.model import RotationEstimator, TranslationEstimator
from localizer.projection import OverheadGrid
from localizer.rotation_pairs import make_pseudo_pairs
from localizer.structure_heading import structure_heading_batch
from sequences.files import atomic_write_text
from sequences.kitti_raw import NOISY_OXTS, find_drives

log = logging.getLogger(__name__)
Stage = Literal["rotation", "translation"]
Progress = Callable[[str, int, int], None]
CONFIG_NAME = "config.json"


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    losses: list[float]


def _world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _maybe_init_distributed() -> bool:
    """Join the process group torchrun describes, if any and not joined yet: -> whether this call joined it."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
        return True
    return False


#: Training fields that may change when a run is resumed: they say how long to go on, not what is trained.
RESUMABLE_FIELDS = ("steps", "checkpoint_every")


def _run_identity(run: dict) -> dict:
    identity = json.loads(json.dumps(run))
    for name in RESUMABLE_FIELDS:
        identity["config"]["training"].pop(name, None)
    return identity


def _prepare_run_dir(out: Path, stage: Stage, config: LocalizerConfig, extra: dict) -> dict | None:
    """Write the effective config, or check it against the one there; return the checkpoint to resume, if any.

    A run resumes under the same config, except that it may be given more steps (or another checkpoint period).
    """
    out = Path(out)
    wanted = json.loads(json.dumps({"stage": stage, "config": config.to_dict(), **extra}))  # as JSON reads it back
    path = out / CONFIG_NAME
    if path.is_file():
        existing = json.loads(path.read_text())
        if _run_identity(existing) != _run_identity(wanted):
            raise ValueError(f"{out}: holds a run with a different config; resume it with the same one or pick a new --out")
    if _world()[0] == 0 and (not path.is_file() or json.loads(path.read_text()) != wanted):
        atomic_write_text(path, json.dumps(wanted, indent=2) + "\n")
    ckpt = out / CHECKPOINT_NAME
    return load_checkpoint(ckpt) if ckpt.is_file() else None


def _rotation_batches(n_frames: int, batch: int, seed: int, epoch: int) -> list[list[int]]:
    order = np.random.default_rng([seed, epoch]).permutation(n_frames)
    return [order[i : i + batch].tolist() for i in range(0, n_frames - batch + 1, batch)]


def _translation_batches(index: FrameIndex, config: LocalizerConfig, epoch: int) -> list[list[int]]:
    t = config.training
    rng = np.random.default_rng([t.seed, epoch])
    return draw_separated_batches(index.positions, t.batch_size, t.min_negative_distance_m, rng, index.areas)


def _batch_at(global_batch: int, make_epoch: Callable[[int], list[list[int]]], cache: dict) -> list[int]:
    """The ``global_batch``-th batch of the schedule (epoch after epoch)."""
    epoch = 0
    while True:
        if epoch not in cache:
            cache[epoch] = make_epoch(epoch)
            if not cache[epoch]:
                raise ValueError("no training batch can be formed (too few frames, or frames too close together)")
        if global_batch < len(cache[epoch]):
            return cache[epoch][global_batch]
        global_batch -= len(cache[epoch])
        epoch += 1


def _wrap_ddp(model: torch.nn.Module) -> torch.nn.Module:
    if _world()[1] > 1:
        # Buffers are not broadcast from rank 0: _RunningStats averages every rank's BatchNorm statistics instead.
        return torch.nn.parallel.DistributedDataParallel(model, broadcast_buffers=False)
    return model


class _RunningStats:
    """BatchNorm running statistics of a step as the mean of each of its batches' updates from the same start.

    A step's batches may be split between processes (torchrun) and micro-batches (``accumulate_batches``); this
    makes the statistics, like the averaged gradient, the same however they are split.
    """

    def __init__(self, module: torch.nn.Module) -> None:
        self.norms = [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm) and m.track_running_stats]

    def snapshot(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        return [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone()) for m in self.norms]

    def restore(self, snap: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> None:
        for m, (mean, var, count) in zip(self.norms, snap):
            m.running_mean.copy_(mean)
            m.running_var.copy_(var)
            m.num_batches_tracked.copy_(count)

    def set_mean_of(self, snaps: list[list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]]) -> None:
        world = _world()[1]
        for j, m in enumerate(self.norms):
            for k, buffer in ((0, m.running_mean), (1, m.running_var)):
                buffer.copy_(torch.stack([snap[j][k] for snap in snaps]).mean(dim=0))
                if world > 1:
                    dist.all_reduce(buffer)
                    buffer.div_(world)
            m.num_batches_tracked.copy_(snaps[-1][j][2])


def _mean_over_ranks(value: float) -> float:
    if _world()[1] == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t[0]) / _world()[1]


#: How each training prior mode reads the logs' own priors: the label itself, or (per sample) the GPS-like positions
#: that keep a batch's frames apart.
_READER_PRIOR = {"file": "file", "uniform-fixed": "uniform", "uniform-per-sample": "gps"}


def training_prior(config: LocalizerConfig, data: list[Path]) -> str:
    """The training prior mode ``config.training.prior_source`` names for ``data`` ("auto": ``file`` where the first
    folder's drives hold ``oxts_noisy/``, else ``uniform-per-sample``), checked against the config."""
    t = config.training
    mode = t.prior_source
    if mode == "auto":
        first = find_drives(Path(data[0]) / "raw" if (Path(data[0]) / "raw").is_dir() else Path(data[0]))
        mode = "file" if first and (first[0] / NOISY_OXTS).is_dir() else "uniform-per-sample"
    if mode == "uniform-per-sample" and (t.tile_offset_m or t.tile_offset_yaw_deg or t.lambda_weight):
        raise ValueError(
            "training prior uniform-per-sample: each sample's tile is centred on a prior drawn anew within "
            f"+-{config.prior.max_shift_m:g} m / +-{config.prior.max_yaw_deg:g} deg, and that prior is its label; set "
            "training.tile_offset_m, tile_offset_yaw_deg and lambda_weight to 0, or train with --prior file"
        )
    return mode


def _training_index(config: LocalizerConfig, data: list[Path], split: Path | None, mode: str, tile_px: int) -> FrameIndex:
    g = config.geometry
    if split is None:
        return FrameIndex(open_datasets([Path(d) for d in data], g, prior=_READER_PRIOR[mode]), g, tile_px)
    if len(data) != 1:
        raise ValueError(f"--split names the frames of one KITTI root; {len(data)} --data folders given")
    selection = open_split(Path(data[0]), split, g, prior=_READER_PRIOR[mode])
    log.info("%s", selection.describe())
    return FrameIndex(selection.items, g, tile_px, frames=[(k, i) for k, i, _ in selection.entries])


def sample_prior_offsets(n: int, seed: int, slot: int) -> np.ndarray:
    """(n, 3) offsets in [-1, 1] (along, across, yaw; in units of the prior's range) of batch ``slot``'s samples under
    ``uniform-per-sample``: a pure function of the seed and the slot, so a resumed run draws the same."""
    return np.random.default_rng([seed, slot, 31]).uniform(-1.0, 1.0, (n, 3))


def train(
    stage: Stage,
    data: list[Path],
    out: Path,
    config: LocalizerConfig,
    rotation_run: Path | None = None,
    progress: Progress | None = None,
    split: Path | None = None,
) -> TrainResult:
    """Train one stage into ``out`` (resuming what is there); returns the run folder and the loss history.

    ``split``: only the frames a cross-view split file lists (``data`` is then one KITTI root)."""
    if config.training.accumulate_batches < 1:
        raise ValueError(f"training.accumulate_batches must be >= 1, got {config.training.accumulate_batches}")
    mode = training_prior(config, data)
    joined = _maybe_init_distributed()
    try:
        return _train_in_group(stage, data, out, config, rotation_run, progress, split, mode)
    finally:
        if joined:  # the group's threads stopped before the process ends (left running, they may abort it at exit)
            dist.destroy_process_group()


def _train_in_group(
    stage: Stage,
    data: list[Path],
    out: Path,
    config: LocalizerConfig,
    rotation_run: Path | None,
    progress: Progress | None,
    split: Path | None,
    mode: str,
) -> TrainResult:
    """:func:`train`'s work, on this process's rank of the process group (or alone)."""
    rank, _ = _world()
    torch.manual_seed(config.training.seed)
    extra = {"data": [str(Path(d)) for d in data], "prior": mode}
    if split is not None:
        extra["split"] = str(Path(split))
    if stage == "translation":
        if rotation_run is None:
            raise ValueError("the translation stage needs a trained rotation stage (--rotation RUN)")
        extra["rotation_run"] = str(Path(rotation_run))
    tile_px = rotation_tile_px(config) if stage == "rotation" else translation_coverage_px(config)
    index = _training_index(config, data, split, mode, tile_px)
    if len(index) == 0:
        raise ValueError(f"no frame of {[str(d) for d in data]} has a {tile_px}-px tile inside its map")
    resume = _prepare_run_dir(out, stage, config, extra)
    per_sample = mode == "uniform-per-sample"

    rotation = RotationEstimator(config)
    translation = TranslationEstimator(config) if stage == "translation" else None
    if stage == "translation":
        rotation_ckpt = load_checkpoint(Path(rotation_run))
        _check_same_rotation_stage(config, LocalizerConfig.from_dict(rotation_ckpt["config"]), Path(rotation_run))
        rotation.load_state_dict(rotation_ckpt["rotation"])
        rotation.eval().requires_grad_(False)
    trained = rotation if stage == "rotation" else translation
    model = _wrap_ddp(trained)
    optimizer = torch.optim.Adam(trained.parameters(), lr=config.training.learning_rate)
    losses: list[float] = []
    start = 0
    if resume is not None:
        trained.load_state_dict(resume[stage])
        optimizer.load_state_dict(resume["optimizer"])
        losses = list(resume["losses"])
        start = int(resume["step"])
    cache: dict = {}
    t = config.training
    _, world = _world()
    k = t.accumulate_batches
    stats = _RunningStats(trained)
    if stage == "rotation":

        def make_epoch(e: int) -> list[list[int]]:
            return _rotation_batches(len(index), t.batch_size, t.seed, e)
    else:

        def make_epoch(e: int) -> list[list[int]]:
            return _translation_batches(index, config, e)

    for step in range(start, t.steps):
        # Step s takes batches s*W*k ... s*W*k + W*k - 1 of the schedule: rank r the k from (s*W + r)*k.
        optimizer.zero_grad(set_to_none=True)
        before, after, step_loss = stats.snapshot(), [], 0.0
        for micro in range(k):
            slot = (step * world + rank) * k + micro
            if micro:
                stats.restore(before)
            batch = _batch_at(slot, make_epoch, cache)
            priors = sample_prior_offsets(len(batch), t.seed, slot) if per_sample else None
            if stage == "rotation":
                loss = _rotation_step(model, index, batch, config, torch.Generator().manual_seed(t.seed * 1_000_003 + slot), priors)
            else:
                offsets = tile_offsets(len(batch), config, torch.Generator().manual_seed(t.seed * 1_000_003 + slot))
                loss = _translation_step(model, rotation, translation.grid, index, batch, offsets, config, priors)
            sync = model.no_sync() if world > 1 and micro < k - 1 else contextlib.nullcontext()
            with sync:
                (loss / k).backward()
            after.append(stats.snapshot())
            step_loss += float(loss.detach()) / k
        stats.set_mean_of(after)
        optimizer.step()
        losses.append(_mean_over_ranks(step_loss))
        done = step + 1
        if rank == 0 and (done % t.checkpoint_every == 0 or done == t.steps):
            payload = {
                "stage": stage,
                "config": config.to_dict(),
                "step": done,
                "losses": losses,
                stage: trained.state_dict(),
                "optimizer": optimizer.state_dict(),
            }
            if stage == "translation":
                payload["rotation"] = rotation.state_dict()
            save_checkpoint(Path(out) / CHECKPOINT_NAME, payload)
        if progress is not None and rank == 0:
            progress(f"train {stage}", done, t.steps)
    return TrainResult(Path(out), t.steps, losses)


def _check_same_rotation_stage(config: LocalizerConfig, rotation_config: LocalizerConfig, run: Path) -> None:
    """The translation stage uses the rotation stage as trained: geometry, prior and its network must agree."""
    for name in ("geometry", "prior", "rotation", "rotation_features", "regressor"):
        if getattr(config, name) != getattr(rotation_config, name):
            raise ValueError(f"{run}: the rotation stage was trained with another '{name}' than this config's")


def rotation_tile_px(config: LocalizerConfig) -> int:
    """Side of the tile pseudo queries are cut from: room for the largest shift and rotation of the grid."""
    g = config.geometry
    reach_m = math.sqrt(2) * (config.prior.max_shift_m + g.satellite_px * g.satellite_mpp / 2)
    return int(math.ceil(2 * reach_m / g.satellite_mpp / 4) * 4)


def _samples(
    index: FrameIndex,
    batch: list[int],
    config: LocalizerConfig,
    priors: np.ndarray | None,
    tile_px: int | None = None,
    offsets: np.ndarray | None = None,
) -> Sample:
    """The batch's samples; ``priors`` (B, 3) in [-1, 1] draw each one's prior anew (``uniform-per-sample``)."""
    g = config.geometry
    prior_range = (config.prior.max_shift_m, config.prior.max_yaw_deg)
    out = []
    for b, j in enumerate(batch):
        offset = None if offsets is None or not offsets[b].any() else offsets[b]
        protocol = None if priors is None else tuple(priors[b])
        out.append(index.sample(j, g, tile_px=tile_px, prior_offset=offset, protocol_offsets=protocol, prior_range=prior_range))
    return collate(out)


def _rotation_step(
    model: torch.nn.Module,
    index: FrameIndex,
    batch: list[int],
    config: LocalizerConfig,
    generator: torch.Generator,
    priors: np.ndarray | None = None,
) -> torch.Tensor:
    g = config.geometry
    samples = _samples(index, batch, config, priors, tile_px=rotation_tile_px(config))
    grid = OverheadGrid((g.satellite_px, g.satellite_px), g.satellite_mpp)
    half_fov = float(torch.atan(samples.K[0, 0, 2].new_tensor(g.ground_size_wh[0] / 2) / samples.K[0, 0, 0]))
    query, reference, mask, target = make_pseudo_pairs(
        samples.satellite,
        g.satellite_mpp,
        grid,
        samples.prior[:, 2],
        config.prior,
        half_fov,
        generator,
        config.rotation,
        g.min_ground_range_m,
    )
    predicted = model(query, mask, reference)
    if config.rotation.outputs == "yaw":
        return rotation_l1_loss(predicted[:, 2:], target[:, 2:])
    return rotation_l1_loss(predicted, target)


def translation_coverage_px(config: LocalizerConfig) -> int:
    """Side of the area around a frame's label that must lie on the map: its tile, wherever the offset puts it."""
    g = config.geometry
    return g.satellite_px + 2 * int(math.ceil(config.training.tile_offset_m / g.satellite_mpp))


def tile_offsets(n: int, config: LocalizerConfig, generator: torch.Generator) -> np.ndarray:
    """(n, 3) offsets (east m, north m, yaw rad) of n training tiles from their labels: uniform within
    +-``tile_offset_m`` per axis and +-``tile_offset_yaw_deg`` (all zero when both are 0)."""
    t = config.training
    u = torch.rand((n, 3), generator=generator, dtype=torch.float64) * 2 - 1
    scale = torch.tensor([t.tile_offset_m, t.tile_offset_m, math.radians(t.tile_offset_yaw_deg)], dtype=torch.float64)
    return (u * scale).numpy()


def label_cells(grid: CorrelationGrid, offsets: np.ndarray) -> torch.Tensor:
    """(n, 3) tile offsets from the labels -> (n, 2) (row, col) of each label in its similarity map (the
    label lies at minus the offset from the tile's centre)."""
    row, col = grid.offset_to_cell(-torch.from_numpy(offsets[:, 0]), -torch.from_numpy(offsets[:, 1]))
    return torch.stack([row, col], dim=1).float()


def _translation_step(
    model: torch.nn.Module,
    rotation: RotationEstimator,
    grid: CorrelationGrid,
    index: FrameIndex,
    batch: list[int],
    offsets: np.ndarray,
    config: LocalizerConfig,
    priors: np.ndarray | None = None,
) -> torch.Tensor:
    g, t = config.geometry, config.training
    s = _samples(index, batch, config, priors, offsets=offsets)
    if config.heading in HEADINGS_FROM_TILE_PIXELS:  # a no-learning heading instead of the rotation stage's
        yaw = structure_heading_batch(
            s.ground,
            s.K,
            s.T_cam_body,
            s.body_height_m,
            s.prior[:, 2],
            s.satellite,
            g.satellite_mpp,
            config.prior.max_yaw_deg,
            config.structure_heading,
        )
        if config.heading == "edges":  # aligned against the tile itself (the batch holds no finer map crop)
            yaw = edge_alignment_batch(
                s.ground,
                s.K,
                s.T_cam_body,
                s.body_height_m,
                s.prior[:, 2],
                yaw,
                s.satellite,
                g.satellite_mpp,
                config.prior.max_yaw_deg,
                config.edge_alignment,
            )
    else:
        with torch.no_grad():
            units = rotation.forward_ground(s.ground, s.K, s.T_cam_body, s.body_height_m, s.prior[:, 2], s.satellite)
            _, dyaw = rotation.to_metric(units, s.prior[:, 2])
        yaw = s.prior[:, 2] + dyaw
    sim = model(s.ground, s.K, s.T_cam_body, s.body_height_m, yaw, s.satellite)
    # The noisy label: the tile's centre moved back by the tile's offset (the zero-offset cell when there is none).
    loss, _ = translation_loss(sim, label_cells(grid, offsets), t.alpha, t.lambda_weight, t.label_radius_m, g.feature_mpp)
    return loss
