"""Drive logs recorded as ROS bags: ROS 1 ``.bag``, ROS 2 bag folders (sqlite3 or MCAP), bare ``.mcap`` / ``.db3`` files.

Read with ``rosbags`` (pure Python, no ROS install). A log is the camera's frames; every other stream is paired
to each frame by header stamp (the nearest message, at most ``max_stamp_gap_s`` away), never by index:

- camera: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage``, with
  ``sensor_msgs/CameraInfo`` (its ``K``; images are expected rectified);
- prior: ``sensor_msgs/NavSatFix`` (position, with its covariance) and ``sensor_msgs/Imu`` (orientation in ENU,
  REP 103/105: its yaw, counter-clockwise from east, is the compass);
- lidar: ``sensor_msgs/PointCloud2`` (x, y, z and intensity, for KISS-ICP), optional;
- extrinsics: ``/tf_static`` (base frame -> camera optical frame, -> lidar, -> IMU); the camera's height above
  the road is its height in ``base_footprint`` where the tree has one, else given;
- ground truth, optional: a ``NavSatFix`` and an ``Imu`` topic under ``/ground_truth/`` (what ``g2s`` writes).

Topics are found by message type when there is one of each, or named (:class:`RosBagOptions`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sequences.drive_log import DriveLog, Frame
from sequences.errors import DataError
from sequences.geometry import PlanarPose, invert_transform, make_transform, quaternion_xyzw_to_matrix
from sequences.images import resize_rgb
from sequences.kitti_calib import scale_intrinsics
from sequences.local_frame import LocalFrame
from sequences.priors import GpsNoiseModel, UniformPriorModel, simulated_prior

BAG_SUFFIXES = (".bag", ".mcap", ".db3")
GROUND_TRUTH_NAMESPACE = "/ground_truth/"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
IMU = "sensor_msgs/msg/Imu"
POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
TF_STATIC = "/tf_static"
_ENCODINGS = {"rgb8": (3, None), "bgr8": (3, cv2.COLOR_BGR2RGB), "rgba8": (4, cv2.COLOR_RGBA2RGB), "bgra8": (4, cv2.COLOR_BGRA2RGB)}
_POINT_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def is_ros_bag(path: Path) -> bool:
    """A ROS 1 bag, a bare MCAP / sqlite3 storage file, or a ROS 2 bag folder (``metadata.yaml`` inside)."""
    path = Path(path)
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / "metadata.yaml").is_file())


@dataclass(frozen=True)
class RosBagOptions:
    """How to read a bag: which topics (None: found by type), frames and tolerances."""

    camera_topic: str | None = None
    camera_info_topic: str | None = None
    gnss_topic: str | None = None
    imu_topic: str | None = None
    lidar_topic: str | None = None
    base_frame: str = "base_link"
    footprint_frame: str = "base_footprint"  # on the road below the base frame (REP 120)
    camera_height_m: float | None = None  # None: the camera's height in ``footprint_frame`` from /tf_static
    max_stamp_gap_s: float = 0.05  # a stream's nearest message to a frame must be this close (half a 10 Hz period)
    image_size_wh: tuple[int, int] | None = None  # resize images (intrinsics follow); None keeps native size
    prior: str = "auto"  # auto | file (the bag's GNSS + IMU) | gps | uniform (simulated from the ground truth) | none
    prior_seed: int = 0
    gps_model: GpsNoiseModel = field(default_factory=GpsNoiseModel)
    uniform_model: UniformPriorModel = field(default_factory=UniformPriorModel)


@dataclass(frozen=True)
class _Stream:
    """One topic's messages, by header stamp: ``log_ns`` is where each sits in the bag (for reading it back)."""

    topic: str
    stamps_s: np.ndarray  # (M,) header stamps, strictly increasing
    log_ns: np.ndarray  # (M,) int64 bag times
    frame_id: str


