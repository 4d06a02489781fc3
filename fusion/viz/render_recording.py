"""Render one frame of a saved rerun recording to a PNG, without a viewer (headless machines, docs, tests).

Everything drawn is read back from the ``.rrd`` file through ``rerun.chunk``: the camera image and its
confidence, the satellite tile with the similarity overlay and the positions (with the recording's legend rather
than a label on each marker), the overhead features, and the trajectories (static line strips) with the current
poses over the recording's satellite map of the drive (``map2d/satellite``, where it has one). The layout follows
the recording's blueprint.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np

from sequences.errors import DataError
from sequences.files import atomic_write_bytes

_COLOUR_MODEL_CHANNELS = {1: 1, 2: 3, 3: 4}  # rerun's L, RGB, RGBA


def _rgba(packed: int) -> tuple[int, int, int]:
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


def _chunks(rrd: Path) -> list:
    """Every chunk of a saved recording (a DataError naming the file where it does not read: truncated, not an .rrd)."""
    os.environ.setdefault("RUST_LOG", "error")  # rerun's reader would warn on stderr before the error below
    import rerun.chunk as rc

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return list(rc.RrdReader(str(rrd)).store().stream().to_chunks())
    except Exception as e:  # noqa: BLE001 - rerun raises its own kinds for a damaged file
        raise DataError(
            rrd, f"not a readable rerun recording ({str(e).splitlines()[0] if str(e) else type(e).__name__}); it may be truncated"
        ) from None


def recording_frames(rrd: Path) -> tuple[int, int] | None:
    """The first and last frame on the recording's ``frame`` timeline (None where it has none)."""
    frames = []
    for chunk in _chunks(rrd):
        batch = chunk.to_record_batch()
        if "frame" in batch.schema.names:
            frames += [f for f in batch.column("frame").to_pylist() if f is not None]
    return (min(frames), max(frames)) if frames else None


def read_frame(rrd: Path, frame: int) -> dict[str, dict]:
    """{entity path suffix (after the log name): latest row at or before ``frame`` (static rows too)} as Python values."""
    best: dict[str, tuple[int, dict]] = {}
    for chunk in _chunks(rrd):
        path = str(chunk.entity_path).lstrip("/")
        suffix = path.split("/", 1)[1] if "/" in path else path
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if ":" in n]
        frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else [None] * batch.num_rows
        for row, f in enumerate(frames):
            if f is not None and f > frame:
                continue
            key = -1 if f is None else f
            if suffix not in best or key >= best[suffix][0]:
                best[suffix] = (key, {n: batch.column(n)[row].as_py() for n in names})
    return {k: v for k, (_, v) in best.items()}


def _image(row: dict) -> np.ndarray:
    fmt = row["Image:format"][0]
    channels = _COLOUR_MODEL_CHANNELS[fmt["color_model"]]
    data = np.frombuffer(bytes(row["Image:buffer"][0]), np.uint8)
    return data.reshape(fmt["height"], fmt["width"], channels)


def _bgr(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2BGR)


def _title(img: np.ndarray, text: str) -> np.ndarray:
    out = cv2.copyMakeBorder(img, 22, 0, 0, 0, cv2.BORDER_CONSTANT, value=(30, 30, 30))
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _fit(img: np.ndarray, width: int) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_NEAREST if img.shape[1] < width else cv2.INTER_AREA)


