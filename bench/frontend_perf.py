"""Front-end throughput and memory: decode (CDR -> Scan) + handle_scan per 10 Hz HDL-32 sweep, on a long simulated run.

    nice -n 10 .venv/bin/python bench/frontend_perf.py [--site mature] [--speed 1.0] [--duration 300] [--peer-scans 200]

Prints median and p99 per-scan time (decode + pipeline, ms), the end-to-end rate (scans per second of
handling, IMU and odometry included) and its ratio to real time (10 Hz), the process RSS every simulated
minute and its peak (the simulator's forest lives in the same process), the map sizes, and KISS-ICP's
per-scan time on the first ``--peer-scans`` of the same scans (ratio ours / KISS-ICP).
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

import sim  # noqa: F401  (sim before treeslam.config)


def rss_mb(pid: int | None = None, field: str = "VmRSS") -> float:
    """A memory figure of a process (this one by default) from /proc, MB: ``VmRSS`` now, ``VmHWM`` its peak;
    NaN when it is gone."""
    try:
        with open(f"/proc/{pid or os.getpid()}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def process_cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of a process so far (Linux /proc); NaN without one or when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, TypeError, ValueError, IndexError):
        return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None, help="YAML config for the pipeline (its slam.mode is forced to icp)")
    parser.add_argument("--site", default="mature")
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--peer-scans", type=int, default=200)
    parser.add_argument("--log-every", type=int, default=600, help="log RSS and map sizes every this many scans")
    args = parser.parse_args()

    from kiss_icp.config import load_config as kiss_config
    from kiss_icp.kiss_icp import KissICP

    from sim.rosmsg import imu_to_ros, odom_to_ros, scan_to_ros, typestore
    from sim.run import Simulation, make_config
    from slam.decode import imu_from_ros, odom_from_ros, scan_from_ros
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    ts = typestore("ros2")
    simulation = Simulation(make_config(None, site=args.site, trajectory="loop", duration_s=args.duration, speed_m_s=args.speed))
    pipeline = Pipeline(load_config(args.config, overrides={"slam": {"mode": "icp"}}))  # the front end alone
    kcfg = kiss_config(None)
    kcfg.data.max_range, kcfg.data.min_range, kcfg.mapping.voxel_size = 60.0, 1.0, 0.6
    kiss = KissICP(kcfg)
    encode = {"scan": (scan_to_ros, scan_from_ros, "sensor_msgs/msg/PointCloud2"),
              "imu": (imu_to_ros, imu_from_ros, "sensor_msgs/msg/Imu"),
              "odom": (odom_to_ros, odom_from_ros, "nav_msgs/msg/Odometry")}
    scan_ms, scan_cpu_ms, kiss_ms, handling_s, cpu_s, rss_log = [], [], [], 0.0, 0.0, []
    n_points = 0
    t_first = None
    for kind, t, msg in simulation.events():
        to_ros, from_ros, msgtype = encode[kind]
        raw = ts.serialize_cdr(to_ros(msg, ts), msgtype)
        t0, c0 = time.perf_counter(), time.process_time()
        typed = from_ros(ts.deserialize_cdr(raw, msgtype))
        pipeline.handle(kind, t, typed)
        dt = time.perf_counter() - t0
        cpu_s += time.process_time() - c0
        handling_s += dt
        if kind != "scan":
            continue
        scan_ms.append(1e3 * dt)
        scan_cpu_ms.append(1e3 * (time.process_time() - c0))
        n_points += len(typed)
        t_first = t if t_first is None else t_first
        if len(scan_ms) <= args.peer_scans:
            k0 = time.perf_counter()
            kiss.register_frame(typed.points.astype(np.float64), typed.times.astype(np.float64))
            kiss_ms.append(1e3 * (time.perf_counter() - k0))
        if len(scan_ms) % args.log_every == 0:
            rss_log.append((len(scan_ms) / 10.0, rss_mb(), len(pipeline.map), len(pipeline.local_map)))
    scan_ms = np.asarray(scan_ms)
    n = len(scan_ms)
    stats = pipeline.stats()
    print("time per stage (s, all scans):", {k: v for k, v in stats.items() if k.startswith("time_")})
    print(f"{args.site} loop at {args.speed} m/s: {n} scans ({n / 10:.0f} s of driving), {n_points / n:.0f} points per scan, "
          f"{stats['fallbacks']} fallbacks, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"per scan (decode + pipeline): median {np.median(scan_ms):.1f} ms, p99 {np.percentile(scan_ms, 99):.1f} ms, max {scan_ms.max():.1f} ms")
    print(f"per scan, process CPU time: median {np.median(scan_cpu_ms):.1f} ms, p99 {np.percentile(scan_cpu_ms, 99):.1f} ms")
    rate = n / handling_s
    print(f"end to end (scans, IMU, odometry): {rate:.1f} scans/s = {rate / 10:.2f}x real time on the wall clock; "
          f"{n / cpu_s:.1f} scans per CPU-second = {n / cpu_s / 10:.2f}x real time")
    for minute, rss, map_pts, local in rss_log:
        print(f"  after {minute:5.0f} s of driving: RSS {rss:7.0f} MB, map {map_pts} points, local map {local} points")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB (simulator included); "
          f"map {len(pipeline.map)} points ({pipeline.map.nbytes / 1e6:.0f} MB), local map {len(pipeline.local_map)} points")
    ours_first = np.median(scan_ms[: len(kiss_ms)])
    print(f"KISS-ICP on the first {len(kiss_ms)} scans: median {np.median(kiss_ms):.1f} ms/scan; ours on the same scans {ours_first:.1f} ms "
          f"(ratio ours/KISS {ours_first / np.median(kiss_ms):.2f})")


if __name__ == "__main__":
    main()
