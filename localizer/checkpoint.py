"""Checkpoints: one file per stage run, written atomically, with the config, the version and the training state."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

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
