"""Write a drive log as a ROS bag that :class:`sequences.ros_bag.RosBagLog` reads back to the same frames.

``OUT.bag`` is ROS 1, ``OUT.mcap`` a bare MCAP file, anything else a ROS 2 bag folder (MCAP or sqlite3 storage).
Topics: ``/camera/image_raw`` (rgb8, or PNG on ``/camera/image_raw/compressed``), ``/camera/camera_info``,
``/gps/fix`` + ``/imu/data`` (the log's prior), ``/ground_truth/fix`` + ``/ground_truth/imu`` (its ground truth),
``/velodyne_points`` (its lidar), ``/tf_static`` (``base_footprint`` -> ``base_link`` -> ``camera_optical``,
``velodyne``). The log must be opened at its images' native size (the CameraInfo states that size).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sequences.drive_log import DriveLog
from sequences.errors import DataError
from sequences.geometry import invert_transform, matrix_to_quaternion_xyzw, yaw_to_quaternion_xyzw

CAMERA_FRAME, LIDAR_FRAME, BASE_FRAME, FOOTPRINT_FRAME = "camera_optical", "velodyne", "base_link", "base_footprint"
_TF_MESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms\n"


class MessageFactory:
    """Builds ROS 1 or ROS 2 messages from one typestore and serializes them."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        self.store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.store.types:
            self.store.register(get_types_from_msg(_TF_MESSAGE_DEF, "tf2_msgs/msg/TFMessage"))

    def make(self, msgtype: str, **fields: Any) -> Any:
        return self.store.types[msgtype](**fields)

    def serialize(self, msg: Any) -> bytes:
        return self.store.serialize_ros1(msg, msg.__msgtype__) if self.ros1 else self.store.serialize_cdr(msg, msg.__msgtype__)

    def header(self, t_s: float, frame_id: str) -> Any:
        sec = int(np.floor(t_s))
        nanosec = min(int(round((t_s - sec) * 1e9)), 999_999_999)
        stamp = self.make("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
        extra = {"seq": 0} if self.ros1 else {}
        return self.make("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id, **extra)

    def quaternion(self, q_xyzw: np.ndarray) -> Any:
        x, y, z, w = (float(v) for v in q_xyzw)
        return self.make("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)

    def vector(self, v: np.ndarray) -> Any:
        return self.make("geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def transform(self, t_s: float, parent: str, child: str, T_parent_child: np.ndarray) -> Any:
        tf = self.make(
            "geometry_msgs/msg/Transform",
            translation=self.vector(T_parent_child[:3, 3]),
            rotation=self.quaternion(matrix_to_quaternion_xyzw(T_parent_child[:3, :3])[0]),
        )
        return self.make("geometry_msgs/msg/TransformStamped", header=self.header(t_s, parent), child_frame_id=child, transform=tf)

    def image(self, t_s: float, rgb: np.ndarray, compressed: bool) -> Any:
        header = self.header(t_s, CAMERA_FRAME)
        if compressed:
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if not ok:
                raise ValueError("PNG encoding failed")
            return self.make("sensor_msgs/msg/CompressedImage", header=header, format="png", data=png.ravel())
        h, w = rgb.shape[:2]
        return self.make(
            "sensor_msgs/msg/Image",
            header=header,
            height=h,
            width=w,
            encoding="rgb8",
            is_bigendian=0,
            step=3 * w,
            data=np.ascontiguousarray(rgb).ravel(),
        )

    def camera_info(self, t_s: float, K: np.ndarray, size_wh: tuple[int, int]) -> Any:
        P = np.hstack([K, np.zeros((3, 1))])
        roi = self.make("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        matrices = (np.zeros(5), K.ravel(), np.eye(3).ravel(), P.ravel())
        return self.make(
            "sensor_msgs/msg/CameraInfo",
            header=self.header(t_s, CAMERA_FRAME),
            height=size_wh[1],
            width=size_wh[0],
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **{n: np.asarray(m, np.float64) for n, m in zip(names, matrices)},
        )

    def fix(self, t_s: float, lat_deg: float, lon_deg: float) -> Any:
        status = self.make("sensor_msgs/msg/NavSatStatus", status=0, service=1)
        return self.make(
            "sensor_msgs/msg/NavSatFix",
            header=self.header(t_s, BASE_FRAME),
            status=status,
            latitude=float(lat_deg),
            longitude=float(lon_deg),
            altitude=0.0,
            position_covariance=np.zeros(9),
            position_covariance_type=0,
        )

    def imu(self, t_s: float, yaw_rad: float) -> Any:
        unknown = np.zeros(9)
        unknown[0] = -1.0  # REP 145: -1 in the first element marks a quantity the message does not carry
        return self.make(
            "sensor_msgs/msg/Imu",
            header=self.header(t_s, BASE_FRAME),
            orientation=self.quaternion(yaw_to_quaternion_xyzw(np.array([yaw_rad]))[0]),
            orientation_covariance=np.zeros(9),
            angular_velocity=self.vector(np.zeros(3)),
            angular_velocity_covariance=unknown,
            linear_acceleration=self.vector(np.zeros(3)),
            linear_acceleration_covariance=unknown.copy(),
        )

    def point_cloud(self, t_s: float, points: np.ndarray) -> Any:
        fields = [self.make("sensor_msgs/msg/PointField", name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyz")]
        fields.append(self.make("sensor_msgs/msg/PointField", name="intensity", offset=12, datatype=7, count=1))
        data = np.ascontiguousarray(points[:, :4], dtype="<f4")
        return self.make(
            "sensor_msgs/msg/PointCloud2",
            header=self.header(t_s, LIDAR_FRAME),
            height=1,
            width=len(data),
            fields=fields,
            is_bigendian=False,
            point_step=16,
            row_step=16 * len(data),
            data=data.view(np.uint8).ravel(),
            is_dense=True,
        )


def _static_transforms(m: MessageFactory, log: DriveLog, t_s: float) -> Any:
    T_base_cam = invert_transform(log.T_cam_body)
    T_foot_base = np.eye(4)
    T_foot_base[2, 3] = log.camera_height_m - T_base_cam[2, 3]  # puts the camera at its height above the road
    transforms = [m.transform(t_s, FOOTPRINT_FRAME, BASE_FRAME, T_foot_base), m.transform(t_s, BASE_FRAME, CAMERA_FRAME, T_base_cam)]
    if log.has_lidar and log.T_lidar_body is not None:
        transforms.append(m.transform(t_s, BASE_FRAME, LIDAR_FRAME, invert_transform(log.T_lidar_body)))
    return m.make("tf2_msgs/msg/TFMessage", transforms=transforms)


def _open_writer(path: Path, storage: str, m: MessageFactory):
    if m.ros1:
        from rosbags.rosbag1 import Writer as Writer1

        return Writer1(path)
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    return Writer(path, version=9, storage_plugin=plugin)


def write_drive_bag(log: DriveLog, out: Path, storage: str = "mcap", compressed: bool = False, frames: int | None = None) -> Path:
    """Write the first ``frames`` frames of ``log`` (all: None) as a ROS bag at ``out``; nothing is left half-written."""
    out = Path(out)
    if out.exists():
        raise DataError(out, "exists; the bag writer does not overwrite")
    if storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage {storage!r}; expected mcap or sqlite3")
    m = MessageFactory(ros1=out.suffix == ".bag")
    n = len(log) if frames is None else min(frames, len(log))
    priors, gt = log.prior_poses(), log.ground_truth_poses()
    staging = out.with_name(out.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.unlink(missing_ok=True)
    bag_path = staging if out.suffix != ".mcap" else staging / "bag"
    staging.mkdir(parents=True) if out.suffix == ".mcap" else None
    try:
        with _open_writer(bag_path, storage, m) as writer:
            topics: dict[str, Any] = {}

            def write(topic: str, msg: Any, t_s: float) -> None:
                if topic not in topics:
                    topics[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=m.store)
                writer.write(topics[topic], int(round(t_s * 1e9)), m.serialize(msg))

            t0 = float(log.timestamps_s[0])
            write("/tf_static", _static_transforms(m, log, t0), t0)
            for i in range(n):
                frame = log[i]
                t = frame.timestamp_s
                image_topic = "/camera/image_raw/compressed" if compressed else "/camera/image_raw"
                write(image_topic, m.image(t, frame.image, compressed), t)
                write("/camera/camera_info", m.camera_info(t, frame.K, frame.image_size_wh), t)
                for name, poses in (("/gps", priors), ("/ground_truth", gt)):
                    if poses is None:
                        continue
                    lat, lon = log.local_frame.to_latlon(poses[i, 0], poses[i, 1])
                    write(f"{name}/fix", m.fix(t, float(lat), float(lon)), t)
                    write(f"{name}/imu" if name == "/ground_truth" else "/imu/data", m.imu(t, float(poses[i, 2])), t)
                if frame.lidar is not None:
                    write("/velodyne_points", m.point_cloud(t, frame.lidar), t)
        if out.suffix == ".mcap":
            (next(bag_path.glob("*.mcap"))).rename(out)
            shutil.rmtree(staging)
        else:
            staging.rename(out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True) if staging.is_dir() else staging.unlink(missing_ok=True)
        raise
    return out