def _legend(canvas: np.ndarray, labels: list[str], colours: list[int]) -> None:
    """A colour key in the top-left corner: a filled square and the row's name per line, on a dark band."""
    if not labels:
        return
    width = 16 + max(cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] for label in labels) + 12
    band = canvas[: 8 + 18 * len(labels), : min(width + 8, canvas.shape[1])]
    band[:] = (0.4 * band).astype(np.uint8)
    for k, (label, colour) in enumerate(zip(labels, colours)):
        y = 18 + 18 * k
        cv2.rectangle(canvas, (8, y - 10), (18, y), _rgba(colour)[::-1], -1)
        cv2.putText(canvas, label, (24, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def _map_background(rows: dict[str, dict], lo: np.ndarray, hi: np.ndarray, scale: float, size: int) -> np.ndarray | None:
    """The recording's satellite image under the 2-D map view (``map2d/satellite``, placed in metres by its transform:
    x east, y south), resampled onto the canvas whose pixel (c, r) is (lo_e + c / scale, hi_n - r / scale); darkened."""
    sat = rows.get("map2d/satellite", {})
    if "Image:buffer" not in sat or not sat.get("Transform3D:translation") or not sat.get("Transform3D:scale"):
        return None
    image = _bgr(_image(sat))
    tx, ty = sat["Transform3D:translation"][0][:2]
    s = float(sat["Transform3D:scale"][0][0])
    # canvas (c, r) -> east, -north -> image pixel u = (east - tx) / s, v = (-north - ty) / s; OpenCV's centres at u - 0.5.
    m = np.array([[1 / (scale * s), 0, (lo[0] - tx) / s - 0.5], [0, 1 / (scale * s), (-hi[1] - ty) / s - 0.5]])
    warped = cv2.warpAffine(image, m, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=(255, 255, 255))
    return (0.6 * warped).astype(np.uint8)


def _trajectories(rows: dict[str, dict], size: int = 512, margin_m: float = 10.0) -> np.ndarray:
    canvas = np.full((size, size, 3), 255, np.uint8)
    strips = {k: v for k, v in rows.items() if k.startswith("world/trajectory/") and "LineStrips3D:strips" in v}
    pts_all = [np.array(s, float)[:, :2] for v in strips.values() for s in v["LineStrips3D:strips"] if len(s)]
    if not pts_all:
        return canvas
    xy = np.vstack(pts_all)
    lo, hi = xy.min(0) - margin_m, xy.max(0) + margin_m
    scale = (size - 1) / max(float((hi - lo).max()), 1e-6)
    background = _map_background(rows, lo, hi, scale, size)
    if background is not None:
        canvas = background

    def px(p: np.ndarray) -> np.ndarray:
        return np.stack([(p[:, 0] - lo[0]) * scale, (hi[1] - p[:, 1]) * scale], 1).round().astype(np.int32)

    for v in strips.values():
        colour = _rgba(v["LineStrips3D:colors"][0])[::-1] if v.get("LineStrips3D:colors") else (0, 0, 0)
        for s in v["LineStrips3D:strips"]:
            cv2.polylines(canvas, [px(np.array(s, float)).reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
    for name, v in rows.items():
        if name.startswith("world/pose/") and "Points3D:positions" in v:
            colour = _rgba(v["Points3D:colors"][0])[::-1] if v.get("Points3D:colors") else (0, 0, 0)
            for c, r in px(np.array(v["Points3D:positions"], float)):
                cv2.circle(canvas, (int(c), int(r)), 5, colour, -1, cv2.LINE_AA)
    legend = rows.get("map2d/legend", {})
    _legend(canvas, legend.get("Points2D:labels") or [], legend.get("Points2D:colors") or [])
    return canvas


def render_frame(rrd: Path, frame: int) -> np.ndarray:
    """(H, W, 3) BGR picture of ``frame`` of the recording."""
    rows = read_frame(rrd, frame)
    width = 512
    left = []
    if "camera/image" in rows:
        left.append(_title(_fit(_bgr(_image(rows["camera/image"])), width), f"camera, frame {frame}"))
    if "camera/confidence" in rows:
        left.append(_title(_fit(_bgr(_image(rows["camera/confidence"])), width), "confidence"))
    if "overhead/features" in rows:
        left.append(_title(_fit(_bgr(_image(rows["overhead/features"])), 256), "overhead features (north up)"))
    middle = []
    if "satellite/tile" in rows:
        tile = _image(rows["satellite/tile"])[..., :3].astype(np.float32)
        if "satellite/similarity" in rows:
            overlay = _image(rows["satellite/similarity"]).astype(np.float32)
            a = overlay[..., 3:4] / 255.0
            tile = tile * (1 - a) + overlay[..., :3] * a
        tile = _bgr(tile.astype(np.uint8))
        scale = width / tile.shape[1]
        tile = _fit(tile, width)
        pos = rows.get("satellite/positions", {})
        for (c, r), colour in zip(pos.get("Points2D:positions", []), pos.get("Points2D:colors", [])):
            cv2.circle(tile, (int(c * scale), int(r * scale)), 6, _rgba(colour)[::-1], -1, cv2.LINE_AA)
        # One label per row, in a legend (labels beside the markers pile up where the rows agree).
        legend = rows.get("satellite/legend", pos)
        _legend(tile, legend.get("Points2D:labels") or [], legend.get("Points2D:colors") or [])
        middle.append(_title(tile, "satellite tile + similarity map"))
    right = [_title(_trajectories(rows), "trajectories (local metres)")]

    def column(parts: list[np.ndarray]) -> np.ndarray:
        if not parts:
            return np.zeros((1, width, 3), np.uint8)
        w = max(p.shape[1] for p in parts)
        return np.vstack([cv2.copyMakeBorder(p, 0, 4, 0, w - p.shape[1], cv2.BORDER_CONSTANT, value=(30, 30, 30)) for p in parts])

    cols = [column(c) for c in (left, middle, right)]
    h = max(c.shape[0] for c in cols)
    cols = [cv2.copyMakeBorder(c, 0, h - c.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(30, 30, 30)) for c in cols]
    return np.hstack(cols)


def write_frame_png(rrd: Path, frame: int, out: Path) -> Path:
    """Render ``frame`` of the recording to a PNG; a frame outside the recording's timeline is a DataError saying its range."""
    span = recording_frames(rrd)
    if span is None:
        raise DataError(rrd, "the recording has no frame timeline to render")
    if not span[0] <= frame <= span[1]:
        raise DataError(rrd, f"frame {frame} is not in the recording (its frames: {span[0]} to {span[1]})")
    ok, data = cv2.imencode(".png", render_frame(rrd, frame))
    if not ok:
        raise ValueError(f"{out}: could not encode the rendering")
    return atomic_write_bytes(Path(out), data.tobytes())
