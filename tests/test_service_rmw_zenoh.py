"""rmw_zenoh graph tokens: a liveliness subscriber on loopback sees the service's node and subscriptions."""

from __future__ import annotations

import threading
import time

import pytest
from test_service_ingest import _wait

from service.core import ServiceCore
from service.node import ZenohNode
from service.rmw_zenoh import mangle, qos_keyexpr, type_hash
from service.session import free_tcp_port, loopback_session, open_session
from treeslam.config import load_config


def test_type_hash_and_qos_match_rmw_zenohs_documented_examples():
    # rmw_zenoh docs/design.md: the chatter topic's key and the listener's subscription token end in these
    assert type_hash("std_msgs/msg/String") == "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert qos_keyexpr(depth=10) == "::,10:,:,:,,"
    assert qos_keyexpr(depth=7) == "::,7:,:,:,,"
    assert qos_keyexpr() == "::,:,:,:,,"  # all rmw_zenoh defaults (keep last 42)
    assert qos_keyexpr(keep_all=True) == "::2,:,:,:,,"


def _collect(session, key: str):
    import zenoh

    seen: dict[str, str] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:
        with lock:
            seen[str(sample.key_expr)] = "alive" if sample.kind == zenoh.SampleKind.PUT else "gone"

    return session.liveliness().declare_subscriber(key, on_sample, history=True), seen, lock


@pytest.mark.parametrize("key_style", ["rmw_zenoh", "bridge_ros2dds"])
def test_the_rmw_zenoh_preset_announces_node_and_subscriptions(key_style):
    port = free_tcp_port()
    config = load_config(overrides={"service": {"input": {"key_style": key_style, "ros_domain_id": 3}}})
    config.service.session = loopback_session(port)
    core = ServiceCore(config, pipeline=None)
    node = ZenohNode(core).open()
    observer = open_session(loopback_session(connect=[port]))
    try:
        subscriber, seen, lock = _collect(observer, "@ros2_lv/3/**")
        alive_key = f"{config.service.key_prefix}/alive"
        prefix_sub, prefix_seen, prefix_lock = _collect(observer, alive_key)
        assert _wait(lambda: alive_key in prefix_seen), "the service's own liveliness token was not seen"
        if key_style == "bridge_ros2dds":
            time.sleep(0.5)
            assert not seen, f"no rmw_zenoh tokens without the rmw_zenoh preset: {seen}"
            return
        assert _wait(lambda: len(seen) == 4), f"expected a node and 3 subscription tokens, saw {seen}"
        zid = str(node.session.zid())
        by_kind = {}
        for key in seen:
            parts = key.split("/")
            assert parts[:3] == ["@ros2_lv", "3", zid] and parts[3] == "0"
            assert parts[6:9] == ["%", "%", "treeslam"]  # root enclave, root namespace, node name
            by_kind.setdefault(parts[5], []).append(parts)
        assert len(by_kind["NN"]) == 1 and len(by_kind["NN"][0]) == 9 and by_kind["NN"][0][4] == "0"
        subs = {p[9]: p for p in by_kind["MS"]}
        topics = config.sensors.topics
        lidar = subs[mangle("/" + topics.lidar.strip("/"))]
        assert len(lidar) == 13
        assert lidar[10] == "sensor_msgs::msg::dds_::PointCloud2_"
        assert lidar[11] == type_hash("sensor_msgs/msg/PointCloud2") and lidar[11].startswith("RIHS01_") and len(lidar[11]) == 71
        assert lidar[12] == f"::,{config.service.queues.lidar_ring}:,:,:,,"
        assert subs[mangle("/" + topics.imu.strip("/"))][10] == "sensor_msgs::msg::dds_::Imu_"  # /imu/data -> %imu%data
        assert subs[mangle("/" + topics.odom.strip("/"))][10] == "nav_msgs::msg::dds_::Odometry_"
        assert len({p[4] for p in by_kind["MS"]}) == 3  # distinct entity ids
        node.close()
        assert _wait(lambda: set(seen.values()) == {"gone"}), f"tokens not withdrawn on close: {seen}"
    finally:
        node.close()
        observer.close()
