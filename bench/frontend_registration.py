"""Which registration library: small_gicp (VGICP on a Gaussian voxel map, GICP on a KdTree) vs open3d
point-to-plane ICP, as scan-to-map odometry on the same simulated, deskewed scans with the same
IMU + odometry initial guesses. Prints per-scan registration time (median, p99) and APE per method.

    .venv/bin/python bench/frontend_registration.py [--site mature] [--speed 1.0] [--duration 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def prepare(site: str, speed: float, duration: float):
    """Deskewed base-frame scans, predicted scan-to-scan motions, scan stamps and the truth trajectory."""
    import sim  # noqa: F401  (import order: sim before treeslam.config)
    from sim.run import Simulation, make_config
    from slam.deskew import deskew_scan
    from slam.frame import Extrinsics
    from slam.motion import MotionPrior

    simulation = Simulation(make_config(None, site=site, trajectory="loop", duration_s=duration, speed_m_s=speed))
    ext = Extrinsics.from_sensors(simulation.config.sensors)
    prior = MotionPrior(ext.T_base_imu[:3, :3])
    scans, stamps = [], []
    for kind, _, msg in simulation.events():
        if kind == "imu":
            prior.add_imu(msg)
        elif kind == "odom":
            prior.add_odom(msg)
        else:
            r = np.linalg.norm(msg.points, axis=1)
            keep = (r > 1.0) & (r < 60.0)
            scans.append(deskew_scan(msg.points[keep], msg.times[keep], msg.stamp, prior, ext.T_base_lidar))
            stamps.append(msg.stamp)
    rel = [np.eye(4)] + [prior.relative_motion(a, b) for a, b in zip(stamps[:-1], stamps[1:])]
    truth_stamps, truth_poses = simulation.truth_trajectory()
    return scans, rel, np.array(stamps), truth_stamps, truth_poses


def run_small_gicp_vgicp(scans, rel, voxel=0.4, map_voxel=0.5):
    import small_gicp

    target = small_gicp.GaussianVoxelMap(map_voxel)
    target.set_lru(horizon=100, clear_cycle=10)
    T, poses, times = np.eye(4), [], []
    for cloud, step in zip(scans, rel):
        t0 = time.perf_counter()
        src, _ = small_gicp.preprocess_points(cloud.astype(np.float64), voxel, 10)
        if poses:
            T = small_gicp.align(target, src, T @ step, max_correspondence_distance=1.0, max_iterations=30).T_target_source
            times.append(time.perf_counter() - t0)
        target.insert(src, T)
        poses.append(T)
    return np.stack(poses), np.array(times)


def _local_target(points_world: list[np.ndarray], center: np.ndarray, voxel: float, radius: float) -> np.ndarray:
    from slam.localmap import voxel_downsample

    pts = np.concatenate(points_world[-60:])
    pts = pts[np.linalg.norm(pts[:, :2] - center[:2], axis=1) < radius]
    return voxel_downsample(pts, voxel).astype(np.float64)


def run_small_gicp_gicp(scans, rel, voxel=0.4, map_voxel=0.2, rebuild_every=5):
    import small_gicp

    from treeslam.geometry import transform_points

    T, poses, times, world = np.eye(4), [], [], []
    target = tree = None
    for i, (cloud, step) in enumerate(zip(scans, rel)):
        t0 = time.perf_counter()
        src, _ = small_gicp.preprocess_points(cloud.astype(np.float64), voxel, 10)
        if poses:
            if target is None or i % rebuild_every == 0:
                target = small_gicp.PointCloud(_local_target(world, T[:3, 3], map_voxel, 40.0))
                tree = small_gicp.KdTree(target)
                small_gicp.estimate_covariances(target, tree, num_neighbors=10)
            T = small_gicp.align(target, src, tree, T @ step, registration_type="GICP", max_correspondence_distance=1.0, max_iterations=30).T_target_source
            times.append(time.perf_counter() - t0)
        world.append(transform_points(T, np.asarray(src.points())[:, :3]))
        poses.append(T)
    return np.stack(poses), np.array(times)


def run_open3d_point_to_plane(scans, rel, voxel=0.4, map_voxel=0.2, rebuild_every=5):
    import open3d as o3d

    from treeslam.geometry import transform_points

    reg = o3d.pipelines.registration
    T, poses, times, world = np.eye(4), [], [], []
    target = None
    for i, (cloud, step) in enumerate(zip(scans, rel)):
        t0 = time.perf_counter()
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64))).voxel_down_sample(voxel)
        if poses:
            if target is None or i % rebuild_every == 0:
                target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_local_target(world, T[:3, 3], map_voxel, 40.0)))
                target.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
            T = reg.registration_icp(src, target, 1.0, T @ step, reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=30)).transformation
            times.append(time.perf_counter() - t0)
        world.append(transform_points(T, np.asarray(src.points)))
        poses.append(np.asarray(T))
    return np.stack(poses), np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", default="mature")
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--duration", type=float, default=20.0)
    args = parser.parse_args()
    from slam.evaluation import trajectory_errors

    scans, rel, stamps, truth_stamps, truth_poses = prepare(args.site, args.speed, args.duration)
    print(f"{args.site} loop at {args.speed} m/s, {len(scans)} scans ({args.duration:.0f} s), same deskewed scans and IMU+odometry guesses")
    print(f"{'method':34s} {'median ms':>9s} {'p99 ms':>7s} {'APE rmse m':>10s} {'APE max m':>9s}")
    for name, fn in [
        ("small_gicp VGICP (voxel map 0.5 m)", run_small_gicp_vgicp),
        ("small_gicp GICP (KdTree, 0.2 m)", run_small_gicp_gicp),
        ("open3d point-to-plane (0.2 m)", run_open3d_point_to_plane),
    ]:
        poses, times = fn(scans, rel)
        err = trajectory_errors(stamps, poses, truth_stamps, truth_poses)
        print(f"{name:34s} {1e3 * np.median(times):9.1f} {1e3 * np.percentile(times, 99):7.1f} {err['ape_rmse']:10.3f} {err['ape_max']:9.3f}")


if __name__ == "__main__":
    main()
