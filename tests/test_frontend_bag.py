"""Reading real bags (ROS1, ROS2 sqlite3, mcap) through rosbags: order, extrinsics, skips and bad input."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from frontend_support import simulate_drive, write_bag
from slam.bag import BagStats, bag_info, read_events
from slam.mapper import map_bag
from treeslam.config import load_config
from treeslam.errors import InputError


@pytest.fixture(scope="module")
def drive():
    return simulate_drive(duration=1.5, speed=1.0, azimuth_step_deg=1.0)


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_every_format_reads_back_in_data_complete_order(tmp_path, drive, fmt):
    path = write_bag(tmp_path / ("d.bag" if fmt == "ros1" else "d"), drive, fmt=fmt)
    sensors = load_config().sensors
    info = bag_info(path, sensors)
    assert info.counts == {"scan": len(drive.scans), "imu": len(drive.imu), "odom": len(drive.odom)}
    np.testing.assert_allclose(info.T_base_lidar[:3, 3], [0, 0, 0.9])  # from /tf_static
    stats = BagStats()
    events = list(read_events(path, sensors, stats))
    assert [k for k, _, _ in events].count("scan") == len(drive.scans)
    ready = [m.t_end if k == "scan" else t for k, t, m in events]
    assert np.all(np.diff(ready) >= 0), "events must come in data-complete order"
    first_scan = next(m for k, _, m in events if k == "scan")
    np.testing.assert_array_equal(first_scan.points, drive.scans[0].points)
    assert not stats.skipped


def test_missing_bag_and_missing_topic_name_what_is_wrong(tmp_path, drive):
    sensors = load_config().sensors
    with pytest.raises(InputError, match="bag not found"):
        bag_info(tmp_path / "nope.bag", sensors)
    path = write_bag(tmp_path / "d.bag", drive, fmt="ros1")
    other = load_config(overrides={"sensors": {"topics": {"lidar": "/points_raw"}}}).sensors
    with pytest.raises(InputError, match=r"lidar topic /points_raw not in the bag; topics found: .*/velodyne_points \(sensor_msgs/msg/PointCloud2\)"):
        list(read_events(path, other))


def test_truncated_and_non_bag_files_give_input_errors(tmp_path, drive):
    path = write_bag(tmp_path / "d.bag", drive, fmt="ros1")
    cut = tmp_path / "cut.bag"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated"):
        list(read_events(cut, load_config().sensors))
    junk = tmp_path / "junk.bag"
    junk.write_text("not a bag")
    with pytest.raises(InputError, match="cannot open"):
        bag_info(junk, load_config().sensors)


def test_empty_bag_is_an_input_error(tmp_path):
    from rosbags.rosbag1 import Writer

    from frontend_support import typestore

    path = tmp_path / "empty.bag"
    with Writer(path) as w:
        w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=typestore())
    with pytest.raises(InputError, match="empty"):
        bag_info(path, load_config().sensors)


def test_out_of_order_and_undecodable_messages_are_counted_not_fatal(tmp_path, drive):
    def corrupt(i, msg):
        if i == 3:  # a cloud whose data is shorter than its header says
            return replace(msg, data=msg.data[:100])
        if i == 6:  # a stamp older than the previous scan's
            return replace(msg, header=replace(msg.header, stamp=replace(msg.header.stamp, sec=msg.header.stamp.sec - 5)))
        return msg

    path = write_bag(tmp_path / "d.bag", drive, fmt="ros1", scan_override=corrupt)
    stats = BagStats()
    kinds = [k for k, _, _ in read_events(path, load_config().sensors, stats)]
    assert stats.skipped["decode_error_scan"] == 1
    assert stats.skipped["out_of_order_scan"] == 1
    assert kinds.count("scan") == len(drive.scans) - 2


def test_corrupted_and_empty_clouds_and_missing_imu_still_map(tmp_path):
    longer = simulate_drive(duration=3.0, speed=1.0, azimuth_step_deg=0.8)

    def corrupt(i, msg):
        if i == 10:  # an empty cloud
            return replace(msg, width=0, row_step=0, data=np.zeros(0, np.uint8))
        if i == 20:  # a truncated one
            return replace(msg, data=msg.data[:1000])
        return msg

    path = write_bag(tmp_path / "d.bag", longer, fmt="ros1", with_imu=False, scan_override=corrupt)
    out = tmp_path / "out"
    out.mkdir()
    result = map_bag(path, out, load_config(overrides={"slam": {"mode": "icp"}}), estimate_trees=False)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    assert summary["skipped_decode_error_scan"] == 1 and summary["skipped_empty_scan"] == 1
    assert summary["imu"] == 0 and summary["registered"] >= len(longer.scans) - 3
    assert len(result.stamps) == len(longer.scans) - 2
    from slam.evaluation import trajectory_errors

    err = trajectory_errors(result.stamps, result.poses, longer.truth_stamps, longer.truth_poses)
    assert err["ape_rmse"] < 0.05, err
