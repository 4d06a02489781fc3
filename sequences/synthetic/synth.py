"""``g2s synth``: one synthetic town written as a real dataset would be.

The table of contents of :func:`synthesize`:
    town layout -> satellite orthophoto (+ label map) as GeoTIFFs in UTM -> for each drive: a route,
    timestamps, priors, OXTS, calibration, then per frame a camera image and a lidar scan
    -> optional cross-view tiles and split files -> ``town.json`` -> move the folder into place.
The output is staged in a temporary folder beside ``out`` and renamed at the end: an interrupted run
leaves nothing half-written under ``out``, and an existing ``out`` is never overwritten.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from pyproj import Transformer

from sequences.cross_view import KITTI_TILE_SIZE_PX, SplitEntry, tile_path, web_mercator_metres_per_pixel, write_split_file
from sequences.files import atomic_write_text
from sequences.geometry import planar_to_matrix
from sequences.geotiff import write_geotiff
from sequences.images import write_png
from sequences.kitti_calib import write_kitti_calibration
from sequences.kitti_raw import KittiRawLog, KittiRawOptions
from sequences.lidar_io import write_velodyne_bin
from sequences.local_frame import LocalFrame
from sequences.oxts import OXTS_INDEX, write_kitti_timestamps
from sequences.priors import GpsNoiseModel, gps_prior
from sequences.satellite_map import GeoTiffMap
from sequences.synthetic.camera_view import render_camera
from sequences.synthetic.drive import plan_drive
from sequences.synthetic.effects import WorldEffects
from sequences.synthetic.ground_appearance import GroundAppearance, GroundAppearanceConfig, draw_ground_appearance
from sequences.synthetic.lidar import cast_lidar
from sequences.synthetic.occluders import lead_vehicles
from sequences.synthetic.orthophoto import render_satellite
from sequences.synthetic.presets import BODY_HEIGHT_M, SynthPreset, get_preset
from sequences.synthetic.raycast import build_scene
from sequences.synthetic.real_camera import DriveCamera, apply_real_camera, draw_drive_camera
from sequences.synthetic.relief import SatelliteView, draw_satellite_view
from sequences.synthetic.satellite_day import town_config_for_day
from sequences.synthetic.suspension import body_attitude, tilt_matrix
from sequences.synthetic.town import Label, Town, TownConfig, generate_town
from sequences.synthetic.town_config import LONG_BLOCK_LENGTH_RANGE_M
from sequences.synthetic.writer import OxtsRateNoise, drive_folder_name, frame_stem, oxts_records, write_oxts_folder

log = logging.getLogger(__name__)

#: The version ``g2s synth`` writes by default: 2 (each drive's ground appearance, ground_appearance.py). Version 3
#: adds the real-world effects of ``effects.WorldEffects``; it becomes the default with weights trained on it.
GENERATOR_VERSION = 2
UTM_32N_EPSG = 32632
SYNTH_DATE = "2030_06_01"
START_EPOCH_S = _dt.datetime(2030, 6, 1, 10, 0, 0, tzinfo=_dt.UTC).timestamp()
Progress = Callable[[str, int, int], None]


@dataclass
class SynthSummary:
    out: Path
    seed: int
    preset: str
    origin_lat_lon_deg: tuple[float, float]
    drives: list[Path] = field(default_factory=list)
    frames_per_drive: int = 0
    orthophoto: Path | None = None
    seconds: float = 0.0
    tiles_written: int = 0

    def describe(self) -> str:
        lines = [
            f"town           seed {self.seed}, preset {self.preset}, at lat {self.origin_lat_lon_deg[0]:.6f}, "
            f"lon {self.origin_lat_lon_deg[1]:.6f}",
        ]
        if self.orthophoto is not None:
            lines.append(f"orthophoto     {self.orthophoto}")
        lines += [f"drive          {d} ({self.frames_per_drive} frames)" for d in self.drives]
        if self.tiles_written:
            lines.append(
                f"tiles          {self.tiles_written} cross-view tiles under {self.out / 'satmap'}, splits in {self.out / 'splits'}"
            )
        lines.append(f"time           {self.seconds:.1f} s")
        return "\n".join(lines)


def town_origin(seed: int) -> tuple[float, float]:
    """Where a town lies (lat, lon in degrees): around Karlsruhe's latitude, so tile resolutions match KITTI's."""
    rng = np.random.default_rng([seed, 7001])
    return 48.95 + 0.15 * float(rng.random()), 8.30 + 0.30 * float(rng.random())


def _stream(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng([seed, *keys])


# -- steps ----------------------------------------------------------------------------------------------
def _prepare_staging(out: Path) -> Path:
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out}: output folder exists and is not empty; choose another --out or remove it")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    umask = os.umask(0o022)
    os.umask(umask)
    staging.chmod(0o777 & ~umask)  # mkdtemp makes it private; the result is an ordinary folder
    return staging


def export_geotiff(
    raster: np.ndarray,
    raster_mpp: float,
    town_size_m: float,
    town_frame: LocalFrame,
    path: Path,
    nearest: bool,
    map_offset_m: tuple[float, float] = (0.0, 0.0),
) -> Path:
    """Resample a north-up town-frame raster into a UTM 32N grid and write it as a GeoTIFF.

    The town raster covers [-size/2, size/2]^2 of the town frame (pixel centres at (c + 0.5) * mpp from
    the west/north edges). UTM differs from the town frame by a scale (~0.9996) and the grid convergence
    (~0.4 deg here): real orthophotos come in projected CRSs like this one. ``map_offset_m`` (east, north in the
    town frame): the georeference's error, what the file states minus the truth, as a real orthophoto's has.
    """
    to_utm = Transformer.from_crs(town_frame.crs, f"EPSG:{UTM_32N_EPSG}", always_xy=True)
    half = town_size_m / 2
    cx, cy = np.meshgrid(np.linspace(-half, half, 5), np.linspace(-half, half, 5))
    ux, uy = to_utm.transform(cx.ravel(), cy.ravel())
    x0, y1 = np.floor(ux.min() / raster_mpp) * raster_mpp, np.ceil(uy.max() / raster_mpp) * raster_mpp
    width = int(np.ceil((ux.max() - x0) / raster_mpp))
    height = int(np.ceil((y1 - uy.min()) / raster_mpp))
    # Affine fit: UTM (x, y) -> town (x, y), exact to far below a millimetre over a town.
    design = np.stack([ux, uy, np.ones_like(ux)], axis=1)
    coef, *_ = np.linalg.lstsq(design, np.stack([cx.ravel(), cy.ravel()], axis=1), rcond=None)
    town_from_utm = np.vstack([coef.T, [0, 0, 1]])
    utm_from_dst_px = np.array([[raster_mpp, 0, x0 + 0.5 * raster_mpp], [0, -raster_mpp, y1 - 0.5 * raster_mpp], [0, 0, 1]])
    src_px_from_town = np.array([[1 / raster_mpp, 0, half / raster_mpp - 0.5], [0, -1 / raster_mpp, half / raster_mpp - 0.5], [0, 0, 1]])
    A = (src_px_from_town @ town_from_utm @ utm_from_dst_px)[:2]
    # The stated origin moves by the offset (town metres -> UTM metres); the pixels stay where they are.
    stated_shift = np.linalg.solve(town_from_utm[:2, :2], np.asarray(map_offset_m, dtype=np.float64))
    warped = cv2.warpAffine(
        raster,
        A,
        (width, height),
        flags=(cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return write_geotiff(path, warped, UTM_32N_EPSG, (float(x0 + stated_shift[0]), float(y1 + stated_shift[1])), raster_mpp)


def _exposure_gains(n: int, rng: np.random.Generator) -> np.ndarray:
    """A camera's auto-exposure: a slow wander in log gain with occasional steps (shade, sun)."""
    log_gain = np.empty(n)
    x = rng.normal(0.0, 0.1)
    for i in range(n):
        if rng.random() < 0.01:
            x += rng.normal(0.0, 0.25)
        x = 0.98 * x + rng.normal(0.0, 0.02)
        log_gain[i] = x
    return np.exp(log_gain)


