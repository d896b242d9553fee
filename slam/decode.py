"""ROS messages (rosbags message objects) to the typed objects of ``slam.types``.

Works on what ``rosbags.highlevel.AnyReader.deserialize`` or
``typestore.deserialize_cdr`` return, for ROS1 and ROS2 alike, so the bag
reader and the Zenoh service decode through the same functions.

PointCloud2 is decoded through a numpy structured dtype built from the
message's own ``fields`` (offsets, datatypes, ``point_step``, ``row_step``,
``is_bigendian``); nothing is hard-coded and nothing loops per point.
"""

from __future__ import annotations

import numpy as np

from slam.types import ImuSample, OdomSample, Scan
from treeslam.errors import InputError

# sensor_msgs/PointField datatypes -> numpy kinds (itemsize implied).
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
TIME_FIELDS = ("time", "t", "timestamp", "time_stamp", "offset_time")
"""Per-point time fields understood, in order of preference: Velodyne ``time`` (float s relative to the
stamp), Ouster ``t`` (uint32 ns relative), Hesai ``timestamp`` (float64 s absolute), Livox ``offset_time``."""
RING_FIELDS = ("ring", "channel")
#: Per-point times larger than this (s) are absolute stamps, not offsets from the header stamp.
ABSOLUTE_TIME_THRESHOLD = 1e5


class DecodeError(InputError):
    """A message is malformed: wrong sizes, unknown field types, missing coordinates."""


def stamp_seconds(header) -> float:
    """ROS header stamp (sec, nanosec) as float seconds."""
    stamp = header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def pointcloud2_dtype(fields, point_step: int, is_bigendian: bool) -> np.dtype:
    """Structured dtype of one point, built from the message's ``fields`` and ``point_step``."""
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in fields:
        kind = POINTFIELD_DTYPES.get(int(f.datatype))
        if kind is None:
            raise DecodeError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        if f.name in names or not f.name:
            continue  # duplicate or unnamed padding fields: keep the first
        count = max(int(f.count), 1)
        names.append(f.name)
        formats.append((order + kind, (count,)) if count > 1 else order + kind)
        offsets.append(int(f.offset))
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})
    except ValueError as exc:
        raise DecodeError(f"PointCloud2 fields do not fit point_step={point_step}: {exc}") from None


def pointcloud2_to_array(msg) -> np.ndarray:
    """All points of a PointCloud2 as a structured array (height*width,), row padding removed."""
    dtype = pointcloud2_dtype(msg.fields, msg.point_step, bool(msg.is_bigendian))
    height, width = int(msg.height), int(msg.width)
    n = height * width
    data = np.frombuffer(msg.data, np.uint8)
    if n == 0:
        return np.zeros(0, dtype)
    row_step = int(msg.row_step) or width * int(msg.point_step)
    if row_step < width * int(msg.point_step):
        raise DecodeError(f"PointCloud2 row_step {row_step} is shorter than width*point_step {width * int(msg.point_step)}")
    if data.size < height * row_step:
        raise DecodeError(f"PointCloud2 data holds {data.size} bytes, expected {height * row_step} (height {height} x row_step {row_step})")
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * int(msg.point_step)]
    return np.ascontiguousarray(rows).view(dtype).reshape(n)


def _per_point_times(cloud: np.ndarray, stamp: float) -> np.ndarray:
    """Per-point times (s) relative to ``stamp``, from whichever time field the cloud has (zeros if none)."""
    names = cloud.dtype.names or ()
    for name in TIME_FIELDS:
        if name not in names:
            continue
        raw = cloud[name]
        if raw.ndim > 1:
            raw = raw[:, 0]
        if raw.dtype.kind in "iu":
            # integer times are nanoseconds: an offset (Ouster t, Livox offset_time) or absolute
            t = raw.astype(np.float64) * 1e-9
        elif raw.dtype == np.float32 and not (raw.size and np.nanmax(np.abs(raw)) > ABSOLUTE_TIME_THRESHOLD):
            return raw.astype(np.float32)  # float32 offsets (Velodyne time): as they are, no float64 round trip
        else:
            t = raw.astype(np.float64)
        if t.size and np.nanmax(np.abs(t)) > ABSOLUTE_TIME_THRESHOLD:
            t = t - stamp
        return t.astype(np.float32)
    return np.zeros(len(cloud), np.float32)


def scan_from_ros(msg) -> Scan:
    """sensor_msgs/PointCloud2 -> ``Scan`` with finite points only (NaN rows of non-dense clouds dropped).

    Per-point times stay relative to the header stamp, whichever end of the sweep the driver stamps
    (negative times mean the stamp is at the end), so the scan's pose is the pose at the header stamp.
    """
    stamp = stamp_seconds(msg.header)
    cloud = pointcloud2_to_array(msg)
    names = cloud.dtype.names or ()
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise DecodeError(f"PointCloud2 lacks the coordinate field(s) {', '.join(missing)} (fields: {', '.join(names) or 'none'})")
    points = np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float32, copy=False)
    times = _per_point_times(cloud, stamp)
    finite = np.isfinite(points)  # per column: ``.all(axis=1)`` over 3 columns and a 2-D boolean index cost ms per scan
    keep = finite[:, 0] & finite[:, 1] & finite[:, 2] & np.isfinite(times)
    dense = bool(keep.all())  # every row finite (the usual case): the fresh arrays as they are, no compaction
    intensity = cloud["intensity"].astype(np.float32) if "intensity" in names else np.zeros(0, np.float32)
    ring_name = next((r for r in RING_FIELDS if r in names), None)
    ring = cloud[ring_name].astype(np.uint16) if ring_name else np.zeros(0, np.uint16)
    if not dense:
        points, times = np.compress(keep, points, axis=0), np.compress(keep, times)
        intensity, ring = (intensity[keep] if len(intensity) else intensity), (ring[keep] if len(ring) else ring)
    return Scan(
        stamp=stamp,
        points=points,
        times=times,
        intensity=intensity,
        ring=ring,
        frame_id=str(msg.header.frame_id),
    )


def _vec3(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], float)


def _quat(q) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w], float)


def imu_from_ros(msg) -> ImuSample:
    """sensor_msgs/Imu -> ``ImuSample``; the orientation is dropped when the driver marks it unknown."""
    cov = np.asarray(msg.orientation_covariance, float)
    quat = _quat(msg.orientation)
    has_orientation = not (cov.size and cov[0] == -1.0) and np.isfinite(quat).all() and np.linalg.norm(quat) > 0.5
    return ImuSample(
        stamp=stamp_seconds(msg.header),
        angular_velocity=_vec3(msg.angular_velocity),
        linear_acceleration=_vec3(msg.linear_acceleration),
        orientation_xyzw=quat / np.linalg.norm(quat) if has_orientation else None,
        frame_id=str(msg.header.frame_id),
    )


def odom_from_ros(msg) -> OdomSample:
    """nav_msgs/Odometry -> ``OdomSample`` (pose in the odometry frame, twist in the child frame)."""
    quat = _quat(msg.pose.pose.orientation)
    norm = np.linalg.norm(quat)
    if not np.isfinite(quat).all() or norm < 0.5:
        raise DecodeError(f"Odometry orientation {quat.tolist()} is not a unit quaternion")
    return OdomSample(
        stamp=stamp_seconds(msg.header),
        position=_vec3(msg.pose.pose.position),
        orientation_xyzw=quat / norm,
        linear_velocity=_vec3(msg.twist.twist.linear),
        angular_velocity=_vec3(msg.twist.twist.angular),
        frame_id=str(msg.header.frame_id),
        child_frame_id=str(msg.child_frame_id),
    )
