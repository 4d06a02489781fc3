"""The registration cache of a refine run folder: one ``.npz`` per registered frame in ``DIR/registrations/``,
written atomically as each frame is registered, so an interrupted or corrected rerun registers nothing twice.

``registrations/identity.json`` records what the registrations depend on (log, map, checkpoint, heading,
prior, satellite features); a cache of another identity is refused, naming the keys that differ.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from localizer.correlation import CorrelationGrid
from localizer.registration import Registration, RegistrationViews
from sequences.errors import DataError
from sequences.files import atomic_write_bytes, atomic_write_text
from sequences.geometry import PlanarPose

REGISTRATIONS_DIR = "registrations"
IDENTITY_NAME = "identity.json"
#: What a cache entry may fail with when it is truncated or damaged (it is then registered again).
UNREADABLE = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)


def cache_dir(out: Path) -> Path:
    return Path(out) / REGISTRATIONS_DIR


def cache_path(out: Path, frame: int) -> Path:
    """Where frame ``frame``'s registration is cached."""
    return cache_dir(out) / f"frame_{frame:06d}.npz"


def cached_frames(out: Path) -> int:
    """How many registrations the cache holds."""
    folder = cache_dir(out)
    return sum(1 for _ in folder.glob("frame_*.npz")) if folder.is_dir() else 0


def differing_keys(stored: dict[str, Any], wanted: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the keys whose values differ between two nested dicts (``config.robust_kernel``)."""
    keys = []
    for k in sorted(set(stored) | set(wanted)):
        a, b = stored.get(k), wanted.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            keys += differing_keys(a, b, f"{prefix}{k}.")
        elif a != b:
            keys.append(f"{prefix}{k}")
    return keys


def describe_differences(stored: dict[str, Any], wanted: dict[str, Any], keys: list[str]) -> str:
    """``key: A in the folder, B now`` for each key (at most five)."""

    def get(d: dict, dotted: str) -> Any:
        for part in dotted.split("."):
            d = d.get(part) if isinstance(d, dict) else None
        return d

    parts = [f"{k}: {get(stored, k)!r} in the folder, {get(wanted, k)!r} now" for k in keys[:5]]
    return "; ".join(parts) + (f"; and {len(keys) - 5} more" if len(keys) > 5 else "")


def check_identity(out: Path, identity: dict[str, Any]) -> None:
    """Write the cache's identity, or check that the one already there is ``identity`` (a clear error naming the
    keys that differ: those registrations would not apply)."""
    path = cache_dir(out) / IDENTITY_NAME
    if path.is_file():
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise DataError(path, f"unreadable registration cache identity ({e}); remove {cache_dir(out)} to register again") from None
        if isinstance(stored.get("localizer"), dict):
            stored["localizer"].pop("training", None)  # caches of g2s-refine 0.2.0 recorded it
        keys = differing_keys(stored, identity)
        if keys:
            raise DataError(
                Path(out),
                "holds registrations of another setup ("
                + describe_differences(stored, identity, keys)
                + "); pick another --out, or remove its registrations/ folder to register again",
            )
        return
    cache_dir(out).mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(identity, indent=2) + "\n")


def save_registration(path: Path, reg: Registration) -> None:
    """One registration (and its inspection images where it has them), atomically."""
    g = reg.grid
    arrays = {
        "frame": np.array(reg.frame_index),
        "similarity": reg.similarity,
        "grid": np.array([g.size_hw[0], g.size_hw[1], g.crop_row, g.crop_col, g.metres_per_cell], dtype=np.float64),
        "tile_centre_en": np.array(reg.tile_centre_en),
        "prior": reg.prior.as_array(),
        "yaw": np.array(reg.yaw_rad),
        "regressor_pose": np.full(3, np.nan) if reg.regressor_pose is None else reg.regressor_pose.as_array(),
        "pose": reg.pose.as_array(),
    }
    if reg.views is not None:
        arrays.update(
            confidence=reg.views.confidence.astype(np.float16),
            overhead=reg.views.overhead.astype(np.float16),
            overhead_mask=reg.views.overhead_mask,
        )
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_views(path: Path) -> RegistrationViews | None:
    """The inspection images of a cached registration (None where it was stored without them)."""
    with np.load(path) as z:
        if "confidence" not in z:
            return None
        return RegistrationViews(z["confidence"].astype(np.float32), z["overhead"].astype(np.float32), z["overhead_mask"])


def load_registration(path: Path, views: bool = True) -> Registration:
    """A cached registration; ``views=False`` leaves its inspection images on disk (:func:`load_views`).
    A truncated or damaged file raises one of ``UNREADABLE``."""
    with np.load(path) as z:
        h, w, r, c, mpc = z["grid"]
        return Registration(
            frame_index=int(z["frame"]),
            similarity=z["similarity"],
            grid=CorrelationGrid((int(h), int(w)), int(r), int(c), float(mpc)),
            tile_centre_en=(float(z["tile_centre_en"][0]), float(z["tile_centre_en"][1])),
            prior=PlanarPose.from_array(z["prior"]),
            yaw_rad=float(z["yaw"]),
            regressor_pose=None if np.isnan(z["regressor_pose"]).any() else PlanarPose.from_array(z["regressor_pose"]),
            pose=PlanarPose.from_array(z["pose"]),
            views=load_views(path) if views else None,
        )


def load_cached(path: Path, views: bool = False) -> Registration | None:
    """The registration cached at ``path``, or None where there is none or it is unreadable (truncated by a kill)."""
    if not path.is_file():
        return None
    try:
        return load_registration(path, views=views)
    except UNREADABLE:
        return None
