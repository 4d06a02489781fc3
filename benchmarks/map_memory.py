"""Peak memory of cutting tiles from a GeoTIFF map against the map's size: windowed reads keep it flat.

    python benchmarks/map_memory.py [--sizes 2000 10000 40000] [--tiles 200]

For each size S it writes an S x S px RGB GeoTIFF at 0.2 m/px (EPSG:32632, tiled 256 x 256, deflate, with
averaged overviews; a low-entropy pattern, so the file is small), then, in a fresh process each, measures the
peak resident memory (``VmHWM``) and the time of

- ``windowed``: ``GeoTiffMap`` cutting ``--tiles`` 256-px tiles at 0.2 m/px along a line across the map (the
  registration's reads) and one 1600-px tile over the whole map at its coarsest (a trajectory plot's read);
- ``whole``: reading the whole raster into memory first, as ``g2s`` did before 0.4.0 (sizes up to 10,000 px).

Writing the 40,000-px map takes a minute or two and about 100 MB of disk.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MPP = 0.2
EPSG = 32632
ORIGIN_XY = (500_000.0, 5_430_000.0)  # top-left corner, in UTM 32N (near Karlsruhe)


def peak_rss_mib() -> float:
    """This process's peak resident memory (VmHWM: per address space, so not inherited across fork and exec as
    ``ru_maxrss`` is)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status (Linux only)")


def write_map(path: Path, size_px: int) -> Path:
    """A size x size px map written strip by strip (the writer's memory stays at one strip), with overviews."""
    import rasterio
    from rasterio.enums import Resampling
    from rasterio.transform import Affine
    from rasterio.windows import Window

    profile = dict(
        driver="GTiff",
        width=size_px,
        height=size_px,
        count=3,
        dtype="uint8",
        crs=f"EPSG:{EPSG}",
        transform=Affine(MPP, 0.0, ORIGIN_XY[0], 0.0, -MPP, ORIGIN_XY[1]),
        compress="deflate",
        tiled=True,
        blockxsize=256,
        blockysize=256,
        photometric="RGB",
    )
    cols = np.arange(size_px)
    with rasterio.open(path, "w", **profile) as dst:
        for r0 in range(0, size_px, 1024):
            rows = np.arange(r0, min(r0 + 1024, size_px))[:, None]
            base = ((rows // 16 + cols[None] // 16) % 2 * 120 + 60).astype(np.uint8)  # 3.2 m squares
            strip = np.stack([base, (base // 2 + rows % 64).astype(np.uint8), np.broadcast_to(base[:, :1], base.shape)])
            dst.write(strip, window=Window(0, r0, size_px, len(rows)))
        factors = [f for f in (2, 4, 8, 16, 32, 64, 128) if size_px // f >= 256]
        dst.build_overviews(factors, Resampling.average)
    return path


def measure(path: Path, mode: str, tiles: int) -> dict[str, float]:
    """Run in a child process: cut the tiles and report this process's peak RSS (MiB) and the time per tile (ms)."""
    import rasterio
    from pyproj import Transformer

    from sequences.geotiff import read_geotiff_pixels
    from sequences.local_frame import LocalFrame
    from sequences.satellite_map import GeoTiffMap

    with rasterio.open(path) as src:
        size = src.width
    centre_xy = (ORIGIN_XY[0] + size * MPP / 2, ORIGIN_XY[1] - size * MPP / 2)
    lon, lat = Transformer.from_crs(f"EPSG:{EPSG}", "EPSG:4326", always_xy=True).transform(*centre_xy)
    frame = LocalFrame(float(lat), float(lon))
    start = time.perf_counter()
    if mode == "whole":
        image = read_geotiff_pixels(path)
        assert image.shape[0] == size
    m = GeoTiffMap(path, frame)
    half = size * MPP / 2 - 60.0
    for k in range(tiles):
        t = -half + 2 * half * k / max(tiles - 1, 1)
        tile = m.cut_tile((t, 0.3 * t), 256, MPP)
        assert tile.image.shape == (256, 256, 3)
    per_tile = time.perf_counter() - start
    overview_start = time.perf_counter()
    extent = size * MPP
    m.cut_tile((0.0, 0.0), 1600, extent / 1600 * 0.98)
    overview_s = time.perf_counter() - overview_start
    return {"peak_rss_mib": peak_rss_mib(), "ms_per_tile": 1000 * per_tile / tiles, "overview_s": overview_s}


def child(path: Path, mode: str, tiles: int) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", str(path), mode, str(tiles)], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000, 40000])
    parser.add_argument("--tiles", type=int, default=200)
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--write", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(Path(args.child[0]), args.child[1], int(args.child[2]))))
        return
    if args.write:
        write_map(Path(args.write[0]), int(args.write[1]))
        return
    baseline = child_baseline()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            path = Path(tmp) / f"map_{size}.tif"
            subprocess.run([sys.executable, __file__, "--write", str(path), str(size)], check=True)  # its memory is not ours
            file_mib = path.stat().st_size / 2**20
            windowed = child(path, "windowed", args.tiles)
            whole = child(path, "whole", args.tiles) if size <= 10_000 else None
            rows.append((size, file_mib, windowed, whole))
            path.unlink()
    print(f"peak resident memory of a process cutting {args.tiles} 256-px tiles and one whole-map overview tile")
    print(f"(a process importing the same modules and cutting nothing: {baseline:.0f} MiB)\n")
    print(
        f"{'map px':>8} {'raw MiB':>8} {'file MiB':>8} | {'windowed MiB':>12} {'ms/tile':>8} {'overview s':>10} | {'whole MiB':>9} {'whole/windowed':>14}"
    )
    for size, file_mib, w, whole in rows:
        raw = size * size * 3 / 2**20
        whole_txt = f"{whole['peak_rss_mib']:9.0f} {whole['peak_rss_mib'] / w['peak_rss_mib']:14.2f}" if whole else f"{'-':>9} {'-':>14}"
        print(
            f"{size:>8} {raw:8.0f} {file_mib:8.1f} | {w['peak_rss_mib']:12.0f} {w['ms_per_tile']:8.2f} {w['overview_s']:10.2f} | {whole_txt}"
        )


def child_baseline() -> float:
    code = (
        "import sys; sys.path.insert(0, 'benchmarks'); import map_memory, sequences.satellite_map, sequences.geotiff, pyproj, rasterio; "
        "print(map_memory.peak_rss_mib())"
    )
    return float(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    main()