def _write_drive(
    staging: Path,
    town: Town,
    town_frame: LocalFrame,
    preset: SynthPreset,
    seed: int,
    index: int,
    frames: int,
    write_labels: bool,
    progress: Progress | None,
    gps: GpsNoiseModel,
    appearance: GroundAppearance,
    effects: WorldEffects,
    record: dict,
) -> Path:
    rig = preset.rig
    drive_dir = staging / "raw" / SYNTH_DATE / drive_folder_name(SYNTH_DATE, index)
    trajectory = plan_drive(town, frames, preset.frame_rate_hz, seed=seed * 1000 + index, speed_mps=preset.speed_mps)
    poses = np.asarray(trajectory.poses, dtype=np.float64)
    jitter = _stream(seed, index, 1).uniform(-0.001, 0.001, len(poses))
    town_time_s = np.asarray(trajectory.times_s, dtype=np.float64) + 3600.0 * (index - 1)
    stamps = START_EPOCH_S + town_time_s + jitter

    # Ground truth and prior, both in the town's frame (lat/lon in the files).
    prior = gps_prior(poses, stamps, gps, _stream(seed, index, 2))
    noise = OxtsRateNoise()
    # the body on the ground: its height on the terrain, its pitch and roll from the terrain and the suspension
    attitude = body_attitude(poses, town_time_s, _stream(seed, index, 11)) if effects.suspension else np.zeros((len(poses), 2))
    ground_z = np.zeros(len(poses))
    if town.terrain is not None:
        ground_z = town.terrain.height_at(poses[:, 0], poses[:, 1])
        attitude = attitude + town.terrain.attitude(poses)
    for folder, track, accurate in (("oxts", poses, True), ("oxts_noisy", prior, False)):
        rows = oxts_records(track, stamps, town_frame, noise, _stream(seed, index, 3), accurate)
        rows[:, OXTS_INDEX["pitch"]], rows[:, OXTS_INDEX["roll"]] = attitude[:, 0], attitude[:, 1]
        rows[:, OXTS_INDEX["alt"]] += ground_z
        write_oxts_folder(drive_dir / folder, rows, stamps)

    K = rig.K
    width, height = rig.image_size_wh
    T_body_cam, T_body_velo = rig.T_body_cam2, rig.T_body_velo
    gains = _exposure_gains(len(poses), _stream(seed, index, 4))
    camera: DriveCamera | None = draw_drive_camera(_stream(seed, index, 6), len(poses)) if effects.real_camera else None
    leads = lead_vehicles(poses, _stream(seed, index, 9)) if effects.occluders else [None] * len(poses)
    speeds = np.hypot(*np.gradient(poses[:, :2], axis=0).T) * preset.frame_rate_hz if len(poses) > 1 else np.zeros(len(poses))
    record["real_camera"] = camera.as_dict() if camera is not None else None
    record["body_pitch_roll_max_deg"] = [round(float(np.rad2deg(np.abs(attitude[:, k]).max(initial=0.0))), 3) for k in (0, 1)]
    ahead = np.array([car is not None for car in leads], dtype=np.int8)
    edges = np.diff(np.concatenate([[0], ahead, [0]]))
    record["lead_vehicle_stretches"] = [[int(a), int(b)] for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0])]
    sensors = ("image_02", "velodyne_points") + (("semantic_02",) if write_labels else ())
    for sensor in sensors:
        (drive_dir / sensor / "data").mkdir(parents=True, exist_ok=True)
        write_kitti_timestamps(drive_dir / sensor / "timestamps.txt", stamps)
    for i, pose in enumerate(poses):
        T_world_body = planar_to_matrix(pose, BODY_HEIGHT_M + ground_z[i])
        if effects.suspension or town.terrain is not None:
            T_world_body = T_world_body @ tilt_matrix(*attitude[i])
        rng = _stream(seed, index, 100 + i)
        T_world_cam = T_world_body @ T_body_cam
        scene = None
        if leads[i] is not None:  # one scene for both sensors, with the vehicle ahead in it
            scene = build_scene(town, float(town_time_s[i]), T_world_cam[:2, 3], 160.0, T_world_cam[:2, 3], extra_cars=[leads[i]])
        view = render_camera(
            town, T_world_cam, K, width, height, float(town_time_s[i]), float(gains[i]), rng, scene=scene, ground_appearance=appearance
        )
        image = view.rgb
        if camera is not None:
            image = apply_real_camera(
                image, camera, i, float(speeds[i]), (float(K[0, 2]), float(K[1, 2])), _stream(seed, index, 10_000 + i)
            )
        write_png(drive_dir / "image_02" / "data" / f"{frame_stem(i)}.png", image, preset.png_compression)
        if write_labels:
            write_png(drive_dir / "semantic_02" / "data" / f"{frame_stem(i)}.png", view.labels.astype(np.uint8))
        scan = cast_lidar(
            town, T_world_body @ T_body_velo, float(town_time_s[i]), rig.lidar_beams, rig.lidar_azimuth_steps, rng, scene=scene
        )
        write_velodyne_bin(drive_dir / "velodyne_points" / "data" / f"{frame_stem(i)}.bin", scan)
        if progress is not None:
            progress(f"drive {index}", i + 1, len(poses))
    return drive_dir


