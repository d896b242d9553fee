"""Config section ``service``: the Zenoh session, key expressions, queues and checkpoints."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from treeslam.config_base import StrictModel, Topics

RMW_ZENOH_TYPES = {
    "lidar": "sensor_msgs::msg::dds_::PointCloud2_",
    "imu": "sensor_msgs::msg::dds_::Imu_",
    "odom": "nav_msgs::msg::dds_::Odometry_",
}
"""DDS-mangled type names rmw_zenoh puts in its data key expressions."""


class SessionConfig(StrictModel):
    """How the service joins Zenoh: embedded peer (default), or client/router with endpoints."""

    mode: Literal["peer", "client", "router"] = "peer"
    """Zenoh mode: ``peer`` needs no router; ``client`` connects to a router given in ``connect``."""
    listen: list[str] = []
    """Endpoints to listen on, e.g. ``tcp/0.0.0.0:7447``; empty lets Zenoh choose (peer) or listen nowhere."""
    connect: list[str] = []
    """Endpoints to connect to, e.g. ``tcp/router:7447``; required in client mode unless scouting finds one."""
    multicast_scouting: bool = True
    """Discover peers/routers by UDP multicast on the LAN; turn off for explicit endpoints only."""
    zenoh_config: dict[str, Any] = {}
    """Raw Zenoh config merged last (key path -> value, e.g. ``transport/link/tls/root_ca_certificate``
    or ``access_control``): TLS, access control and anything else Zenoh itself understands."""


class InputConfig(StrictModel):
    """Where sensor data arrives: ROS 2 over rmw_zenoh, zenoh-bridge-ros2dds, or explicit keys."""

    key_style: Literal["bridge_ros2dds", "rmw_zenoh"] = "bridge_ros2dds"
    """``bridge_ros2dds``: key = ROS topic without the leading slash; ``rmw_zenoh``:
    ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<type hash>`` (the hash is matched by ``**``)."""
    ros_domain_id: int = Field(0, ge=0, le=232)
    """ROS_DOMAIN_ID, the first chunk of rmw_zenoh key expressions."""
    ros_liveliness: bool = True
    """With ``key_style: rmw_zenoh``: declare rmw_zenoh liveliness tokens (a node and its three
    subscriptions, ``service.rmw_zenoh``) so ``ros2 node list`` / ``ros2 topic info`` see the service."""
    ros_node_name: str = Field("treeslam", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    """The ROS node name those tokens announce."""
    ros_namespace: str = Field("/", pattern=r"^/([A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*)?$")
    """The node's ROS namespace (``/`` or ``/a/b``)."""
    lidar_key: str | None = None
    """Explicit key expression for PointCloud2 (overrides ``key_style``); None derives it from ``sensors.topics.lidar``."""
    imu_key: str | None = None
    """Explicit key expression for Imu; None derives it from ``sensors.topics.imu``."""
    odom_key: str | None = None
    """Explicit key expression for Odometry; None derives it from ``sensors.topics.odom``."""
    max_payload_bytes: int = Field(16 * 1024 * 1024, gt=0)
    """Payloads larger than this (bytes) are rejected and counted; an HDL-32 cloud is about 2-3 MB."""

    def keys(self, topics: Topics) -> dict[str, str]:
        """The three input key expressions, ``{"lidar": ..., "imu": ..., "odom": ...}``."""
        explicit = {"lidar": self.lidar_key, "imu": self.imu_key, "odom": self.odom_key}
        out: dict[str, str] = {}
        for kind in ("lidar", "imu", "odom"):
            if explicit[kind]:
                out[kind] = explicit[kind]
                continue
            topic = getattr(topics, kind).strip("/")
            if self.key_style == "rmw_zenoh":
                out[kind] = f"{self.ros_domain_id}/{topic}/{RMW_ZENOH_TYPES[kind]}/**"
            else:
                out[kind] = topic
        return out


class QueueConfig(StrictModel):
    """Bounded hand-over from Zenoh callbacks to the one worker thread."""

    lidar_ring: int = Field(10, ge=1, le=1000)
    """Scans waiting for the worker; when full the oldest is dropped (and counted). 10 = 1 s at 10 Hz: a graph
    keyframe (trunk detection, ISAM2) takes the pipeline 0.2-0.4 s, a normal scan 40-60 ms, so a backlog
    drains at about 0.5 s per second and two close spikes fit (``docs/service.md``, "Dropped scans")."""
    inertial_warn_depth: int = Field(20000, ge=1)
    """IMU/odometry are never dropped; above this depth (messages) the status reports a backlog warning."""
    sync_timeout_s: float = Field(0.25, ge=0.0, le=5.0)
    """How long (s) a scan waits for IMU/odometry covering its sweep end before it is processed anyway."""


class StateConfig(StrictModel):
    """Crash-safe state on disk (SQLite in WAL mode)."""

    dir: str | None = None
    """Folder for ``state.sqlite``; None keeps no state (nothing survives a restart)."""
    checkpoint_interval_s: float = Field(5.0, gt=0.0, le=3600.0)
    """Seconds between pipeline checkpoints; tree updates are committed before they are published."""


class ServiceConfig(StrictModel):
    """Zenoh service parameters."""

    vehicle: str = Field("husky", pattern=r"^[A-Za-z0-9_\-]+$")
    """Vehicle name, part of the default key prefix ``treeslam/<vehicle>``."""
    prefix: str | None = None
    """Key prefix of every output; None derives ``treeslam/<vehicle>``."""
    session: SessionConfig = SessionConfig()
    input: InputConfig = InputConfig()
    queues: QueueConfig = QueueConfig()
    state: StateConfig = StateConfig()
    live_trees_interval_s: float = Field(10.0, ge=0.0)
    """icp mode (no landmarks): every this many seconds the worker runs the DBH library on the map so far
    and publishes the trees that changed, ids kept by nearest stem; 0 turns it off. Graph mode publishes
    landmark updates per keyframe instead."""
    query_limit: int = Field(10000, ge=1)
    """Most trees one query returns (a ``limit=`` parameter may ask for fewer)."""

    @property
    def key_prefix(self) -> str:
        """The effective output prefix (no trailing slash)."""
        return (self.prefix or f"treeslam/{self.vehicle}").strip("/")
