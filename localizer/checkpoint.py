"""Checkpoints: one file per stage run, written atomically, with the config, the version and the training state."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch

from localizer.config import LocalizerConfig
from sequences.files import atomic_write_bytes

CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
#: The weights that ship with the project (a translation-stage run folder with its calibration).
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "cpu"


def default_checkpoint(checkpoint: Path | None) -> Path:
    """``checkpoint``, or the shipped weights when it is None (a clear error where they are missing)."""
    if checkpoint is not None:
        return Path(checkpoint)
    if not (SHIPPED_WEIGHTS / CHECKPOINT_NAME).is_file():
        raise FileNotFoundError(f"no shipped weights at {SHIPPED_WEIGHTS}; pass --checkpoint RUN")
    return SHIPPED_WEIGHTS


def save_checkpoint(path: Path, payload: dict[str, Any]) -> Path:
    buffer = io.BytesIO()
    torch.save({"version": CHECKPOINT_VERSION, **payload}, buffer)
    return atomic_write_bytes(Path(path), buffer.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint file, or a run folder holding one; refuses other versions with a clear message."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
        found = ckpt.get("version") if isinstance(ckpt, dict) else None
        raise ValueError(f"{path}: checkpoint version {found!r}, this code reads version {CHECKPOINT_VERSION}")
    return ckpt


#: The config sections an export may change: how the heading is found, which no network weight depends on.
INFERENCE_SECTIONS = ("heading", "structure_heading", "edge_alignment")


def with_inference_settings(config: dict[str, Any], inference: dict[str, Any], source: str) -> dict[str, Any]:
    """A checkpoint's config dict with the ``INFERENCE_SECTIONS`` of ``inference`` merged in (a section's keys
    replace its keys one by one); refuses any other section, which would change what the weights mean."""
    other = sorted(set(inference) - set(INFERENCE_SECTIONS))
    if other:
        raise ValueError(f"{source}: an export may change only {', '.join(INFERENCE_SECTIONS)}; not {', '.join(other)} "
                         "(they change what the weights were trained for: retrain instead)")
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for name, value in inference.items():
        if isinstance(value, dict):
            merged[name] = {**merged.get(name, {}), **value}
        else:
            merged[name] = value
    try:
        return LocalizerConfig.from_dict(merged).to_dict()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: the inference settings do not make a valid config ({e})") from None


def export_weights(run: Path, out: Path, half: bool = True, inference: dict[str, Any] | None = None) -> Path:
    """A translation-stage run -> a small inference checkpoint in ``out`` (no optimizer state, no loss history;
    float16 weights when ``half``; loaded back into float32 modules). The run's ``calibration.json`` comes along.

    ``inference``: settings of ``INFERENCE_SECTIONS`` to store instead of the run's (say
    ``{"edge_alignment": {"range_m": 35.0}}``): constants of the no-learning heading chosen after training.
    """
    ckpt = load_checkpoint(Path(run))
    if ckpt.get("stage") != "translation" or "rotation" not in ckpt:
        raise ValueError(f"{run}: not a translation-stage checkpoint (it holds {ckpt.get('stage')!r}); export the translation run")
    if inference:
        ckpt["config"] = with_inference_settings(ckpt["config"], inference, str(run))

    def shrink(state: dict) -> dict:
        # Tensors shared between modules (one extractor for ground and satellite) stay shared: one copy on disk.
        done: dict[tuple[int, tuple], torch.Tensor] = {}
        out = {}
        for k, v in state.items():
            key = (v.data_ptr(), tuple(v.shape))
            if key not in done:
                done[key] = v.half() if half and v.is_floating_point() else v
            out[k] = done[key]
        return out

    payload = {"stage": "translation", "config": ckpt["config"], "step": ckpt["step"],
               "rotation": shrink(ckpt["rotation"]), "translation": shrink(ckpt["translation"])}
    out = Path(out)
    path = save_checkpoint(out / CHECKPOINT_NAME, payload)
    # The model's config (no data paths: those belong to the training run, not to the weights).
    atomic_write_bytes(out / "config.json", (json.dumps(ckpt["config"], indent=2) + "\n").encode())
    src = Path(run) if Path(run).is_dir() else Path(run).parent
    if (src / "calibration.json").is_file():
        atomic_write_bytes(out / "calibration.json", (src / "calibration.json").read_bytes())
    return path