#: Every TEST1_EVERY-th frame of a training drive is held out into test1 (same-area), as the real test1 shares drives.
TEST1_EVERY = 5


def _write_cross_view_tiles(staging: Path, drive_dirs: list[Path], orthophoto: Path, seed: int, tile_px: int) -> int:
    """Per-frame tiles as the cross-view KITTI layout stores them: ``satmap/<date>/<drive>/<frame>.png``, north up,
    ``tile_px`` a side at the zoom-18 resolution of the frame's latitude, centred on its OXTS position (black where
    it reaches beyond the town); and the three split files in the real format (``splits/``).

    The last drive (of several) is test2's, the cross-area list for a model trained on another town; the others are
    training drives, every ``TEST1_EVERY``-th frame of them held out into test1 with its fixed offsets. A town of
    one drive lists it in train and test1 that way, and whole in test2 (for a model that never saw this town)."""
    train, test1, test2 = [], [], []
    written = 0
    rng = _stream(seed, 9)
    for k, drive_dir in enumerate(drive_dirs):
        log_ = KittiRawLog(drive_dir, KittiRawOptions(prior="none"))
        sat = GeoTiffMap(orthophoto, log_.local_frame)
        gt = log_.ground_truth_poses()
        held_out = len(drive_dirs) > 1 and k == len(drive_dirs) - 1
        for i in range(len(log_)):
            mpp = web_mercator_metres_per_pixel(float(log_.oxts_values[i, 0]))
            tile = sat.cut_tile((gt[i, 0], gt[i, 1]), tile_px, mpp, allow_outside=True)
            write_png(tile_path(staging / "satmap", SYNTH_DATE, log_.name, frame_stem(i)), tile.image)
            written += 1
            if held_out or len(drive_dirs) == 1:
                test2.append(SplitEntry(SYNTH_DATE, log_.name, frame_stem(i), tuple(rng.uniform(-1, 1, 3))))
            if not held_out:
                if i % TEST1_EVERY == TEST1_EVERY // 2:
                    test1.append(SplitEntry(SYNTH_DATE, log_.name, frame_stem(i), tuple(rng.uniform(-1, 1, 3))))
                else:
                    train.append(SplitEntry(SYNTH_DATE, log_.name, frame_stem(i)))
    for name, entries in (("train", train), ("test1", test1), ("test2", test2)):
        write_split_file(staging / "splits" / f"{name}_files.txt", entries)
    return written


