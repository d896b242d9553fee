"""Read ROS1 (.bag) and ROS2 (sqlite3, mcap) bags into time-ordered typed events.

``read_events`` opens a bag with ``rosbags.highlevel.AnyReader``, checks the
topics named in ``SensorConfig``, decodes through ``slam.decode`` and yields
``(kind, t, msg)`` with ``kind`` in {"scan", "imu", "odom"}, ``t`` the header
stamp (s) and ``msg`` the typed object.

Order: events are released in the order their data is complete (a scan at its
last point's time, IMU and odometry at their stamp) through a short reorder
buffer, so when the pipeline sees a scan it has already seen the IMU and
odometry covering its sweep. Messages older than what was already released
(beyond the buffer), duplicated stamps and undecodable messages are skipped
and counted in ``BagStats``; nothing is dropped silently.
"""

from __future__ import annotations

import heapq
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from slam.decode import DecodeError, imu_from_ros, odom_from_ros, scan_from_ros
from treeslam.config_base import SensorConfig
from treeslam.errors import InputError

log = logging.getLogger(__name__)

REORDER_WINDOW_S = 0.5
"""How long (s) an event is held back so that later-arriving, earlier-stamped messages can go first."""

_DECODERS = {"scan": scan_from_ros, "imu": imu_from_ros, "odom": odom_from_ros}


@dataclass
class BagStats:
    """What the reader saw and what it skipped, by reason (``decode_error_scan``, ``out_of_order_imu`` ...)."""

    messages: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)

    def as_dict(self) -> dict[str, int]:
        out = {f"read_{k}": int(v) for k, v in self.messages.items()}
        out.update({f"skipped_{k}": int(v) for k, v in self.skipped.items()})
        return out


@dataclass(frozen=True)
class BagInfo:
    """A bag's topics and message counts, and the extrinsics it carries in /tf_static."""

    path: Path
    topics: dict[str, tuple[str, int]]
    """topic -> (message type, count)."""
    counts: dict[str, int]
    """kind ("scan", "imu", "odom") -> message count on the configured topics."""
    T_base_lidar: np.ndarray | None
    T_base_imu: np.ndarray | None
    duration: float


def _open_reader(path: Path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise InputError(f"bag not found: {path}")
    if path.is_file() and path.suffix in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        path = path.parent  # a rosbag2 storage file: open its bag folder
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for unreadable files
        raise InputError(f"{path}: cannot open as a ROS1 or ROS2 bag (truncated or not a bag?): {exc}") from None
    return reader


def _topic_map(sensors: SensorConfig) -> dict[str, str]:
    return {sensors.topics.lidar: "scan", sensors.topics.imu: "imu", sensors.topics.odom: "odom"}


def _check_topics(path: Path, reader, sensors: SensorConfig) -> None:
    found = {c.topic for c in reader.connections}
    if not found or reader.message_count == 0:
        raise InputError(f"{path}: the bag is empty (no messages)")
    lidar = sensors.topics.lidar
    if lidar not in found:
        listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in sorted(reader.connections, key=lambda c: c.topic))
        raise InputError(f"{path}: lidar topic {lidar} not in the bag; topics found: {listing}")
    expected = {lidar: "sensor_msgs/msg/PointCloud2", sensors.topics.imu: "sensor_msgs/msg/Imu", sensors.topics.odom: "nav_msgs/msg/Odometry"}
    for c in reader.connections:
        want = expected.get(c.topic)
        if want is not None and c.msgtype != want:
            raise InputError(f"{path}: topic {c.topic} has type {c.msgtype}, expected {want}")
    for topic in (sensors.topics.imu, sensors.topics.odom):
        if topic not in found:
            log.warning("%s: topic %s not in the bag; mapping without it", path, topic)


