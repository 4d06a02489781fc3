"""One synthetic frame beside its satellite tile: how a drive log and a satellite map line up.

Reads a town written by ``g2s synth`` through the ordinary readers (KITTI raw, GeoTIFF), cuts the
north-up tile around the frame's true pose, marks the camera's position and viewing direction on it,
and writes the camera image and the tile side by side as one PNG.

    python examples/synthetic_frame_and_tile.py --town out/town --frame 20 --out docs/synthetic_frame.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from sequences.images import write_png
from sequences.kitti_raw import KittiRawLog, find_drives
from sequences.satellite_map import GeoTiffMap


def frame_beside_tile(town: Path, frame_index: int, tile_px: int = 512, metres_per_pixel: float = 0.2) -> np.ndarray:
    """(H, W, 3) uint8: the camera image (scaled to the tile's height) left, the satellite tile right."""
    log = KittiRawLog(find_drives(town / "raw")[0])
    frame = log[frame_index]
    sat = GeoTiffMap(town / "map" / "orthophoto.tif", log.local_frame)
    x, y, yaw = frame.ground_truth.as_array()
    tile = sat.cut_tile((x, y), tile_px, metres_per_pixel)
    overlay = tile.image.copy()
    # The camera's horizontal field of view as a wedge 30 m long on the tile.
    half_fov = np.arctan(frame.image.shape[1] / 2 / frame.K[0, 0])
    pts = [(x, y)] + [(x + 30 * np.cos(yaw + a), y + 30 * np.sin(yaw + a)) for a in (half_fov, -half_fov)]
    cols, rows = tile.grid.en_to_pixel(*np.array(pts).T)
    poly = np.round(np.stack([cols, rows], axis=1)).astype(np.int32)
    cv2.polylines(overlay, [poly], isClosed=True, color=(255, 40, 40), thickness=2, lineType=cv2.LINE_AA)
    cv2.circle(overlay, tuple(poly[0]), 5, (255, 40, 40), -1, lineType=cv2.LINE_AA)
    scale = tile_px / frame.image.shape[0] / 2
    camera = cv2.resize(frame.image, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
    canvas = np.full((tile_px, camera.shape[1] + 8 + tile_px, 3), 255, np.uint8)
    canvas[(tile_px - camera.shape[0]) // 2 : (tile_px + camera.shape[0]) // 2, : camera.shape[1]] = camera
    canvas[:, camera.shape[1] + 8 :] = overlay
    return canvas


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--town", type=Path, required=True, help="a folder written by g2s synth")
    parser.add_argument("--frame", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("synthetic_frame.png"))
    args = parser.parse_args()
    write_png(args.out, frame_beside_tile(args.town, args.frame))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
