"""Checkpoints: one file per stage run, written atomically, with the config, the version and the training state."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import torch

from localizer.config import LocalizerConfig
from sequences.files import atomic_write_bytes

#: Format 2: the config's defaults are the shipped values (heading "edges", the aligned heading's shipped constants).
CHECKPOINT_VERSION = 2
#: The config defaults of format-1 checkpoints that format 2 changed: a format-1 config that lacks a key meant these.
FORMAT_1_DEFAULTS: dict[str, Any] = {
    "heading": "regressor",
    "edge_alignment": {
        "gradient_power": 1.0,
        "sweep": "start",
        "coarse_grid_mpp": None,
        "fine_range_m": None,
        "fine_span_deg": None,
        "fine_search_m": None,
    },
}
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


#: Keys added to the config after format 2 began, with what a config written before them meant by their absence
#: (``fine_search_m`` came with g2s-refine 0.6.0, the others with 0.7.0).
ADDED_KEYS_DEFAULTS: dict[str, dict[str, Any]] = {"edge_alignment": {"fine_search_m": None, "coarse_halvings": 0, "fine_peaks": 1}}


def migrate_config(config: dict[str, Any], version: int) -> dict[str, Any]:
    """A checkpoint's config dict as the current format reads it: keys a format-1 config lacks get format 1's defaults,
    keys added since (``ADDED_KEYS_DEFAULTS``) what their absence meant."""
    migrated = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for section, added in ADDED_KEYS_DEFAULTS.items():
        if isinstance(migrated.get(section), dict):
            for name, value in added.items():
                migrated[section].setdefault(name, value)
    if version == CHECKPOINT_VERSION:
        return migrated
    for key, default in FORMAT_1_DEFAULTS.items():
        if isinstance(default, dict):
            section = migrated.setdefault(key, {})
            for name, value in default.items():
                section.setdefault(name, value)
        else:
            migrated.setdefault(key, default)
    return migrated


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint file, or a run folder holding one, in the current format (format-1 files migrate on load);
    refuses other versions with a clear message."""
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise ValueError(f"{path}: not a readable checkpoint ({e})") from None
    found = ckpt.get("version") if isinstance(ckpt, dict) else None
    if found not in (1, CHECKPOINT_VERSION):
        raise ValueError(f"{path}: checkpoint version {found!r}, this code reads versions 1 and {CHECKPOINT_VERSION}")
    if "config" in ckpt:
        ckpt["config"] = migrate_config(ckpt["config"], found)
    ckpt["version"] = CHECKPOINT_VERSION
    return ckpt


#: The config sections no network weight depends on: how the heading is found. An export sets them to the code's defaults.
INFERENCE_SECTIONS = ("heading", "structure_heading", "edge_alignment")


def with_default_inference_settings(config: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's config dict with its ``INFERENCE_SECTIONS`` at the code's defaults (the shipped values)."""
    defaults = LocalizerConfig().to_dict()
    return LocalizerConfig.from_dict({**config, **{k: defaults[k] for k in INFERENCE_SECTIONS}}).to_dict()


def with_inference_overrides(config: dict[str, Any], overrides: dict[str, Any], source: str) -> dict[str, Any]:
    """A checkpoint's config dict with the ``INFERENCE_SECTIONS`` of ``overrides`` merged in (a section's keys replace
    its keys one by one); refuses any other section, which would change what the weights mean."""
    other = sorted(set(overrides) - set(INFERENCE_SECTIONS))
    if other:
        raise ValueError(
            f"{source}: an export may change only {', '.join(INFERENCE_SECTIONS)}; not {', '.join(other)} "
            "(they change what the weights were trained for: retrain instead)"
        )
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in config.items()}
    for name, value in overrides.items():
        merged[name] = {**merged.get(name, {}), **value} if isinstance(value, dict) else value
    try:
        return LocalizerConfig.from_dict(merged).to_dict()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: the inference settings do not make a valid config ({e})") from None


def export_weights(
    run: Path, out: Path, half: bool = True, keep_run_heading: bool = False, inference_overrides: dict[str, Any] | None = None
) -> Path:
    """A translation-stage run -> a small inference checkpoint in ``out`` (no optimizer state, no loss history;
    float16 weights when ``half``; loaded back into float32 modules). The run's ``calibration.json`` comes along.

    The heading sections (``INFERENCE_SECTIONS``, which no weight depends on) take the code's defaults, the shipped
    values, unless ``keep_run_heading``: a run trains at its own heading settings, which need not be the best at
    inference. ``inference_overrides`` (experiments only, say ``{"edge_alignment": {"min_score": 0.1}}``) changes
    keys of those sections on top.
    """
    ckpt = load_checkpoint(Path(run))
    if ckpt.get("stage") != "translation" or "rotation" not in ckpt:
        raise ValueError(f"{run}: not a translation-stage checkpoint (it holds {ckpt.get('stage')!r}); export the translation run")
    if not keep_run_heading:
        ckpt["config"] = with_default_inference_settings(ckpt["config"])
    if inference_overrides:
        ckpt["config"] = with_inference_overrides(ckpt["config"], inference_overrides, str(run))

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

    payload = {
        "stage": "translation",
        "config": ckpt["config"],
        "step": ckpt["step"],
        "rotation": shrink(ckpt["rotation"]),
        "translation": shrink(ckpt["translation"]),
    }
    out = Path(out)
    path = save_checkpoint(out / CHECKPOINT_NAME, payload)
    # The model's config (no data paths: those belong to the training run, not to the weights).
    atomic_write_bytes(out / "config.json", (json.dumps(ckpt["config"], indent=2) + "\n").encode())
    src = Path(run) if Path(run).is_dir() else Path(run).parent
    if (src / "calibration.json").is_file():
        atomic_write_bytes(out / "calibration.json", (src / "calibration.json").read_bytes())
    return path