def _tf_static_extrinsics(reader, sensors: SensorConfig) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``T_base_lidar`` and ``T_base_imu`` chained from /tf_static edges, None where the chain is missing."""
    from treeslam.geometry import se3_from_quat

    conns = [c for c in reader.connections if c.topic == "/tf_static"]
    if not conns:
        return None, None
    edges: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
    for conn, _, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        for tf in msg.transforms:
            tr, q = tf.transform.translation, tf.transform.rotation
            edges[tf.child_frame_id.lstrip("/")] = (
                tf.header.frame_id.lstrip("/"),
                se3_from_quat([tr.x, tr.y, tr.z], [q.x, q.y, q.z, q.w]),
            )

    def chain(frame: str) -> np.ndarray | None:
        T = np.eye(4)
        seen = set()
        while frame != sensors.base_frame:
            if frame not in edges or frame in seen:
                return None
            seen.add(frame)
            parent, T_parent_child = edges[frame]
            T = T_parent_child @ T
            frame = parent
        return T

    return chain(sensors.lidar_frame), chain(sensors.imu_frame)


def bag_info(bag_path: str | Path, sensors: SensorConfig) -> BagInfo:
    """Open a bag, check its topics (clear ``InputError`` otherwise) and read its /tf_static."""
    path = Path(bag_path)
    reader = _open_reader(path)
    try:
        _check_topics(path, reader, sensors)
        topics = {c.topic: (c.msgtype, int(c.msgcount)) for c in reader.connections}
        kinds = _topic_map(sensors)
        counts = Counter()
        for c in reader.connections:
            if c.topic in kinds:
                counts[kinds[c.topic]] += int(c.msgcount)
        T_lidar, T_imu = _tf_static_extrinsics(reader, sensors) if sensors.use_tf_static else (None, None)
        duration = (reader.end_time - reader.start_time) * 1e-9
    finally:
        reader.close()
    return BagInfo(path, topics, dict(counts), T_lidar, T_imu, duration)


def bag_extrinsics(info: BagInfo, sensors: SensorConfig):
    """``Extrinsics`` from the bag's /tf_static where it has them, else from ``SensorConfig``."""
    from slam.frame import Extrinsics

    defaults = Extrinsics.from_sensors(sensors)
    return Extrinsics(
        info.T_base_lidar if info.T_base_lidar is not None else defaults.T_base_lidar,
        info.T_base_imu if info.T_base_imu is not None else defaults.T_base_imu,
    )


def read_events(bag_path: str | Path, sensors: SensorConfig, stats: BagStats | None = None) -> Iterator[tuple[str, float, object]]:
    """Yield ``(kind, t, msg)`` from a bag in data-complete order; skips are counted in ``stats``."""
    path = Path(bag_path)
    stats = stats if stats is not None else BagStats()
    kinds = _topic_map(sensors)
    reader = _open_reader(path)
    try:
        _check_topics(path, reader, sensors)
        conns = [c for c in reader.connections if c.topic in kinds]
        heap: list[tuple[float, int, str, float, object]] = []
        last_stamp: dict[str, float] = {}
        released = -np.inf
        seq = 0
        messages = reader.messages(connections=conns)
        while True:
            try:
                item = next(messages)
            except StopIteration:
                break
            except Exception as exc:  # a truncated chunk, a bad record
                raise InputError(f"{path}: the bag is truncated or corrupt after {sum(stats.messages.values())} messages: {exc}") from None
            conn, _, raw = item
            kind = kinds[conn.topic]
            stats.messages[kind] += 1
            try:
                msg = _DECODERS[kind](reader.deserialize(raw, conn.msgtype))
            except DecodeError as exc:
                stats.skipped[f"decode_error_{kind}"] += 1
                log.warning("%s: skipped a %s message: %s", path, kind, exc)
                continue
            except Exception as exc:  # CDR that does not deserialize
                stats.skipped[f"decode_error_{kind}"] += 1
                log.warning("%s: skipped an undecodable %s message: %s", path, kind, exc)
                continue
            t = float(msg.stamp)
            if t <= last_stamp.get(kind, -np.inf):
                stats.skipped[f"out_of_order_{kind}"] += 1
                continue
            ready = msg.t_end if kind == "scan" else t
            if ready < released:
                stats.skipped[f"out_of_order_{kind}"] += 1
                continue
            last_stamp[kind] = t
            heapq.heappush(heap, (ready, seq, kind, t, msg))
            seq += 1
            while heap and heap[0][0] < ready - REORDER_WINDOW_S:
                released, _, k, tt, m = heapq.heappop(heap)
                yield k, tt, m
        while heap:
            released, _, k, tt, m = heapq.heappop(heap)
            yield k, tt, m
    finally:
        reader.close()
