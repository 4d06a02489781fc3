"""The KITTI raw layout: ``<root>/<date>/<date>_drive_XXXX_sync/{image_00,image_02,oxts,velodyne_points}``.

The calibration files sit in ``<root>/<date>/``. Body poses come from OXTS (lat, lon, yaw), expressed in
a :class:`LocalFrame` centred on the log's first frame unless one is given. Logs written by
``g2s synth`` add ``oxts_noisy/`` (the GPS/compass prior) in the same format.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from sequences.drive_log import DriveLog, Frame
from sequences.errors import DataError
from sequences.geometry import PlanarPose
from sequences.images import read_rgb, resize_rgb
from sequences.kitti_calib import KittiCalibration, load_kitti_calibration, scale_intrinsics
from sequences.lidar_io import read_velodyne_bin
from sequences.local_frame import LocalFrame
from sequences.oxts import OXTS_INDEX, read_kitti_timestamps, read_oxts_file
from sequences.priors import GpsNoiseModel, UniformPriorModel, simulated_prior

CameraName = Literal["image_02", "image_00", "auto"]
PriorSource = Literal["auto", "file", "gps", "uniform", "none"]
NOISY_OXTS = "oxts_noisy"

#: Mounting height of KITTI's cameras above the road (the dataset's documentation; the paper uses it).
KITTI_CAMERA_HEIGHT_M = 1.65


@dataclass(frozen=True)
class KittiRawOptions:
    """How to read a KITTI raw drive."""

    camera: CameraName = "auto"  # image_02 (colour) if present, else image_00 (grey, as 3 channels)
    image_size_wh: tuple[int, int] | None = None  # resize images (intrinsics follow); None keeps native size
    camera_height_m: float = KITTI_CAMERA_HEIGHT_M
    prior: PriorSource = "auto"  # auto: oxts_noisy/ if present, else simulated from OXTS with the GPS model
    prior_seed: int = 0
    gps_model: GpsNoiseModel = field(default_factory=GpsNoiseModel)
    uniform_model: UniformPriorModel = field(default_factory=UniformPriorModel)


def _sorted_files(folder: Path, suffix: str) -> list[Path]:
    return sorted(p for p in folder.glob(f"*{suffix}") if p.is_file())


def check_consecutive_frames(folder: Path, paths: list[Path]) -> None:
    """KITTI raw names frame k ``%010d`` (0000000000.png, ...): a gap in the numbers is a missing file, named."""
    if not paths or not all(p.stem.isdigit() for p in paths):
        return
    numbers = [int(p.stem) for p in paths]
    expected = range(numbers[0], numbers[0] + len(numbers))
    if numbers != list(expected):
        missing = next(k for k in range(numbers[0], numbers[-1] + 1) if k not in set(numbers))
        width = len(paths[0].stem)
        raise DataError(
            folder / f"{missing:0{width}d}{paths[0].suffix}",
            f"missing: frame {missing - numbers[0]} of the drive (frames {numbers[0]} to {numbers[-1]} are "
            f"numbered consecutively, {len(numbers)} files found); restore the file or cut the drive before it",
        )


def _read_oxts_folder(folder: Path, stems: list[str]) -> np.ndarray:
    """(N, 30) OXTS values for the frames named by ``stems``; the folder must hold exactly one record per frame."""
    if not folder.is_dir():
        raise DataError(folder, "OXTS folder not found (expected <drive>/oxts/data/<frame>.txt)")
    out = np.empty((len(stems), len(OXTS_INDEX)))
    for i, stem in enumerate(stems):
        path = folder / f"{stem}.txt"
        if not path.is_file():
            raise DataError(path, f"OXTS file for frame {i} missing")
        out[i] = read_oxts_file(path)
    records = _sorted_files(folder, ".txt")
    if len(records) != len(stems):
        raise DataError(folder, f"{len(records)} OXTS records for {len(stems)} camera images; a KITTI raw drive has one per frame")
    return out


class KittiRawLog(DriveLog):
    """A KITTI raw ``_sync`` drive (real, or written by ``g2s synth``), read lazily."""

    def __init__(
        self,
        drive_dir: Path,
        options: KittiRawOptions | None = None,
        local_frame: LocalFrame | None = None,
    ) -> None:
        self.drive_dir = Path(drive_dir)
        self.options = options or KittiRawOptions()
        if not self.drive_dir.is_dir():
            raise DataError(self.drive_dir, "drive folder not found (expected <root>/<date>/<date>_drive_XXXX_sync)")
        self.name = self.drive_dir.name
        self.path = self.drive_dir
        self.ground_truth_source = "oxts/"
        self.camera_height_m = self.options.camera_height_m
        self.camera = self._choose_camera(self.options.camera)
        self._image_paths = _sorted_files(self.drive_dir / self.camera / "data", ".png")
        if not self._image_paths:
            raise DataError(self.drive_dir / self.camera / "data", "no PNG images found")
        check_consecutive_frames(self.drive_dir / self.camera / "data", self._image_paths)
        stems = [p.stem for p in self._image_paths]
        # A log may lack ground truth (oxts/) when it has a prior (oxts_noisy/): what a deployed car records.
        self._has_oxts = (self.drive_dir / "oxts").is_dir() or not (self.drive_dir / NOISY_OXTS).is_dir()
        oxts_dir = self.drive_dir / ("oxts" if self._has_oxts else NOISY_OXTS) / "data"
        self.oxts_values = _read_oxts_folder(oxts_dir, stems)  # the accurate records where the log has them
        self._timestamps = self._read_timestamps(len(stems))
        self.local_frame = local_frame or LocalFrame(float(self.oxts_values[0, 0]), float(self.oxts_values[0, 1]))
        self._gt = self._oxts_to_poses(self.oxts_values) if self._has_oxts else None
        self._prior, self.prior_source = self._make_priors(stems)
        velo_dir = self.drive_dir / "velodyne_points" / "data"
        self._velo_paths = {p.stem: p for p in _sorted_files(velo_dir, ".bin")} if velo_dir.is_dir() else {}
        self.calibration: KittiCalibration = load_kitti_calibration(self.drive_dir.parent, int(self.camera[-1]))
        self.T_cam_body = self.calibration.T_cam_body
        self.T_lidar_body = self.calibration.T_velo_body
        self._stems = stems

    # -- construction steps -------------------------------------------------------------------------
    def _choose_camera(self, camera: CameraName) -> str:
        if camera != "auto":
            if not (self.drive_dir / camera / "data").is_dir():
                raise DataError(self.drive_dir, f"camera folder '{camera}/data' not found")
            return camera
        for name in ("image_02", "image_00"):
            if (self.drive_dir / name / "data").is_dir():
                return name
        raise DataError(self.drive_dir, "no camera folder found (expected image_02/data or image_00/data)")

    def _read_timestamps(self, n: int) -> np.ndarray:
        for folder in (self.camera, "oxts", NOISY_OXTS):
            path = self.drive_dir / folder / "timestamps.txt"
            if path.is_file():
                stamps = read_kitti_timestamps(path)
                if len(stamps) != n:
                    raise DataError(path, f"{len(stamps)} timestamps for {n} frames; expected one line per frame")
                return stamps
        raise DataError(self.drive_dir, f"no timestamps.txt in {self.camera}/ or oxts/")

    def _oxts_to_poses(self, oxts: np.ndarray) -> np.ndarray:
        east, north = self.local_frame.to_local(oxts[:, OXTS_INDEX["lat"]], oxts[:, OXTS_INDEX["lon"]])
        return np.stack([east, north, oxts[:, OXTS_INDEX["yaw"]]], axis=1)

    def _make_priors(self, stems: list[str]) -> tuple[np.ndarray | None, str]:
        source = self.options.prior
        noisy_dir = self.drive_dir / NOISY_OXTS / "data"
        if source == "auto":
            source = "file" if noisy_dir.is_dir() else "gps"
        if source in ("gps", "uniform") and self._gt is None:
            raise DataError(self.drive_dir, f"a '{source}' prior is simulated from ground truth, which this log lacks")
        if source == "file":
            return self._oxts_to_poses(_read_oxts_folder(noisy_dir, stems)), f"file ({NOISY_OXTS}/)"
        o = self.options
        return simulated_prior(source, self._gt, self._timestamps, o.gps_model, o.uniform_model, o.prior_seed)

    # -- DriveLog -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._image_paths)

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def ground_truth_poses(self) -> np.ndarray | None:
        return self._gt

    def prior_poses(self) -> np.ndarray | None:
        return self._prior

    @property
    def sensors(self) -> tuple[str, ...]:
        found = [self.camera] + (["oxts"] if self._has_oxts else [])
        if (self.drive_dir / NOISY_OXTS).is_dir():
            found.append(NOISY_OXTS)
        if self._velo_paths:
            found.append("velodyne_points")
        return tuple(found)

    @property
    def has_lidar(self) -> bool:
        return bool(self._velo_paths)

    @property
    def has_oxts(self) -> bool:
        """Whether the drive has ``oxts/`` (speed and yaw rate for dead reckoning, and the ground truth)."""
        return self._has_oxts

    def describe_camera(self) -> str:
        c = self.calibration
        return f"{self.camera}, {c.image_size_wh[0]}x{c.image_size_wh[1]} px, fx {c.K[0, 0]:.2f} px"

    def heights_m(self) -> np.ndarray | None:
        """Altitude above frame 0's from ``oxts_noisy/`` where the prior is read from it, else from ``oxts/``."""
        alt = OXTS_INDEX["alt"]
        if self.prior_source.startswith("file"):
            values = _read_oxts_folder(self.drive_dir / NOISY_OXTS / "data", self._stems)[:, alt]
        else:
            values = self.oxts_values[:, alt]
        return values - values[0]

    def image_path(self, index: int) -> Path:
        return self._image_paths[self._check_index(index)]

    def frame_index(self, stem: str) -> int | None:
        """The index of the frame whose image is ``<stem>.png`` (e.g. ``0000000042``), or None if the drive lacks it."""
        if not hasattr(self, "_index_of_stem"):
            self._index_of_stem = {s: i for i, s in enumerate(self._stems)}
        return self._index_of_stem.get(stem)

    def protocol_prior(self, index: int, offsets: tuple[float, float, float], shift_m: float, yaw_deg: float) -> PlanarPose:
        """Frame ``index``'s prior moved off its ground truth by the cross-view protocol's offsets (dx, dy, dtheta) in
        [-1, 1], about the camera (:func:`sequences.cross_view.protocol_prior`): a simulated sensor, like ``uniform``."""
        from sequences.cross_view import camera_offset_body_m, protocol_prior

        if self._gt is None:
            raise DataError(self.drive_dir, "the protocol's offsets are applied to the ground truth (oxts/), which this log lacks")
        i = self._check_index(index)
        camera = camera_offset_body_m(self.calibration.T_cam_body)
        return PlanarPose.from_array(protocol_prior(self._gt[i], offsets, camera, shift_m, yaw_deg))

    def lidar(self, index: int) -> np.ndarray | None:
        """(N, 4) float32 scan of frame ``index`` in the lidar frame, or None if the frame has none."""
        path = self._velo_paths.get(self._stems[self._check_index(index)])
        return read_velodyne_bin(path) if path is not None else None

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        image = read_rgb(self._image_paths[i], grey=self.camera == "image_00")
        K = self.calibration.K
        native_wh = (image.shape[1], image.shape[0])
        if self.options.image_size_wh is not None:
            image = resize_rgb(image, self.options.image_size_wh)
            K = scale_intrinsics(K, native_wh, self.options.image_size_wh)
        prior = PlanarPose.from_array(self._prior[i]) if self._prior is not None else None
        return Frame(
            index=i,
            timestamp_s=float(self._timestamps[i]),
            image=image,
            K=K,
            T_cam_body=self.calibration.T_cam_body,
            camera_height_m=self.options.camera_height_m,
            prior=prior,
            ground_truth=PlanarPose.from_array(self._gt[i]) if self._gt is not None else None,
            lidar=self.lidar(i),
            T_lidar_body=self.calibration.T_velo_body,
        )


def find_drives(root: Path) -> list[Path]:
    """Every ``<date>/<date>_drive_XXXX_sync`` folder with poses (``oxts/`` or ``oxts_noisy/``) under ``root``."""
    root = Path(root)

    def has_poses(p: Path) -> bool:
        return (p / "oxts").is_dir() or (p / NOISY_OXTS).is_dir()

    if has_poses(root):
        return [root]
    found: list[Path] = []
    for pattern in ("*_drive_*_sync", "*/*_drive_*_sync", "*/*/*_drive_*_sync"):
        found += sorted(p for p in root.glob(pattern) if has_poses(p))
    return found
