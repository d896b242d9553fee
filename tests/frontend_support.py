"""Test support for the front-end tests: a small ray-cast forest drive and ROS message/bag builders.

Until the simulator's bags are used everywhere, this gives the front-end tests real sweeps with motion
distortion (open3d ray casting, per-point times), IMU, wheel odometry and ground-truth poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from slam.types import ImuSample, OdomSample, Scan
from treeslam.geometry import se3, se3_from_xyz_rpy

HDL32_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_HEIGHT = 0.9  # m above the base (SensorConfig default)
SCAN_PERIOD = 0.1


@dataclass
class Drive:
    scans: list[Scan]
    imu: list[ImuSample]
    odom: list[OdomSample]
    truth_stamps: np.ndarray
    truth_poses: np.ndarray  # base in world at truth_stamps
    stems: np.ndarray  # (K,3) x, y, radius


def forest_scene(rng: np.random.Generator, n_trees: int = 60, half_size: float = 25.0):
    """Ground plane plus vertical cylinders (radius 0.1-0.25 m), none within 1.5 m of the x axis (the path)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ground = o3d.geometry.TriangleMesh.create_box(4 * half_size, 4 * half_size, 0.1)
    ground.translate((-2 * half_size, -2 * half_size, -0.1))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(ground))
    stems = []
    while len(stems) < n_trees:
        x, y = rng.uniform(-half_size, half_size, 2)
        if abs(y) < 1.5:
            continue
        r = rng.uniform(0.1, 0.25)
        cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=12.0, resolution=48)
        cyl.translate((x, y, 6.0))
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(cyl))
        stems.append((x, y, r))
    return scene, np.array(stems)


def truth_pose(t: np.ndarray, speed: float, yaw_rate: float) -> np.ndarray:
    """Base poses (N,4,4) of a drive along an arc starting at (-10, 0) heading +x."""
    t = np.asarray(t, float)
    yaw = yaw_rate * t
    if abs(yaw_rate) > 1e-9:
        x = speed / yaw_rate * np.sin(yaw)
        y = speed / yaw_rate * (1 - np.cos(yaw))
    else:
        x, y = speed * t, np.zeros_like(t)
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    T[:, :3, 3] = np.column_stack([x - 10.0, y, np.zeros_like(t)])
    T[:, 3, 3] = 1
    return T