def _stamp_s(msg: Any) -> float:
    stamp = msg.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _field(msg: Any, *names: str) -> Any:
    """A field that ROS 1 and ROS 2 spell differently (``K`` / ``k``)."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(names[0])


def yaw_from_quaternion_xyzw(q: np.ndarray) -> float:
    """Yaw (rad, counter-clockwise about z) of a rotation given as a quaternion (x, y, z, w)."""
    R = quaternion_xyzw_to_matrix(np.asarray(q, np.float64))[0]
    return float(math.atan2(R[1, 0], R[0, 0]))


def _transform_matrix(t: Any) -> np.ndarray:
    """geometry_msgs/Transform -> (4, 4) parent <- child."""
    q = np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w])
    return make_transform(quaternion_xyzw_to_matrix(q)[0], np.array([t.translation.x, t.translation.y, t.translation.z]))


class TransformTree:
    """Static transforms between named frames: ``lookup(a, b)`` is T_a_b (points in b -> a), through any chain."""

    def __init__(self, edges: dict[tuple[str, str], np.ndarray]) -> None:
        self._neighbours: dict[str, list[tuple[str, np.ndarray]]] = {}
        for (parent, child), T in edges.items():
            self._neighbours.setdefault(parent, []).append((child, T))
            self._neighbours.setdefault(child, []).append((parent, invert_transform(T)))

    @property
    def frames(self) -> list[str]:
        return sorted(self._neighbours)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source, or None where the frames are not connected."""
        if target == source:
            return np.eye(4)
        seen, queue = {target}, deque([(target, np.eye(4))])
        while queue:
            frame, T = queue.popleft()
            for other, T_frame_other in self._neighbours.get(frame, []):
                if other in seen:
                    continue
                T_target_other = T @ T_frame_other
                if other == source:
                    return T_target_other
                seen.add(other)
                queue.append((other, T_target_other))
        return None


def decode_image(msg: Any, msgtype: str) -> np.ndarray:
    """An Image or CompressedImage message -> (H, W, 3) uint8 RGB (grey repeated)."""
    if msgtype == COMPRESSED_IMAGE:
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise ValueError(f"compressed image ({msg.format}) does not decode")
        if bgr.ndim == 2:
            return np.repeat(bgr[:, :, None], 3, axis=2)
        return cv2.cvtColor(bgr[:, :, :3], cv2.COLOR_BGR2RGB)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < h * step:
        raise ValueError(f"image data holds {data.size} bytes, {h} rows of {step} expected")
    rows = data[: h * step].reshape(h, step)
    if msg.encoding == "mono8":
        return np.repeat(np.ascontiguousarray(rows[:, :w])[:, :, None], 3, axis=2)
    if msg.encoding not in _ENCODINGS:
        raise ValueError(f"image encoding {msg.encoding!r}; expected one of mono8, {', '.join(_ENCODINGS)}")
    channels, conversion = _ENCODINGS[msg.encoding]
    pixels = np.ascontiguousarray(rows[:, : w * channels].reshape(h, w, channels))
    return pixels.copy() if conversion is None else cv2.cvtColor(pixels, conversion)  # a copy: the message's buffer is read-only


def decode_point_cloud(msg: Any) -> np.ndarray:
    """A PointCloud2 -> (N, 4) float32 x, y, z, intensity (0 where the cloud has none); NaN points dropped."""
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in ("x", "y", "z") if name not in fields]
    if missing:
        raise ValueError(f"point cloud lacks fields {missing}; has {sorted(fields)}")
    order = ">" if msg.is_bigendian else "<"
    names = [n for n in ("x", "y", "z", "intensity") if n in fields]
    dtype = np.dtype(
        {
            "names": names,
            "formats": [order + _POINT_FIELD_DTYPES[fields[n].datatype] for n in names],
            "offsets": [fields[n].offset for n in names],
            "itemsize": int(msg.point_step),
        }
    )
    count = int(msg.width) * int(msg.height)
    raw = np.frombuffer(bytes(msg.data), dtype=dtype, count=count)
    out = np.zeros((count, 4), np.float32)
    for k, name in enumerate(names):
        out[:, k] = raw[name]
    return out[np.all(np.isfinite(out[:, :3]), axis=1)]


def _nearest(stream: _Stream, stamps_s: np.ndarray, tolerance_s: float, path: Path) -> np.ndarray:
    """For each frame stamp, the index of the stream's nearest message; a frame with none close enough is an error."""
    s = stream.stamps_s
    right = np.clip(np.searchsorted(s, stamps_s), 0, len(s) - 1)
    left = np.clip(right - 1, 0, len(s) - 1)
    pick = np.where(np.abs(s[left] - stamps_s) <= np.abs(s[right] - stamps_s), left, right)
    gaps = np.abs(s[pick] - stamps_s)
    bad = np.flatnonzero(gaps > tolerance_s)
    if bad.size:
        i = int(bad[0])
        raise DataError(
            path,
            f"frame {i} (camera stamp {stamps_s[i]:.6f} s) has no {stream.topic} message within {tolerance_s} s "
            f"(nearest {gaps[i]:.3f} s away; {bad.size} frames so); raise the tolerance (max_stamp_gap_s) or cut the log",
        )
    return pick