def _to_real_layout(staging: Path, drive_dirs: list[Path]) -> list[Path]:
    """What the real cross-view KITTI root holds: ``raw_data/`` (no noisy GPS: KITTI has only its RTK poses) beside
    ``satmap/``, no orthophoto."""
    for drive_dir in drive_dirs:
        shutil.rmtree(drive_dir / "oxts_noisy")
    os.replace(staging / "raw", staging / "raw_data")
    shutil.rmtree(staging / "map")
    return [staging / "raw_data" / d.relative_to(staging / "raw") for d in drive_dirs]


def synthesize(
    out: Path,
    seed: int = 0,
    frames: int = 100,
    drives: int = 1,
    preset: str = "cpu",
    cross_view_tiles: bool = False,
    write_labels: bool = False,
    town_size_m: float | None = None,
    progress: Progress | None = None,
    gps_max_error_m: float | None = None,
    ground_appearance: GroundAppearanceConfig | None = GroundAppearanceConfig(),
    tile_px: int = KITTI_TILE_SIZE_PX,
    map_offset_m: tuple[float, float] = (0.0, 0.0),
    generator_version: int = GENERATOR_VERSION,
    without: tuple[str, ...] = (),
) -> SynthSummary:
    """Write one town with ``drives`` drives of ``frames`` frames into ``out`` (which must not hold anything).

    ``cross_view_tiles`` writes the cross-view KITTI root instead (``raw_data/``, ``satmap/`` tiles of ``tile_px``,
    ``splits/``; no orthophoto, no noisy GPS), as the papers' loaders read the real one.

    ``write_labels`` adds ``semantic_02/`` (the class of every camera pixel, values as in ``town.json``);
    ``town_size_m`` overrides the preset's town size (small towns for tests); ``gps_max_error_m`` bounds the
    noisy GPS of ``oxts_noisy/`` (:class:`GpsNoiseModel`'s ``max_error_m``; everything else is unchanged);
    ``ground_appearance`` draws each drive's look of the ground materials against the orthophoto (``None``: the
    camera sees the orthophoto's albedo, as generator version 1 did); ``map_offset_m`` (east, north): the
    orthophoto's georeference error (stated minus true; recorded in ``town.json``), for the fusion's map offset.
    ``generator_version`` 3 adds the real-world effects of :class:`WorldEffects`, less those named in ``without``
    (each drawn from its own stream: switching one off leaves the others as they were).
    """
    effects = WorldEffects.for_version(generator_version).without(without)
    gps = GpsNoiseModel(max_error_m=gps_max_error_m)
    started = time.perf_counter()
    spec = get_preset(preset)
    if town_size_m is not None:
        spec = replace(spec, town_size_m=float(town_size_m))
    staging = _prepare_staging(out)
    try:
        town_frame = LocalFrame(*town_origin(seed))
        town_config = TownConfig(size_m=spec.town_size_m, ground_metres_per_pixel=spec.ground_texture_mpp)
        if effects.satellite_day:
            town_config = town_config_for_day(town_config)
        if effects.road_variety:
            town_config = replace(town_config, block_length_range_m=LONG_BLOCK_LENGTH_RANGE_M, road_variety=True)
        town = generate_town(seed, replace(town_config, street_furniture=effects.street_furniture, terrain=effects.terrain))
        satellite_view = draw_satellite_view(_stream(seed, 0, 7)) if effects.relief else SatelliteView.nadir()
        day_rng = _stream(seed, 0, 8) if effects.satellite_day else None
        rgb, labels, day = render_satellite(town, spec.orthophoto_mpp, seed, satellite_view, day_rng)
        offset = (float(map_offset_m[0]), float(map_offset_m[1]))
        ortho = export_geotiff(rgb, spec.orthophoto_mpp, spec.town_size_m, town_frame, staging / "map" / "orthophoto.tif", False, offset)
        export_geotiff(labels, spec.orthophoto_mpp, spec.town_size_m, town_frame, staging / "map" / "labels.tif", True, offset)
        del rgb, labels

        rig = spec.rig
        write_kitti_calibration(staging / "raw" / SYNTH_DATE, rig.K, rig.image_size_wh, rig.T_cam0_velo, rig.T_velo_body)
        appearances = [
            GroundAppearance.identity() if ground_appearance is None else draw_ground_appearance(_stream(seed, k, 5), ground_appearance)
            for k in range(1, drives + 1)
        ]
        records: list[dict] = [{} for _ in range(drives)]
        drive_dirs = [
            _write_drive(
                staging, town, town_frame, spec, seed, k, frames, write_labels, progress, gps, appearances[k - 1], effects, records[k - 1]
            )
            for k in range(1, drives + 1)
        ]
        tiles = 0
        if cross_view_tiles:
            tiles = _write_cross_view_tiles(staging, drive_dirs, ortho, seed, tile_px)
            drive_dirs = _to_real_layout(staging, drive_dirs)
        manifest = {
            "generator_version": int(generator_version),
            "world_effects": effects.as_dict(),
            "seed": seed,
            "preset": asdict(spec),
            "frames_per_drive": frames,
            "town_origin_lat_lon_deg": [town_frame.origin_lat_deg, town_frame.origin_lon_deg],
            "orthophoto": None if cross_view_tiles else "map/orthophoto.tif",
            "labels": None if cross_view_tiles else "map/labels.tif",
            "layout": "cross-view KITTI (raw_data/, satmap/, splits/)" if cross_view_tiles else "town (map/, raw/)",
            "orthophoto_epsg": UTM_32N_EPSG,
            "map_offset_m": list(offset),
            "drives": [str(d.relative_to(staging)) for d in drive_dirs],
            "ground_appearance": [a.as_dict() for a in appearances],
            "satellite_view": satellite_view.as_dict(),
            "satellite_day": day.as_dict() if day is not None else None,
            "street_furniture_items": len(town.street_furniture),
            "terrain": town.terrain.summary() if town.terrain is not None else None,
            "drive_cameras": records,
            "label_names": {int(v): k for k, v in Label.__members__.items()},
        }
        atomic_write_text(staging / "town.json", json.dumps(manifest, indent=2, default=str) + "\n")
        out = Path(out)
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return SynthSummary(
        out=out,
        seed=seed,
        preset=preset,
        origin_lat_lon_deg=(town_frame.origin_lat_deg, town_frame.origin_lon_deg),
        drives=[out / d.relative_to(staging) for d in drive_dirs],
        frames_per_drive=frames,
        orthophoto=None if cross_view_tiles else out / "map" / "orthophoto.tif",
        seconds=time.perf_counter() - started,
        tiles_written=tiles,
    )
