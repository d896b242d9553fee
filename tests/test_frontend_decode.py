"""PointCloud2 / Imu / Odometry decoding: layouts built from the message's own fields, through real CDR."""

from __future__ import annotations

import numpy as np
import pytest

from frontend_support import pointcloud2, typestore
from sim.rosmsg import imu_to_ros, odom_to_ros
from slam.decode import DecodeError, imu_from_ros, odom_from_ros, scan_from_ros
from slam.types import ImuSample, OdomSample

TS = typestore()
STAMP = 1_700_000_123.25


def _cdr_round_trip(msg, msgtype):
    """Serialise to CDR and back, as the bag reader and the Zenoh service see messages."""
    return TS.deserialize_cdr(TS.serialize_cdr(msg, msgtype), msgtype)


def _cloud(rng, n=500):
    pts = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    times = np.sort(rng.uniform(0, 0.1, n)).astype(np.float32)
    return pts, times


@pytest.mark.parametrize("pad,row_pad,height", [(0, 0, 1), (3, 0, 1), (2, 5, 4)])
def test_odd_layouts_decode_exactly(rng, pad, row_pad, height):
    pts, times = _cloud(rng, 400)
    msg = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("pad0", "u1", np.zeros(400)), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]),
                                  ("intensity", "f4", np.arange(400)), ("ring", "u2", np.arange(400) % 32), ("time", "f4", times)],
                      pad=pad, row_pad=row_pad, height=height)
    scan = scan_from_ros(_cdr_round_trip(msg, "sensor_msgs/msg/PointCloud2"))
    assert scan.stamp == pytest.approx(STAMP, abs=1e-6)
    np.testing.assert_array_equal(scan.points, pts)
    np.testing.assert_array_equal(scan.times, times)
    np.testing.assert_array_equal(scan.ring, (np.arange(400) % 32).astype(np.uint16))
    np.testing.assert_array_equal(scan.intensity, np.arange(400, dtype=np.float32))


def test_big_endian_cloud_is_handled(rng):
    pts, times = _cloud(rng)
    msg = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]), ("time", "f4", times)], bigendian=True)
    scan = scan_from_ros(msg)
    np.testing.assert_array_equal(scan.points, pts)
    np.testing.assert_array_equal(scan.times, times)


def test_nan_points_of_a_non_dense_cloud_are_dropped(rng):
    pts, times = _cloud(rng, 300)
    pts[::3] = np.nan
    msg = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]), ("time", "f4", times)])
    scan = scan_from_ros(msg)
    assert len(scan) == 200
    np.testing.assert_array_equal(scan.points, pts[np.isfinite(pts).all(1)])
    np.testing.assert_array_equal(scan.times, times[np.isfinite(pts).all(1)])


def test_time_relative_to_the_end_of_the_sweep_stays_relative_to_the_stamp(rng):
    pts, times = _cloud(rng)
    msg = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]), ("time", "f4", times - 0.1)])
    scan = scan_from_ros(msg)
    assert scan.times.max() <= 0 and scan.times.min() >= -0.1
    assert scan.t_end == pytest.approx(STAMP + float((times - 0.1).max()), abs=1e-6)
    assert scan.t_start == pytest.approx(STAMP - 0.1 + float(times.min()), abs=1e-6)


def test_ouster_uint32_nanoseconds_and_hesai_absolute_float64_times(rng):
    pts, times = _cloud(rng)
    ouster = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]), ("t", "u4", np.round(times * 1e9))])
    np.testing.assert_allclose(scan_from_ros(ouster).times, times, atol=1e-7)
    hesai = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2]), ("timestamp", "f8", STAMP + times.astype(np.float64))])
    np.testing.assert_allclose(scan_from_ros(hesai).times, times, atol=1e-6)


def test_cloud_without_time_field_gets_zero_times(rng):
    pts, _ = _cloud(rng)
    scan = scan_from_ros(pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2])]))
    assert len(scan) == len(pts) and not scan.times.any() and len(scan.ring) == 0


def test_empty_cloud_decodes_to_an_empty_scan():
    msg = pointcloud2(TS, STAMP, [("x", "f4", np.zeros(0)), ("y", "f4", np.zeros(0)), ("z", "f4", np.zeros(0))])
    assert len(scan_from_ros(msg)) == 0


def test_malformed_clouds_raise_one_line_errors(rng):
    pts, times = _cloud(rng)
    msg = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1]), ("z", "f4", pts[:, 2])])
    truncated = TS.types["sensor_msgs/msg/PointCloud2"](**{**{k: getattr(msg, k) for k in ("header", "height", "width", "fields", "is_bigendian", "point_step", "row_step", "is_dense")}, "data": msg.data[:-7]})
    with pytest.raises(DecodeError, match="expected"):
        scan_from_ros(truncated)
    no_z = pointcloud2(TS, STAMP, [("x", "f4", pts[:, 0]), ("y", "f4", pts[:, 1])])
    with pytest.raises(DecodeError, match="lacks the coordinate field"):
        scan_from_ros(no_z)


def test_imu_and_odometry_round_trip():
    imu = ImuSample(STAMP, np.array([0.01, -0.02, 0.3]), np.array([0.1, 0.2, 9.8]), None, "imu_link")
    back = imu_from_ros(_cdr_round_trip(imu_to_ros(imu, TS), "sensor_msgs/msg/Imu"))
    assert back.stamp == pytest.approx(STAMP, abs=1e-6) and back.orientation_xyzw is None and back.frame_id == "imu_link"
    np.testing.assert_allclose(back.angular_velocity, imu.angular_velocity)
    np.testing.assert_allclose(back.linear_acceleration, imu.linear_acceleration)
    q = np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    odom = OdomSample(STAMP, np.array([1.0, 2.0, 0.1]), q, np.array([0.9, 0.0, 0.0]), np.array([0.0, 0.0, 0.05]))
    back = odom_from_ros(_cdr_round_trip(odom_to_ros(odom, TS), "nav_msgs/msg/Odometry"))
    np.testing.assert_allclose(back.position, odom.position)
    np.testing.assert_allclose(back.orientation_xyzw, q)
    np.testing.assert_allclose(back.linear_velocity, odom.linear_velocity)
    assert back.child_frame_id == "base_link"


def test_simulator_encoding_is_the_inverse_of_decoding(rng):
    from sim.rosmsg import scan_to_ros

    from slam.types import Scan

    pts, times = _cloud(rng)
    scan = Scan(STAMP, pts, times, np.ones(len(pts), np.float32), (np.arange(len(pts)) % 32).astype(np.uint16))
    back = scan_from_ros(_cdr_round_trip(scan_to_ros(scan, TS), "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(back.points, scan.points)
    np.testing.assert_array_equal(back.times, scan.times)
    np.testing.assert_array_equal(back.ring, scan.ring)
