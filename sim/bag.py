"""Write simulated sensor streams into ROS1 ``.bag``, ROS2 sqlite3 or ROS2 mcap bags through rosbags.

Topics come from ``sensors.topics``; ``/tf_static`` holds base->lidar and
base->imu from ``sensors.lidar`` / ``sensors.imu`` (written once, before the
first message). Message time in the bag is the event time (a scan's is the end
of its sweep); ``header.stamp`` is the message's own stamp.
"""

from __future__ import annotations

from pathlib import Path

from sim.rosmsg import IMU, ODOMETRY, POINTCLOUD2, TF_MESSAGE, imu_to_ros, odom_to_ros, scan_to_ros, tf_static_to_ros, typestore
from treeslam.config_base import SensorConfig
from treeslam.errors import ConfigError

BAG_FORMATS = ("ros1", "ros2", "mcap")
"""``ros1``: one ``.bag`` file; ``ros2``: a rosbag2 folder with sqlite3 storage; ``mcap``: a rosbag2 folder with mcap storage."""
TF_STATIC_TOPIC = "/tf_static"


class BagWriter:
    """Context manager: ``with BagWriter(path, "mcap", sensors) as w: w.write("scan", t, scan)``."""

    def __init__(self, path: str | Path, fmt: str, sensors: SensorConfig | None = None,
                 gyro_variance: float = 0.0, accel_variance: float = 0.0):
        if fmt not in BAG_FORMATS:
            raise ConfigError(f"unknown bag format {fmt!r}; choose one of {', '.join(BAG_FORMATS)}")
        self.path = Path(path)
        self.fmt = fmt
        self.sensors = sensors if sensors is not None else SensorConfig()
        self.ts = typestore("ros1" if fmt == "ros1" else "ros2")
        self.gyro_variance, self.accel_variance = gyro_variance, accel_variance
        self._writer = None
        self._connections: dict[str, object] = {}
        self._tf_written = False
        self.counts = {"scan": 0, "imu": 0, "odom": 0, "tf_static": 0}

    def __enter__(self) -> "BagWriter":
        if self.fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self._writer = Writer(self.path)
            self._serialize = self.ts.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self.path, version=9, storage_plugin=plugin)
            self._serialize = self.ts.serialize_cdr
        self._writer.open()
        topics = self.sensors.topics
        for kind, topic, msgtype in (("tf_static", TF_STATIC_TOPIC, TF_MESSAGE), ("scan", topics.lidar, POINTCLOUD2),
                                     ("imu", topics.imu, IMU), ("odom", topics.odom, ODOMETRY)):
            extra = {"latching": 1} if (self.fmt == "ros1" and kind == "tf_static") else {}
            self._connections[kind] = self._writer.add_connection(topic, msgtype, typestore=self.ts, **extra)
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def _put(self, kind: str, t: float, msg, msgtype: str) -> None:
        self._writer.write(self._connections[kind], int(round(t * 1e9)), self._serialize(msg, msgtype))
        self.counts[kind] += 1

    def write_tf_static(self, stamp: float) -> None:
        """base->lidar and base->imu at ``stamp`` (s)."""
        s = self.sensors
        msg = tf_static_to_ros(self.ts, stamp, [(s.base_frame, s.lidar_frame, s.lidar.matrix()), (s.base_frame, s.imu_frame, s.imu.matrix())])
        self._put("tf_static", stamp, msg, TF_MESSAGE)
        self._tf_written = True

    def write(self, kind: str, t: float, msg) -> None:
        """One event from ``Simulation.events``: ``kind`` scan/imu/odom, ``t`` bag time (s), a ``slam.types`` message."""
        if not self._tf_written:
            self.write_tf_static(t)
        s = self.sensors
        if kind == "scan":
            self._put(kind, t, scan_to_ros(msg, self.ts, s.lidar_frame), POINTCLOUD2)
        elif kind == "imu":
            self._put(kind, t, imu_to_ros(msg, self.ts, s.imu_frame, self.gyro_variance, self.accel_variance), IMU)
        elif kind == "odom":
            self._put(kind, t, odom_to_ros(msg, self.ts, "odom", s.base_frame), ODOMETRY)
        else:
            raise ValueError(f"unknown event kind {kind!r}")
