"""A real ``treeslam serve`` subprocess, fed simulated ROS 2 CDR over Zenoh, killed with SIGKILL mid-stream.

After the restart every tree a subscriber saw before the kill is served again
with the same id and a seq no older than the one seen; new updates continue
the seq; SIGTERM then drains and exits 0.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service.client import TreeClient
from service.session import free_tcp_port, loopback_session, open_session
from treeslam.errors import ServiceError

REPO = Path(__file__).resolve().parents[1]


def _start_service(config_path: Path, log_path: Path) -> subprocess.Popen:
    log = open(log_path, "ab")
    return subprocess.Popen(
        [str(Path(sys.executable).with_name("treeslam")), "-v", "serve", "--config", str(config_path)],
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
    )


def _wait_for_status(client: TreeClient, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return client.status()
        except ServiceError:
            time.sleep(0.2)
    raise AssertionError("the service did not answer its status query in time")


def _publish(stop: threading.Event, port: int, topics, rate: float) -> None:
    """Simulated sensors as ROS 2 CDR on zenoh-bridge-ros2dds keys, paced at ``rate`` x real time."""
    import zenoh
    from sim.api import simulate_events
    from sim.rosmsg import imu_to_ros, odom_to_ros, scan_to_ros, typestore

    ts = typestore("ros2")
    encode = {
        "scan": (topics.lidar.strip("/"), scan_to_ros, "sensor_msgs/msg/PointCloud2"),
        "imu": (topics.imu.strip("/"), imu_to_ros, "sensor_msgs/msg/Imu"),
        "odom": (topics.odom.strip("/"), odom_to_ros, "nav_msgs/msg/Odometry"),
    }
    session = open_session(loopback_session(connect=[port]))
    try:
        wall0 = t0 = None
        for kind, t, msg in simulate_events(site="young", duration=60.0, seed=5):
            if stop.is_set():
                break
            if wall0 is None:
                wall0, t0 = time.monotonic(), t
            delay = wall0 + (t - t0) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            key, to_ros, msgtype = encode[kind]
            session.put(key, bytes(ts.serialize_cdr(to_ros(msg, ts), msgtype)), congestion_control=zenoh.CongestionControl.BLOCK)
    finally:
        session.close()


@pytest.mark.parametrize("mode", ["icp", "graph"])
def test_kill_9_then_restart_loses_no_published_tree(tmp_path, mode):
    from treeslam.config import load_config

    port = free_tcp_port()
    state_dir = tmp_path / "state"
    config_path = tmp_path / "service.yaml"
    config_path.write_text(
        "service:\n"
        f"  session: {{mode: peer, listen: ['tcp/127.0.0.1:{port}'], multicast_scouting: false}}\n"
        f"  state: {{dir: '{state_dir}', checkpoint_interval_s: 1.0}}\n"
        "  live_trees_interval_s: 2.0\n"
        f"slam: {{mode: {mode}}}\n"  # icp: trees from the DBH library on the map every 2 s; graph: landmark updates
    )
    config = load_config(config_path)
    prefix = config.service.key_prefix
    log_path = tmp_path / "serve.log"
    service = _start_service(config_path, log_path)
    stop = threading.Event()
    publisher = None
    try:
        client = TreeClient(prefix=prefix, session=loopback_session(connect=[port]), timeout=3.0)
        _wait_for_status(client, 30)
        seen: dict[int, dict] = {}
        lock = threading.Lock()

        def on_tree(tree: dict) -> None:
            with lock:
                if tree["seq"] > seen.get(tree["id"], {"seq": 0})["seq"]:
                    seen[tree["id"]] = tree

        client.subscribe(on_tree)
        time.sleep(0.3)
        publisher = threading.Thread(target=_publish, args=(stop, port, config.sensors.topics, 1.0), daemon=True)
        publisher.start()
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and len(seen) < 3 and service.poll() is None:
            time.sleep(0.2)
        assert service.poll() is None, log_path.read_text()[-3000:]
        assert len(seen) >= 3, f"no trees published within 90 s; service log:\n{log_path.read_text()[-3000:]}"

        os.kill(service.pid, signal.SIGKILL)  # mid-stream: the publisher is still sending
        service.wait(timeout=10)
        assert service.returncode == -signal.SIGKILL
        time.sleep(0.5)
        with lock:
            before = dict(seen)

        service = _start_service(config_path, log_path)
        _wait_for_status(client, 30)
        stored = {t["id"]: t for t in client.query()}
        missing = sorted(set(before) - set(stored))
        assert not missing, f"published trees lost by the crash: {missing}"
        for tree_id, tree in before.items():
            assert stored[tree_id]["seq"] >= tree["seq"]
            if stored[tree_id]["seq"] == tree["seq"]:
                assert stored[tree_id] == tree  # the very payload that was published
        status = client.status()
        assert status["tree_seq"] >= max(t["seq"] for t in before.values())
        assert status["state"]["resumed"], "the pipeline checkpoint was not restored"

        # mapping goes on from the checkpoint: new updates keep the ids of the trees already published
        seq_at_restart = status["tree_seq"]
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and client.status()["tree_seq"] <= seq_at_restart and publisher.is_alive():
            time.sleep(0.3)
        after = client.query()
        assert max(t["seq"] for t in after) > seq_at_restart, f"no tree update after the restart: {client.status()}\n{log_path.read_text()[-3000:]}"
        # a tree seen before the kill that is still on the map keeps its id: among the trees within 0.3 m of it
        # is one with its id (a second detection of the same stem may sit beside it with a new id)
        after_xy = np.array([[t["x"], t["y"]] for t in after])
        for tree_id, tree in before.items():
            dist = np.hypot(after_xy[:, 0] - tree["x"], after_xy[:, 1] - tree["y"])
            near_ids = [after[i]["id"] for i in np.nonzero(dist < 0.3)[0]]
            if near_ids:
                assert tree_id in near_ids, f"tree {tree_id} came back as tree(s) {near_ids}"

        stop.set()
        publisher.join(timeout=30)
        service.send_signal(signal.SIGTERM)
        assert service.wait(timeout=60) == 0, log_path.read_text()[-3000:]
        assert "stopped after" in log_path.read_text()
        assert "first scan after the restore" in log_path.read_text()  # the input lost in the crash is logged
        client.close()
    finally:
        stop.set()
        if service.poll() is None:
            service.kill()
            service.wait(timeout=10)
