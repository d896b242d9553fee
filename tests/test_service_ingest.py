"""Live ingest over real Zenoh: ROS 2 CDR (written by rosbags) on rmw_zenoh and bridge keys, and bad input."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from service.core import ServiceCore
from service.ingest import Envelope, IngestQueues
from service.node import ZenohNode
from service.replay import make_pipeline
from service.schema import validate_payload
from service.session import free_tcp_port, loopback_session, open_session
from treeslam.config import load_config

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
T = TYPESTORE.types
HASH = "RIHS01_0000000000000000000000000000000000000000000000000000000000000000"


def _header(stamp: float, frame: str):
    sec = int(np.floor(stamp))
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame)


def cloud_cdr(stamp: float, x_offset: float, nan_rows: int = 0, n_per_tree: int = 400) -> bytes:
    """An HDL-style PointCloud2 (x, y, z, intensity float32, ring uint16, time float32) of 8 trunks and ground."""
    rng = np.random.default_rng(int(stamp * 10))
    centres = np.array([[4, 2], [6, -3], [-3, 5], [-5, -4], [9, 1], [2, -7], [-8, 0], [1, 8]], float)
    angle = rng.uniform(0, 2 * np.pi, (len(centres), n_per_tree))
    height = rng.uniform(-0.8, 2.0, (len(centres), n_per_tree))
    trunks = np.stack([centres[:, :1] + 0.2 * np.cos(angle) - x_offset, centres[:, 1:] + 0.2 * np.sin(angle), height], -1).reshape(-1, 3)
    ground = np.column_stack([rng.uniform(-15, 15, 2000), rng.uniform(-15, 15, 2000), np.full(2000, -0.9)])
    xyz = np.vstack([trunks, ground]).astype(np.float32)
    if nan_rows:
        xyz[:nan_rows] = np.nan
    n = len(xyz)
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"], "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"], "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
    data = np.zeros(n, dtype)
    data["x"], data["y"], data["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    data["intensity"] = 10.0
    data["ring"] = np.arange(n) % 32
    data["time"] = np.linspace(0.0, 0.099, n, dtype=np.float32)
    F = T["sensor_msgs/msg/PointField"]
    fields = [F(name=nm, offset=o, datatype=d, count=1) for nm, o, d in [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]]
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=_header(stamp, "velodyne"), height=1, width=n, fields=fields, is_bigendian=False,
        point_step=22, row_step=22 * n, data=data.view(np.uint8), is_dense=not nan_rows,
    )
    return bytes(TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))


def imu_cdr(stamp: float) -> bytes:
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    msg = T["sensor_msgs/msg/Imu"](
        header=_header(stamp, "imu_link"), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.zeros(9),
        angular_velocity=V(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=np.zeros(9),
    )
    return bytes(TYPESTORE.serialize_cdr(msg, "sensor_msgs/msg/Imu"))


def odom_cdr(stamp: float, x: float) -> bytes:
    G = T
    pose = G["geometry_msgs/msg/PoseWithCovariance"](
        pose=G["geometry_msgs/msg/Pose"](position=G["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0), orientation=G["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        covariance=np.zeros(36),
    )
    twist = G["geometry_msgs/msg/TwistWithCovariance"](
        twist=G["geometry_msgs/msg/Twist"](linear=G["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0), angular=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36),
    )
    msg = G["nav_msgs/msg/Odometry"](header=_header(stamp, "odom"), child_frame_id="base_link", pose=pose, twist=twist)
    return bytes(TYPESTORE.serialize_cdr(msg, "nav_msgs/msg/Odometry"))


def _put(session, key: str, payload: bytes) -> None:
    """Publish reliably: Zenoh's default congestion control drops samples when the link is busy."""
    import zenoh

    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _wait(predicate, timeout: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture(params=["rmw_zenoh", "bridge_ros2dds"])
def live(request):
    """A service (real pipeline, icp mode) on loopback, a publisher session and a pose subscriber."""
    style = request.param
    port = free_tcp_port()
    # icp mode: these tests are about the transport path; the synthetic IMU (at rest) and odometry (1 m/s)
    # disagree on purpose-free details a factor graph would weigh
    config = load_config(overrides={
        # a scan waits up to 2 s (0.25 s by default) for the IMU that covers its sweep: the test that the wait
        # happens sends the late IMU 0.1 s after the scan, which a loaded CI host can stretch past 0.25 s
        "service": {"input": {"key_style": style, "max_payload_bytes": 400_000},
                    "queues": {"lidar_ring": 64, "sync_timeout_s": 2.0}},
        "slam": {"mode": "icp"},
    })
    config.service.session = loopback_session(port)
    core = ServiceCore(config, make_pipeline(config))
    node = ZenohNode(core).open()
    core.start()
    publisher = open_session(loopback_session(connect=[port]))
    poses: list[dict] = []
    sub = publisher.declare_subscriber(f"{config.service.key_prefix}/pose", lambda s: poses.append(json.loads(s.payload.to_bytes())))
    keys = config.service.input.keys(config.sensors.topics)
    # the concrete key a ROS 2 publisher would use (rmw_zenoh appends the type hash)
    keys = {k: v.replace("/**", f"/{HASH}") for k, v in keys.items()}
    # wait until the service's subscribers are known to the publishing session, so nothing is lost
    probes = [publisher.declare_publisher(key) for key in keys.values()]
    assert _wait(lambda: all(p.matching_status.matching for p in probes), timeout=15.0)
    for probe in probes:
        probe.undeclare()
    yield style, core, publisher, keys, poses
    sub.undeclare()
    publisher.close()
    core.stop(timeout=30)
    node.close()


def test_ros2_cdr_on_ros_keys_is_ingested_and_bad_input_is_counted(live):
    style, core, pub, keys, poses = live
    n_scans = 8
    for i in range(n_scans):
        t0 = 100.0 + 0.1 * i
        for j in range(10):  # 100 Hz IMU, then odometry, then the sweep [t0, t0 + 0.099]
            _put(pub, keys["imu"], imu_cdr(t0 + 0.01 * j + 0.01))
        _put(pub, keys["odom"], odom_cdr(t0 + 0.1, 0.1 * (i + 1)))
        _put(pub, keys["lidar"], cloud_cdr(t0, 0.1 * i, nan_rows=50 if i == 3 else 0))
    assert _wait(lambda: core.status()["handled"]["lidar"] == n_scans), core.status()
    assert _wait(lambda: len(poses) == n_scans)
    status = core.status()
    # samples after the last sweep's end (t0 + 0.099) wait for the next scan: one IMU and one odometry
    assert status["handled"]["imu"] == 10 * n_scans - 1 and status["handled"]["odom"] == n_scans - 1, status["errors"]
    assert status["nan_points_dropped"] == 50 and status["dropped_scans"] == 0
    assert [p["seq"] for p in poses] == list(range(1, n_scans + 1))
    assert [round(p["stamp"], 3) for p in poses] == [round(100.0 + 0.1 * i, 3) for i in range(n_scans)]
    for p in poses:
        validate_payload(p, "pose")

    # bad input: every kind is counted, none stops the service
    last_imu = 100.0 + 0.1 * (n_scans - 1) + 0.1
    _put(pub, keys["imu"], b"\x00\x01\x00\x00not-cdr")  # malformed CDR
    _put(pub, keys["lidar"], imu_cdr(200.0))  # wrong type on the lidar key
    _put(pub, keys["lidar"], cloud_cdr(201.0, 0.0, n_per_tree=3000))  # about 580 kB > 400 kB limit
    _put(pub, keys["imu"], imu_cdr(last_imu))  # duplicate of the last IMU sample
    _put(pub, keys["imu"], imu_cdr(50.0))  # backwards in time
    _put(pub, keys["lidar"], cloud_cdr(100.0 + 0.1 * (n_scans - 1), 0.0))  # the last scan again
    _put(pub, keys["lidar"], cloud_cdr(100.0, 0.0))  # an older scan
    _put(pub, keys["lidar"], cloud_cdr(202.0, 0.0, nan_rows=10**6))  # nothing but NaN
    expected = {"decode_error_imu": 1, "decode_error_lidar": 1, "oversized_lidar": 1, "duplicate_imu": 1, "backwards_imu": 1, "duplicate_lidar": 1, "backwards_lidar": 1, "empty_lidar": 1}
    assert _wait(lambda: all(core.status()["rejected"].get(k, 0) >= v for k, v in expected.items())), json.dumps(core.status()["rejected"])
    rejected = core.status()["rejected"]
    assert {k: rejected.get(k, 0) for k in expected} == expected

    # and it still maps: one more good scan goes through
    _put(pub, keys["imu"], imu_cdr(300.0))
    _put(pub, keys["lidar"], cloud_cdr(299.95, 0.9))
    assert _wait(lambda: core.status()["handled"]["lidar"] == n_scans + 1), core.status()


def test_full_lidar_ring_drops_the_oldest_scans_and_counts_them():
    config = load_config(overrides={"service": {"queues": {"lidar_ring": 4}}})
    queues = IngestQueues(config.service.queues)
    for i in range(10):
        queues.push(Envelope("lidar", float(i), payload=bytes([i])))
        queues.push(Envelope("imu", float(i), payload=bytes([i])))
    assert queues.counters["dropped_scans"] == 6
    inertial, first, _ = queues.take(timeout=0.1)
    assert len(inertial) == 10  # IMU is never dropped
    kept = [first.payload[0]] + [queues.take(timeout=0.1)[1].payload[0] for _ in range(3)]
    assert kept == [6, 7, 8, 9]


def test_blocking_push_waits_for_the_worker_instead_of_dropping():
    config = load_config(overrides={"service": {"queues": {"lidar_ring": 2}}})
    queues = IngestQueues(config.service.queues)
    queues.push(Envelope("lidar", 0.0, payload=b"a"), block=True)
    queues.push(Envelope("lidar", 1.0, payload=b"b"), block=True)
    done = threading.Event()
    threading.Thread(target=lambda: (queues.push(Envelope("lidar", 2.0, payload=b"c"), block=True), done.set()), daemon=True).start()
    assert not done.wait(0.3)  # blocked while the ring is full
    assert queues.take(timeout=0.1)[1].payload == b"a"
    assert done.wait(2.0) and queues.counters["dropped_scans"] == 0


def test_a_scan_waits_for_the_imu_that_covers_its_sweep(live):
    style, core, pub, keys, poses = live
    for j in range(6):  # 400.00 .. 400.05
        _put(pub, keys["imu"], imu_cdr(400.0 + 0.01 * j))
    # Zenoh keeps no order across keys: the first IMU must be in before the scan, or the worker (no IMU seen yet,
    # so no inertial stream live) maps the scan without waiting, as it should (a loaded CI host did this once)
    assert _wait(lambda: core.status()["received"]["imu"] == 6), core.status()
    _put(pub, keys["lidar"], cloud_cdr(400.0, 0.0))  # its sweep ends at 400.099
    time.sleep(0.1)  # the rest of the sweep's IMU arrives late, as over a real network
    for j in range(6, 11):  # 400.06 .. 400.10
        _put(pub, keys["imu"], imu_cdr(400.0 + 0.01 * j))
    assert _wait(lambda: core.status()["handled"]["lidar"] == 1), core.status()
    # the pipeline had every IMU sample up to the sweep's end (10), not only the 6 that came first
    assert core.pipeline_stats["imu"] == 10
    assert core.status()["scans_without_full_inertial"] == 0
