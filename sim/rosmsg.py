"""Typed sensor messages (``slam.types``) to rosbags message objects: the inverse of ``slam.decode``.

Used by the simulator to write bags and by tests to publish CDR payloads::

    ts = typestore("ros2")
    msg = scan_to_ros(scan, ts, "velodyne")
    payload = ts.serialize_cdr(msg, POINTCLOUD2)

PointCloud2 layout (Velodyne driver convention, little-endian, 22 bytes a point):
``x, y, z, intensity`` float32 at 0/4/8/12, ``ring`` uint16 at 16, ``time``
float32 at 18 (seconds after ``header.stamp``, the start of the sweep).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from slam.types import ImuSample, OdomSample, Scan
from treeslam.errors import ConfigError
from treeslam.geometry import quat_from_se3

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

POINT_DTYPE = np.dtype({
    "names": ["x", "y", "z", "intensity", "ring", "time"],
    "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
    "offsets": [0, 4, 8, 12, 16, 18],
    "itemsize": 22,
})
"""One PointCloud2 point as written by the simulator."""
_POINTFIELD_TYPES = {"<f4": 7, "<u2": 4}  # sensor_msgs/PointField FLOAT32, UINT16

_TF_MESSAGE_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"


@lru_cache(maxsize=None)
def typestore(kind: str = "ros2"):
    """The rosbags typestore for ``ros1`` (Noetic, plus tf2_msgs) or ``ros2`` (Humble; also for mcap)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if kind == "ros1":
        store = get_typestore(Stores.ROS1_NOETIC)
        if TF_MESSAGE not in store.types:
            store.register(get_types_from_msg(_TF_MESSAGE_ROS1, TF_MESSAGE))
        return store
    if kind in ("ros2", "mcap"):
        return get_typestore(Stores.ROS2_HUMBLE)
    raise ConfigError(f"unknown ROS flavour {kind!r}; choose ros1 or ros2")


def _time(ts, stamp: float):
    sec = int(np.floor(stamp))
    nanosec = int(round((stamp - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(ts, stamp: float, frame_id: str):
    Header = ts.types["std_msgs/msg/Header"]
    if "seq" in Header.__dataclass_fields__:  # ROS1
        return Header(seq=0, stamp=_time(ts, stamp), frame_id=frame_id)
    return Header(stamp=_time(ts, stamp), frame_id=frame_id)


def _vector3(ts, v):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(ts, q):
    return ts.types["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def scan_points(scan: Scan) -> np.ndarray:
    """The scan as a structured array of ``POINT_DTYPE`` (missing intensity/ring become zeros)."""
    cloud = np.zeros(len(scan), POINT_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = scan.points[:, 0], scan.points[:, 1], scan.points[:, 2]
    cloud["time"] = scan.times
    if len(scan.intensity):
        cloud["intensity"] = scan.intensity
    if len(scan.ring):
        cloud["ring"] = scan.ring
    return cloud


def scan_to_ros(scan: Scan, ts, frame_id: str | None = None):
    """``Scan`` -> ``sensor_msgs/msg/PointCloud2`` (an unordered cloud: height 1, dense)."""
    PointField = ts.types["sensor_msgs/msg/PointField"]
    fields = [
        PointField(name=name, offset=POINT_DTYPE.fields[name][1], datatype=_POINTFIELD_TYPES[POINT_DTYPE.fields[name][0].str], count=1)
        for name in POINT_DTYPE.names
    ]
    data = scan_points(scan).view(np.uint8).reshape(-1)
    return ts.types[POINTCLOUD2](
        header=_header(ts, scan.stamp, frame_id or scan.frame_id),
        height=1,
        width=len(scan),
        fields=fields,
        is_bigendian=False,
        point_step=POINT_DTYPE.itemsize,
        row_step=POINT_DTYPE.itemsize * len(scan),
        data=data,
        is_dense=True,
    )


def imu_to_ros(sample: ImuSample, ts, frame_id: str | None = None, gyro_variance: float = 0.0, accel_variance: float = 0.0):
    """``ImuSample`` -> ``sensor_msgs/msg/Imu``; no orientation is marked with covariance[0] = -1 (ROS convention)."""
    orientation_cov = np.zeros(9)
    if sample.orientation_xyzw is None:
        quat = (0.0, 0.0, 0.0, 1.0)
        orientation_cov[0] = -1.0
    else:
        quat = sample.orientation_xyzw
    return ts.types[IMU](
        header=_header(ts, sample.stamp, frame_id or sample.frame_id),
        orientation=_quaternion(ts, quat),
        orientation_covariance=orientation_cov,
        angular_velocity=_vector3(ts, sample.angular_velocity),
        angular_velocity_covariance=np.diag([gyro_variance] * 3).reshape(-1).astype(float),
        linear_acceleration=_vector3(ts, sample.linear_acceleration),
        linear_acceleration_covariance=np.diag([accel_variance] * 3).reshape(-1).astype(float),
    )


def odom_to_ros(sample: OdomSample, ts, frame_id: str | None = None, child_frame_id: str | None = None):
    """``OdomSample`` -> ``nav_msgs/msg/Odometry`` (pose in the odometry frame, twist in the base frame)."""
    t = ts.types
    pose = t["geometry_msgs/msg/PoseWithCovariance"](
        pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](**dict(zip("xyz", map(float, sample.position)))),
                                         orientation=_quaternion(ts, sample.orientation_xyzw)),
        covariance=np.zeros(36),
    )
    twist = t["geometry_msgs/msg/TwistWithCovariance"](
        twist=t["geometry_msgs/msg/Twist"](linear=_vector3(ts, sample.linear_velocity), angular=_vector3(ts, sample.angular_velocity)),
        covariance=np.zeros(36),
    )
    return t[ODOMETRY](header=_header(ts, sample.stamp, frame_id or sample.frame_id),
                       child_frame_id=child_frame_id or sample.child_frame_id, pose=pose, twist=twist)


def tf_static_to_ros(ts, stamp: float, transforms: list[tuple[str, str, np.ndarray]]):
    """``tf2_msgs/msg/TFMessage`` of ``(parent_frame, child_frame, T_parent_child)`` triples (4x4)."""
    t = ts.types
    items = []
    for parent, child, T in transforms:
        T = np.asarray(T, float)
        items.append(t["geometry_msgs/msg/TransformStamped"](
            header=_header(ts, stamp, parent),
            child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=_vector3(ts, T[:3, 3]), rotation=_quaternion(ts, quat_from_se3(T))),
        ))
    return t[TF_MESSAGE](transforms=items)
