"""rmw_zenoh graph discovery: the liveliness tokens that make our subscriptions visible to ROS 2.

rmw_zenoh builds its graph (``ros2 node list``, ``ros2 topic list``/``info``)
from liveliness tokens under the hermetic ``@ros2_lv`` chunk (rmw_zenoh
``docs/design.md``, "Graph Cache", and ``liveliness_utils.cpp``, the format of
the Jazzy release and later)::

    node:         @ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>
    subscription: @ros2_lv/<domain>/<zid>/<nid>/<eid>/MS/<enclave>/<namespace>/<node>/<topic>/<type>/<type hash>/<qos>

Names are "mangled" (every ``/`` becomes ``%``; the root enclave and
namespace are ``%``); ``<type>`` is the DDS name (``sensor_msgs::msg::dds_::PointCloud2_``);
``<type hash>`` is REP-2016's ``RIHS01_<sha256>``, computed by rosbags from the
Jazzy message definitions; ``<qos>`` is rmw_zenoh's compact QoS, each field
empty when it equals rmw_zenoh's default (reliable, volatile, keep-last 42,
infinite deadline, lifespan and lease, automatic liveliness):
``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``.
"""

from __future__ import annotations

from functools import lru_cache

from service.config import RMW_ZENOH_TYPES, InputConfig
from treeslam.config_base import Topics

ADMIN_SPACE = "@ros2_lv"
NODE_ID = 0
"""Our one node's id in the session (rmw_zenoh numbers nodes and entities per context from 0)."""
MSG_TYPES = {"lidar": "sensor_msgs/msg/PointCloud2", "imu": "sensor_msgs/msg/Imu", "odom": "nav_msgs/msg/Odometry"}
KEEP_ALL = 2
"""RMW_QOS_POLICY_HISTORY_KEEP_ALL."""


def mangle(name: str) -> str:
    """rmw_zenoh's mangling: ``/`` -> ``%`` (so ``/`` alone is ``%``)."""
    return name.replace("/", "%")


@lru_cache(maxsize=None)
def type_hash(msgtype: str) -> str:
    """REP-2016 type hash (``RIHS01_...``) of a Jazzy message type, e.g. ``sensor_msgs/msg/PointCloud2``."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(msgtype)


def qos_keyexpr(depth: int | None = None, keep_all: bool = False) -> str:
    """rmw_zenoh's compact QoS: defaults left empty; keep-last ``depth`` or keep-all history."""
    history = f"{KEEP_ALL}," if keep_all else f",{'' if depth in (None, 42) else depth}"
    return f"::{history}:,:,:,,"


def liveliness_keys(zid: str, input_config: InputConfig, topics: Topics, lidar_depth: int) -> list[str]:
    """The node token and one subscription token per input, for the session ``zid`` (hex)."""
    domain, node = input_config.ros_domain_id, input_config.ros_node_name
    base = f"{ADMIN_SPACE}/{domain}/{zid}/{NODE_ID}"
    names = f"{mangle('/')}/{mangle(input_config.ros_namespace)}/{node}"
    keys = [f"{base}/{NODE_ID}/NN/{names}"]
    for entity_id, kind in enumerate(("lidar", "imu", "odom"), start=NODE_ID + 1):
        topic = "/" + getattr(topics, kind).strip("/")
        # lidar: a ring of lidar_depth scans (keep last); IMU and odometry are never dropped (keep all)
        qos = qos_keyexpr(depth=lidar_depth) if kind == "lidar" else qos_keyexpr(keep_all=True)
        keys.append(f"{base}/{entity_id}/MS/{names}/{mangle(topic)}/{RMW_ZENOH_TYPES[kind]}/{type_hash(MSG_TYPES[kind])}/{qos}")
    return keys
