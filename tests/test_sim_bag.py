"""Bags in all three formats round-trip through rosbags' AnyReader; a seed reproduces its run exactly."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from sim.run import BAG_NAMES, Simulation, make_config, write_run
from sim.rosmsg import POINT_DTYPE, scan_to_ros, typestore
from slam.decode import imu_from_ros, odom_from_ros, scan_from_ros
from treeslam.config import load_config

CONFIG = dict(site="mature", duration_s=0.5, seed=7)


@pytest.fixture(scope="module")
def simulation():
    return Simulation(make_config(**CONFIG))


@pytest.fixture(scope="module")
def events(simulation):
    return list(simulation.events())


def _read(path):
    out = {}
    with AnyReader([path]) as reader:
        conns = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return conns, out


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_bag_round_trips_with_types_counts_and_fields(tmp_path, fmt, simulation, events):
    summary = write_run(tmp_path / "run", simulation.config, fmt=fmt)
    assert summary.bag == tmp_path / "run" / BAG_NAMES[fmt]
    conns, msgs = _read(summary.bag)
    assert conns == {
        "/tf_static": ("tf2_msgs/msg/TFMessage", 1),
        "/velodyne_points": ("sensor_msgs/msg/PointCloud2", 5),
        "/imu/data": ("sensor_msgs/msg/Imu", 101),
        "/odometry/wheel": ("nav_msgs/msg/Odometry", 26),
    }
    cloud = msgs["/velodyne_points"][0][1]
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]
    assert cloud.point_step == 22 and cloud.header.frame_id == "velodyne"
    scans = [m for k, _, m in events if k == "scan"]
    imus = [m for k, _, m in events if k == "imu"]
    odoms = [m for k, _, m in events if k == "odom"]
    for (t_ns, msg), scan in zip(msgs["/velodyne_points"], scans):
        decoded = scan_from_ros(msg)
        assert decoded.stamp == pytest.approx(scan.stamp, abs=1e-6)
        assert t_ns * 1e-9 == pytest.approx(scan.stamp + 0.1, abs=1e-6)  # bag time: end of the sweep
        for name in ("points", "times", "intensity", "ring"):
            assert np.array_equal(getattr(decoded, name), getattr(scan, name)), name
    for (_, msg), sample in zip(msgs["/imu/data"], imus):
        decoded = imu_from_ros(msg)
        assert decoded.orientation_xyzw is None and decoded.frame_id == "imu_link"
        assert np.array_equal(decoded.angular_velocity, sample.angular_velocity)
        assert np.array_equal(decoded.linear_acceleration, sample.linear_acceleration)
    for (_, msg), sample in zip(msgs["/odometry/wheel"], odoms):
        decoded = odom_from_ros(msg)
        assert decoded.child_frame_id == "base_link"
        assert np.array_equal(decoded.position, sample.position)
        assert np.allclose(decoded.orientation_xyzw, sample.orientation_xyzw)
        assert np.array_equal(decoded.linear_velocity, sample.linear_velocity)
    tf = msgs["/tf_static"][0][1].transforms
    assert [(x.header.frame_id, x.child_frame_id, x.transform.translation.z) for x in tf] == [
        ("base_link", "velodyne", 0.9), ("base_link", "imu_link", 0.2)]
    out = tmp_path / "run"
    assert (out / "truth" / "trees.csv").read_text().splitlines()[0] == "tree_id,species,x,y,z_ground,dbh_m,lean_deg"
    rows = np.loadtxt(out / "truth" / "trajectory.tum", comments="#")
    assert len(rows) == 101 and rows.shape[1] == 8
    assert load_config(out / "config.yaml") == simulation.config


def test_events_are_time_ordered_and_scans_follow_their_imu(events):
    times = [t for _, t, _ in events]
    assert times == sorted(times)
    kinds = [k for k, _, _ in events]
    first_scan = kinds.index("scan")
    assert sum(k == "imu" for k in kinds[:first_scan]) == 21  # 0.1 s of IMU at 200 Hz, ends included


def test_cdr_payload_round_trips_for_zenoh(events):
    ts = typestore("ros2")
    scan = next(m for k, _, m in events if k == "scan")
    payload = ts.serialize_cdr(scan_to_ros(scan, ts, "velodyne"), "sensor_msgs/msg/PointCloud2")
    back = scan_from_ros(ts.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2"))
    assert np.array_equal(back.points, scan.points) and len(payload) > len(scan) * POINT_DTYPE.itemsize


def test_seed_reproduces_the_run_exactly_and_another_seed_does_not(tmp_path, simulation):
    a = write_run(tmp_path / "a", simulation.config, fmt="ros1")
    b = write_run(tmp_path / "b", make_config(**CONFIG), fmt="ros1")
    c = write_run(tmp_path / "c", make_config(**{**CONFIG, "seed": 8}), fmt="ros1")
    assert a.bag.read_bytes() == b.bag.read_bytes()
    for name in ("truth/trees.csv", "truth/trajectory.tum", "site.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / "truth/trees.csv").read_bytes() != (tmp_path / "c" / "truth/trees.csv").read_bytes()
    assert a.bag.read_bytes() != c.bag.read_bytes()


def test_simulate_events_takes_a_config_and_overrides(simulation):
    from sim import simulate_events

    quiet = make_config(lidar={"range_sigma_m": 0.0, "dropout_probability": 0.0}, site="young")
    events = list(simulate_events(duration=0.2, seed=7, config=quiet))
    assert [k for k, _, _ in events].count("scan") == 2
    scan = next(m for k, _, m in events if k == "scan")
    assert len(scan) > 40_000
    # overrides win over the config, the rest of the config stays
    mature = list(simulate_events(site="mature", duration=0.1, seed=7, config=quiet))
    mature_scan = next(m for k, _, m in mature if k == "scan")
    assert len(mature_scan) != len(scan)
    first = next(m for k, _, m in simulation.events() if k == "scan")  # same site and seed, 2 % dropouts
    assert 0.01 < 1 - len(first) / len(mature_scan) < 0.05
