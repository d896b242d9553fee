"""Simulator benchmark: one HDL-32 scan with its IMU and odometry, and a 5-minute mature loop written to a bag.

    nice -n 10 .venv/bin/python bench/sim_bench.py              # both parts
    nice -n 10 .venv/bin/python bench/sim_bench.py --skip-loop  # per-scan figures only

Targets (issue 2): <= 20 ms per scan with its IMU and odometry on 2 cores; a
5-minute mature loop (3000 scans) simulated and written in <= 2 minutes.
The peer is open3d's bare ``cast_rays`` of the same 72k rays on the same
scene, measured in the same run: the floor any Embree-based simulator pays.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def _stats(seconds: list[float]) -> str:
    ms = 1000 * np.asarray(seconds)
    return f"median {np.median(ms):6.2f} ms  p99 {np.percentile(ms, 99):6.2f} ms"


def bench_scan(n_scans: int) -> None:
    import open3d as o3d

    from sim.imu import simulate_imu
    from sim.odometry import simulate_odometry
    from sim.rosmsg import POINTCLOUD2, scan_to_ros, typestore
    from sim.run import Simulation, make_config

    t0 = time.perf_counter()
    sim = Simulation(make_config(site="mature", duration_s=(n_scans + 20) / 10.0, seed=1))
    print(f"site mature: {len(sim.forest.trees)} trees, {sim.forest.n_triangles} triangles, "
          f"built with its scene in {time.perf_counter() - t0:.2f} s")
    for k in range(5):  # warm-up
        sim.scan(k, with_world=False)
    sweep, sweep_cpu, raw, raw_cpu, encode, points = [], [], [], [], [], []
    ts = typestore("ros1")
    for k in range(5, 5 + n_scans):
        t, c = time.perf_counter(), time.process_time()
        scan, _ = sim.scan(k, with_world=False)
        sweep.append(time.perf_counter() - t)
        sweep_cpu.append(time.process_time() - c)
        points.append(len(scan))
        # the peer: the same rays cast by open3d alone
        poses = sim.lidar.firing_poses(sim.trajectory, k * sim.lidar.period)
        dirs = np.matmul(sim.lidar.directions, np.swapaxes(poses[:, :3, :3], 1, 2))
        rays = np.empty(dirs.shape[:2] + (6,), np.float32)
        rays[..., :3], rays[..., 3:] = poses[:, None, :3, 3], dirs
        tensor = o3d.core.Tensor(rays.reshape(-1, 6))
        t, c = time.perf_counter(), time.process_time()
        sim.forest.scene.cast_rays(tensor)
        raw.append(time.perf_counter() - t)
        raw_cpu.append(time.process_time() - c)
        t = time.perf_counter()
        ts.serialize_ros1(scan_to_ros(scan, ts, "velodyne"), POINTCLOUD2)
        encode.append(time.perf_counter() - t)
    t = time.perf_counter()
    imu = simulate_imu(sim.trajectory, sim.config.sim.imu, sim.config.sensors.imu.matrix(), np.random.default_rng(0))
    odom = simulate_odometry(sim.trajectory, sim.config.sim.odom, np.random.default_rng(0))
    imu_odom_per_scan = (time.perf_counter() - t) / sim.n_scans
    total = np.asarray(sweep) + imu_odom_per_scan
    total_cpu = np.asarray(sweep_cpu) + imu_odom_per_scan
    print(f"scans: {n_scans}, {int(np.median(points))} returns per scan (median) of {sim.lidar.n_rays} rays, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print(f"sweep (pose, ray cast, noise)      {_stats(sweep)}")
    print(f"imu {len(imu.t)} + odom {len(odom.t)} samples, per scan  {1000 * imu_odom_per_scan:6.3f} ms (amortised)")
    print(f"scan with its IMU and odometry     {_stats(list(total))}   wall, target <= 20 ms")
    print(f"                                   {_stats(list(total_cpu))}   CPU time of all threads")
    print(f"peer: bare open3d cast_rays        {_stats(raw)}   wall")
    print(f"                                   {_stats(raw_cpu)}   CPU")
    print(f"ratio sweep / bare cast_rays       {np.median(sweep) / np.median(raw):6.2f}x wall, "
          f"{np.median(sweep_cpu) / np.median(raw_cpu):6.2f}x CPU (medians)")
    print(f"PointCloud2 encode + ROS1 serialise {_stats(encode)}")


def bench_loop(seconds: float, fmt: str) -> None:
    from sim.run import make_config, write_run

    tmp = Path(tempfile.mkdtemp(prefix="sim_bench_"))
    try:
        t, c = time.perf_counter(), time.process_time()
        summary = write_run(tmp / "run", make_config(site="mature", trajectory="loop", duration_s=seconds, seed=1), fmt=fmt)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        size = sum(p.stat().st_size for p in (tmp / "run").rglob("*") if p.is_file())
        print(f"mature loop {seconds:.0f} s ({fmt}): {summary.n_scans} scans, {summary.n_imu} imu, {summary.n_odom} odom, "
              f"{summary.n_points / 1e6:.1f} M points, {size / 1e9:.2f} GB")
        print(f"simulated and written in {wall:6.1f} s  ({1000 * wall / summary.n_scans:5.1f} ms per scan, "
              f"{summary.n_scans / wall:5.1f} scans/s, {seconds / wall:4.2f}x real time)   target <= 120 s")
        print(f"CPU time {cpu:6.1f} s, load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=200, help="scans timed one by one")
    parser.add_argument("--loop-seconds", type=float, default=300.0, help="length of the written loop, s")
    parser.add_argument("--format", default="ros1", choices=["ros1", "ros2", "mcap"])
    parser.add_argument("--skip-loop", action="store_true")
    args = parser.parse_args()
    bench_scan(args.scans)
    if not args.skip_loop:
        bench_loop(args.loop_seconds, args.format)


if __name__ == "__main__":
    main()