class RosBagLog(DriveLog):
    """A drive recorded as a ROS bag, read lazily: small streams are held, images and scans read on access."""

    def __init__(self, path: Path, options: RosBagOptions | None = None, local_frame: LocalFrame | None = None) -> None:
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        self.options = options or RosBagOptions()
        self.name = self.path.stem if self.path.is_file() else self.path.name
        if not self.path.exists():
            raise DataError(self.path, "ROS bag not found")
        if not is_ros_bag(self.path):
            raise DataError(self.path, "not a ROS bag (expected a .bag or .mcap file, or a ROS 2 bag folder with metadata.yaml)")
        self._reader_cls = AnyReader
        self._reader = None
        try:
            self._index(local_frame)
        except DataError:
            self.close()
            raise
        except Exception as e:  # rosbags raises its own errors, and struct / value errors on a damaged file
            self.close()
            raise DataError(self.path, f"not a readable ROS bag ({type(e).__name__}: {e}); the file may be truncated") from None

    # -- reading ------------------------------------------------------------------------------------
    def _open_reader(self):
        if self._reader is None:
            from rosbags.typesys import Stores, get_typestore

            reader = self._reader_cls([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
            self._reader = reader
        return self._reader

    def close(self) -> None:
        """Close the bag (it opens again on the next frame asked for)."""
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_reader"] = None  # a worker opens its own
        return state

    def _choose(self, role: str, msgtypes: tuple[str, ...], given: str | None, required: bool, prefer: str | None = None) -> str | None:
        """The topic for ``role``: the one named, else the only one of its types outside /ground_truth/."""
        reader = self._open_reader()
        topics = {name: info.msgtype for name, info in reader.topics.items()}
        if given is not None:
            if given not in topics:
                raise DataError(self.path, f"{role} topic {given!r} not in the bag (topics: {', '.join(sorted(topics))})")
            if topics[given] not in msgtypes:
                raise DataError(self.path, f"{role} topic {given!r} is {topics[given]}; expected {' or '.join(msgtypes)}")
            return given
        found = sorted(t for t, m in topics.items() if m in msgtypes and not t.startswith(GROUND_TRUTH_NAMESPACE))
        if prefer in found:
            return prefer
        if len(found) > 1:
            flag = "--" + role.replace(" ", "-") + "-topic"
            raise DataError(self.path, f"{len(found)} {role} topics ({', '.join(found)}); choose one with {flag}")
        if not found:
            if required:
                raise DataError(self.path, f"no {role} topic ({' or '.join(msgtypes)}) in the bag (topics: {', '.join(sorted(topics))})")
            return None
        return found[0]

    def _read_topic(self, topic: str) -> list[tuple[int, Any]]:
        """Every message of ``topic`` as (bag time ns, deserialized message)."""
        reader = self._open_reader()
        connections = [c for c in reader.connections if c.topic == topic]
        return [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages(connections=connections)]

    def _headers(self, topic: str) -> _Stream:
        """The stream of ``topic`` from its headers, the messages not kept (images and scans are read on access)."""
        reader = self._open_reader()
        connections = [c for c in reader.connections if c.topic == topic]
        log_ns, stamps, frame_id = [], [], ""
        for c, t, raw in reader.messages(connections=connections):
            header = reader.deserialize(raw, c.msgtype).header
            log_ns.append(t)
            stamps.append(float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec))
            frame_id = frame_id or header.frame_id
        return self._checked_stream(topic, np.array(stamps), np.array(log_ns, np.int64), frame_id)

    def _stream(self, topic: str, messages: list[tuple[int, Any]]) -> _Stream:
        stamps = np.array([_stamp_s(m) for _, m in messages])
        frame_id = messages[0][1].header.frame_id if messages else ""
        return self._checked_stream(topic, stamps, np.array([t for t, _ in messages], np.int64), frame_id)

    def _checked_stream(self, topic: str, stamps: np.ndarray, log_ns: np.ndarray, frame_id: str) -> _Stream:
        """A stream whose header stamps strictly increase in bag order (else an error naming the message)."""
        if len(stamps) == 0:
            raise DataError(self.path, f"topic {topic} has no messages")
        steps = np.diff(stamps)
        if np.any(steps <= 0):
            k = int(np.flatnonzero(steps <= 0)[0]) + 1
            what = "duplicated" if steps[k - 1] == 0 else "out of order"
            raise DataError(
                self.path, f"topic {topic}: message {k}'s header stamp {stamps[k]:.9f} s is {what} (previous {stamps[k - 1]:.9f} s)"
            )
        return _Stream(topic, stamps, log_ns, frame_id)

    def _message_at(self, stream: _Stream, k: int) -> tuple[Any, str]:
        reader = self._open_reader()
        connections = [c for c in reader.connections if c.topic == stream.topic]
        t = int(stream.log_ns[k])
        for c, _, raw in reader.messages(connections=connections, start=t, stop=t + 1):
            msg = reader.deserialize(raw, c.msgtype)
            if abs(_stamp_s(msg) - stream.stamps_s[k]) < 1e-9:
                return msg, c.msgtype
        raise DataError(self.path, f"topic {stream.topic}: message at bag time {t} ns not found on reading it back")

    # -- the index ----------------------------------------------------------------------------------
    def _index(self, local_frame: LocalFrame | None) -> None:
        o = self.options
        reader = self._open_reader()
        camera_topic = self._choose("camera", (IMAGE, COMPRESSED_IMAGE), o.camera_topic, required=True)
        base = camera_topic.removesuffix("/compressed").rsplit("/", 1)[0]
        info_topic = self._choose("camera info", (CAMERA_INFO,), o.camera_info_topic, required=True, prefer=base + "/camera_info")
        gnss_topic = self._choose("gnss", (NAV_SAT_FIX,), o.gnss_topic, required=False)
        imu_topic = self._choose("imu", (IMU,), o.imu_topic, required=False)
        lidar_topic = self._choose("lidar", (POINT_CLOUD,), o.lidar_topic, required=False)
        self.topics = {"camera": camera_topic, "camera_info": info_topic, "gnss": gnss_topic, "imu": imu_topic, "lidar": lidar_topic}
        self.camera_msgtype = reader.topics[camera_topic].msgtype

        self._camera = self._headers(camera_topic)
        stamps = self._camera.stamps_s
        self._timestamps = stamps
        tol = o.max_stamp_gap_s

        infos = self._read_topic(info_topic)
        if not infos:
            raise DataError(self.path, f"camera info topic {info_topic} has no messages")
        info = infos[0][1]
        self._K_native = np.asarray(_field(info, "k", "K"), np.float64).reshape(3, 3)
        self._native_wh = (int(info.width), int(info.height))
        if self._K_native[0, 0] <= 0 or self._K_native[1, 1] <= 0:
            raise DataError(self.path, f"{info_topic}: the camera matrix K has no focal length ({self._K_native.ravel().tolist()})")

        self._tree = TransformTree(self._read_static_transforms())
        camera_frame = self._camera.frame_id or info.header.frame_id
        T_base_cam = self._require_transform(o.base_frame, camera_frame, "the camera's optical frame")
        self.T_cam_body = invert_transform(T_base_cam)
        self.camera_height_m = self._camera_height(camera_frame)

        self._gt = self._poses("/ground_truth/fix", "/ground_truth/imu", stamps, tol, local_frame, optional=True)
        self.ground_truth_source = f"{GROUND_TRUTH_NAMESPACE}fix + imu" if self._gt is not None else "none"
        self._prior_cov = None
        self._prior, self.prior_source = self._priors(gnss_topic, imu_topic, stamps, tol)
        self.local_frame = self._local_frame

        self._lidar, self._lidar_pick, self.T_lidar_body = None, None, None
        if lidar_topic is not None:
            self._lidar = self._headers(lidar_topic)
            self._lidar_pick = _nearest(self._lidar, stamps, tol, self.path)
            self.T_lidar_body = invert_transform(self._require_transform(o.base_frame, self._lidar.frame_id, "the lidar's frame"))

    def _read_static_transforms(self) -> dict[tuple[str, str], np.ndarray]:
        reader = self._open_reader()
        if TF_STATIC not in reader.topics:
            return {}
        edges = {}
        for _, msg in self._read_topic(TF_STATIC):
            for ts in msg.transforms:
                edges[(ts.header.frame_id.lstrip("/"), ts.child_frame_id.lstrip("/"))] = _transform_matrix(ts.transform)
        return edges

    def _require_transform(self, target: str, source: str, what: str) -> np.ndarray:
        source = source.lstrip("/")
        T = self._tree.lookup(target, source)
        if T is None:
            known = ", ".join(self._tree.frames) or "none"
            raise DataError(self.path, f"no {TF_STATIC} transform from {target} to {source} ({what}); frames in the tree: {known}")
        return T

    def _camera_height(self, camera_frame: str) -> float:
        o = self.options
        if o.camera_height_m is not None:
            return float(o.camera_height_m)
        T = self._tree.lookup(o.footprint_frame, camera_frame.lstrip("/"))
        if T is None:
            raise DataError(
                self.path,
                f"the camera's height above the road is unknown: {TF_STATIC} has no {o.footprint_frame} frame below "
                f"{o.base_frame}; give it (--camera-height-m)",
            )
        return float(T[2, 3])

    def _yaw_of_body(self, imu_msgs: list[Any], topic: str) -> np.ndarray:
        """(M,) yaw of the base frame (rad, counter-clockwise from east) from each Imu message's orientation."""
        frame = imu_msgs[0].header.frame_id.lstrip("/")
        R_body_imu = np.eye(3)
        if frame and frame != self.options.base_frame:
            R_body_imu = self._require_transform(self.options.base_frame, frame, f"{topic}'s frame")[:3, :3]
        yaws = np.empty(len(imu_msgs))
        for k, m in enumerate(imu_msgs):
            q = np.array([m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w])
            if not np.isclose(np.linalg.norm(q), 1.0, atol=1e-3):
                raise DataError(self.path, f"{topic}: message {k} has no orientation (quaternion of norm {np.linalg.norm(q):.3f})")
            R_world_body = quaternion_xyzw_to_matrix(q)[0] @ R_body_imu.T
            yaws[k] = math.atan2(R_world_body[1, 0], R_world_body[0, 0])
        return yaws

    def _poses(
        self, gnss_topic: str | None, imu_topic: str | None, stamps: np.ndarray, tol: float, local_frame: LocalFrame | None, optional: bool
    ) -> np.ndarray | None:
        """(N, 3) poses of the frames from a NavSatFix and an Imu topic, each paired by stamp; sets the local frame."""
        reader = self._open_reader()
        if optional and (gnss_topic not in reader.topics or imu_topic not in reader.topics):
            if not hasattr(self, "_local_frame"):
                self._local_frame = local_frame
            return None
        fixes = self._read_topic(gnss_topic)
        imus = self._read_topic(imu_topic)
        fix_pick = _nearest(self._stream(gnss_topic, fixes), stamps, tol, self.path)
        imu_pick = _nearest(self._stream(imu_topic, imus), stamps, tol, self.path)
        lat = np.array([fixes[k][1].latitude for k in fix_pick])
        lon = np.array([fixes[k][1].longitude for k in fix_pick])
        if not np.all(np.isfinite(lat) & np.isfinite(lon)):
            raise DataError(self.path, f"{gnss_topic}: a paired fix has no position (NaN latitude or longitude)")
        if getattr(self, "_local_frame", None) is None:
            self._local_frame = local_frame or LocalFrame(float(lat[0]), float(lon[0]))
        east, north = self._local_frame.to_local(lat, lon)
        yaw = self._yaw_of_body([m for _, m in imus], imu_topic)[imu_pick]
        altitude = np.array([fixes[k][1].altitude for k in fix_pick], np.float64)
        if not optional or getattr(self, "_altitude_m", None) is None:
            self._altitude_m = altitude  # the prior's fixes where the bag has them, else the ground truth's
        if not optional:
            cov = np.array([np.asarray(fixes[k][1].position_covariance, np.float64).reshape(3, 3)[:2, :2] for k in fix_pick])
            known = np.array([fixes[k][1].position_covariance_type != 0 for k in fix_pick])
            self._prior_cov = np.where(known[:, None, None], cov, np.nan)
        return np.stack([east, north, yaw], axis=1)

    def _priors(self, gnss_topic: str | None, imu_topic: str | None, stamps: np.ndarray, tol: float) -> tuple[np.ndarray | None, str]:
        o = self.options
        source = o.prior
        if source == "auto":
            source = "file" if gnss_topic and imu_topic else ("gps" if self._gt is not None else "none")
        if source == "file":
            for role, topic in (("gnss", gnss_topic), ("imu", imu_topic)):
                if topic is None:
                    raise DataError(self.path, f"the prior is read from a {role} topic, which the bag lacks (--{role}-topic)")
            return self._poses(gnss_topic, imu_topic, stamps, tol, None, optional=False), f"file ({gnss_topic} + {imu_topic})"
        if source in ("gps", "uniform") and self._gt is None:
            raise DataError(
                self.path, f"a '{source}' prior is simulated from ground truth, which this bag lacks ({GROUND_TRUTH_NAMESPACE})"
            )
        if self._local_frame is None:
            raise DataError(self.path, "no GNSS fix to place the log on the map (a NavSatFix topic)")
        return simulated_prior(source, self._gt, stamps, o.gps_model, o.uniform_model, o.prior_seed)

    # -- DriveLog -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._timestamps)

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps

    def ground_truth_poses(self) -> np.ndarray | None:
        return self._gt

    def prior_poses(self) -> np.ndarray | None:
        return self._prior

    def heights_m(self) -> np.ndarray | None:
        """Altitude above frame 0's, from the prior's NavSatFix (the ground truth's where the prior is simulated)."""
        alt = getattr(self, "_altitude_m", None)
        return None if alt is None or not np.all(np.isfinite(alt)) else alt - alt[0]

    def prior_position_covariances(self) -> np.ndarray | None:
        """(N, 2, 2) east/north covariance (m^2) of each frame's GNSS fix, NaN where the fix states none; None if simulated."""
        return self._prior_cov

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(t for t in self.topics.values() if t is not None) + ((f"{GROUND_TRUTH_NAMESPACE}*",) if self._gt is not None else ())

    @property
    def has_lidar(self) -> bool:
        return self._lidar is not None

    def describe_camera(self) -> str:
        w, h = self._native_wh
        return f"{self.topics['camera']} ({self.camera_msgtype.rsplit('/', 1)[-1]}), {w}x{h} px, fx {self._K_native[0, 0]:.2f} px"

    def image(self, index: int) -> np.ndarray:
        """Frame ``index``'s image at its native size, (H, W, 3) uint8 RGB."""
        i = self._check_index(index)
        msg, msgtype = self._message_at(self._camera, i)
        try:
            return decode_image(msg, msgtype)
        except ValueError as e:
            raise DataError(self.path, f"{self._camera.topic}, frame {i}: {e}") from None

    def lidar(self, index: int) -> np.ndarray | None:
        if self._lidar is None:
            return None
        i = self._check_index(index)
        msg, _ = self._message_at(self._lidar, int(self._lidar_pick[i]))
        try:
            return decode_point_cloud(msg)
        except ValueError as e:
            raise DataError(self.path, f"{self._lidar.topic}, frame {i}: {e}") from None

    def __getitem__(self, index: int) -> Frame:
        i = self._check_index(index)
        image = self.image(i)
        K = self._K_native
        native_wh = (image.shape[1], image.shape[0])
        if native_wh != self._native_wh:
            raise DataError(self.path, f"frame {i}: image is {native_wh[0]}x{native_wh[1]} px, CameraInfo says {self._native_wh}")
        if self.options.image_size_wh is not None:
            image = resize_rgb(image, self.options.image_size_wh)
            K = scale_intrinsics(K, native_wh, self.options.image_size_wh)
        return Frame(
            index=i,
            timestamp_s=float(self._timestamps[i]),
            image=image,
            K=K,
            T_cam_body=self.T_cam_body,
            camera_height_m=self.camera_height_m,
            prior=PlanarPose.from_array(self._prior[i]) if self._prior is not None else None,
            ground_truth=PlanarPose.from_array(self._gt[i]) if self._gt is not None else None,
            lidar=self.lidar(i),
            T_lidar_body=self.T_lidar_body,
        )