def simulate_drive(
    duration: float = 4.0,
    speed: float = 1.0,
    yaw_rate: float = 0.05,
    seed: int = 7,
    azimuth_step_deg: float = 0.4,
    t0: float = 100.0,
    odom_speed_scale: float = 1.01,
    gyro_noise: float = 0.002,
    range_noise: float = 0.01,
) -> Drive:
    """Ray-cast HDL-32-like sweeps (stamp at the sweep start, times 0..0.1 s) with IMU at 200 Hz and odometry at 50 Hz."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    scene, stems = forest_scene(rng)
    az = np.radians(np.arange(0, 360, azimuth_step_deg))
    el = np.radians(HDL32_ELEVATIONS_DEG)
    AZ, EL = np.meshgrid(az, el, indexing="ij")  # column-major firing order: azimuth sweeps over time
    dirs_lidar = np.column_stack([np.cos(EL.ravel()) * np.cos(AZ.ravel()), np.cos(EL.ravel()) * np.sin(AZ.ravel()), np.sin(EL.ravel())])
    rel_times = (AZ.ravel() / (2 * np.pi)) * SCAN_PERIOD
    rings = np.tile(np.arange(32, dtype=np.uint16), len(az))
    T_base_lidar = se3(np.eye(3), [0, 0, LIDAR_HEIGHT])
    scans = []
    n_scans = int(round(duration / SCAN_PERIOD))
    for k in range(n_scans):
        stamp = t0 + k * SCAN_PERIOD
        T_world_lidar = truth_pose(k * SCAN_PERIOD + rel_times, speed, yaw_rate) @ T_base_lidar
        origins = T_world_lidar[:, :3, 3]
        dirs = np.einsum("nij,nj->ni", T_world_lidar[:, :3, :3], dirs_lidar)
        rays = o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32))
        hit = scene.cast_rays(rays)["t_hit"].numpy()
        ok = np.isfinite(hit) & (hit < 100.0)
        rng_m = hit[ok] + rng.normal(0, range_noise, ok.sum())
        pts = (dirs_lidar[ok] * rng_m[:, None]).astype(np.float32)
        scans.append(Scan(stamp, pts, rel_times[ok].astype(np.float32), np.full(ok.sum(), 50, np.float32), rings[ok], "velodyne"))
    t_imu = np.arange(0, duration + 0.2, 0.005)
    imu = [
        ImuSample(t0 + t, np.array([0.0, 0.0, yaw_rate]) + rng.normal(0, gyro_noise, 3), np.array([0.0, speed * yaw_rate, 9.81]), None, "imu_link")
        for t in t_imu
    ]
    t_odom = np.arange(0, duration + 0.2, 0.02)
    T_odom = truth_pose(t_odom * odom_speed_scale, speed, yaw_rate / odom_speed_scale)
    odom = [
        OdomSample(t0 + t, T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat(), np.array([speed * odom_speed_scale, 0, 0]), np.array([0, 0, yaw_rate]))
        for t, T in zip(t_odom, T_odom)
    ]
    truth_t = np.arange(0, duration + 0.1, 0.005)
    return Drive(scans, imu, odom, t0 + truth_t, truth_pose(truth_t, speed, yaw_rate), stems)


def events(drive: Drive):
    """Time-ordered (kind, t, msg) as a bag would give them (a scan once its sweep is complete)."""
    items = [("imu", m.stamp, m.stamp, m) for m in drive.imu] + [("odom", m.stamp, m.stamp, m) for m in drive.odom]
    items += [("scan", s.t_end, s.stamp, s) for s in drive.scans]
    items.sort(key=lambda e: e[1])
    return [(k, t, m) for k, _, t, m in items]


# --- ROS messages ----------------------------------------------------------------------------------------


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _header(ts, stamp: float, frame: str):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    sec = int(np.floor(stamp))
    return Header(stamp=Time(sec=sec, nanosec=int(round((stamp - sec) * 1e9))), frame_id=frame)


def pointcloud2(ts, stamp: float, fields: list[tuple[str, str, np.ndarray]], frame: str = "velodyne", pad: int = 0, bigendian: bool = False, row_pad: int = 0, height: int = 1):
    """A PointCloud2 from named columns ``(name, numpy kind like 'f4', values)``, with optional padding.

    ``pad`` bytes go after every field (odd offsets), ``row_pad`` bytes after every row.
    """
    PointField = ts.types["sensor_msgs/msg/PointField"]
    PointCloud2 = ts.types["sensor_msgs/msg/PointCloud2"]
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    order = ">" if bigendian else "<"
    names, formats, offsets, pfields = [], [], [], []
    offset = 0
    for name, kind, _ in fields:
        names.append(name)
        formats.append(order + kind)
        offsets.append(offset)
        pfields.append(PointField(name=name, offset=offset, datatype=codes[kind], count=1))
        offset += np.dtype(kind).itemsize + pad
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": offset})
    n = len(fields[0][2])
    arr = np.zeros(n, dtype)
    for name, _, values in fields:
        arr[name] = values
    width = n // height
    row = arr.tobytes()
    rows = np.frombuffer(row, np.uint8).reshape(height, width * offset)
    data = np.hstack([rows, np.zeros((height, row_pad), np.uint8)]).ravel()
    return PointCloud2(
        header=_header(ts, stamp, frame), height=height, width=width, fields=pfields, is_bigendian=bigendian,
        point_step=offset, row_step=width * offset + row_pad, data=data, is_dense=False,
    )


def write_bag(path: Path, drive: Drive, fmt: str = "ros2", with_imu: bool = True, with_odom: bool = True, tf_static: bool = True, scan_override=None) -> Path:
    """Write a drive as a ROS1 .bag (fmt 'ros1') or ROS2 bag ('ros2' sqlite3, 'mcap') with the simulator's encoders.

    Unlike ``sim.bag.BagWriter`` it can leave topics out and ``scan_override(i, msg) -> msg`` may replace
    a scan message (to corrupt one).
    """
    from sim.rosmsg import imu_to_ros, odom_to_ros, scan_to_ros, tf_static_to_ros
    from sim.rosmsg import typestore as sim_typestore

    ts = sim_typestore("ros1" if fmt == "ros1" else "ros2")
    topics = {"/velodyne_points": "sensor_msgs/msg/PointCloud2"}
    records = []  # (ns, topic, msg)
    for i, s in enumerate(drive.scans):
        msg = scan_to_ros(s, ts)
        records.append((int(s.t_end * 1e9), "/velodyne_points", msg if scan_override is None else scan_override(i, msg)))
    if with_imu:
        topics["/imu/data"] = "sensor_msgs/msg/Imu"
        records += [(int(m.stamp * 1e9), "/imu/data", imu_to_ros(m, ts)) for m in drive.imu]
    if with_odom:
        topics["/odometry/wheel"] = "nav_msgs/msg/Odometry"
        records += [(int(m.stamp * 1e9), "/odometry/wheel", odom_to_ros(m, ts)) for m in drive.odom]
    if tf_static:
        topics["/tf_static"] = "tf2_msgs/msg/TFMessage"
        T_base_lidar = se3(np.eye(3), [0, 0, LIDAR_HEIGHT])
        records.append((int(drive.scans[0].stamp * 1e9) - 1, "/tf_static", tf_static_to_ros(ts, drive.scans[0].stamp, [("base_link", "velodyne", T_base_lidar)])))
    records.sort(key=lambda r: r[0])
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
        serialize = ts.serialize_cdr
    with writer:
        conns = {t: writer.add_connection(t, mt, typestore=ts) for t, mt in topics.items()}
        for ns, topic, msg in records:
            writer.write(conns[topic], ns, serialize(msg, topics[topic]))
    return path
