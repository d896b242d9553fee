"""End-to-end throughput and memory of both mapping modes on the same bag, beside KISS-ICP.

    .venv/bin/treeslam simulate --site mature --speed 1.0 --duration 60 --out /tmp/b/m
    nice -n 10 .venv/bin/python bench/pipeline_perf.py /tmp/b/m/sim.bag [--modes icp graph] [--peer-scans 200]

Each mode runs in its own child process (so each peak RSS is its own) and does what ``treeslam map``
does per scan: read and decode the bag (PointCloud2, Imu, Odometry), ``Pipeline.handle`` every event.
A scan's time is everything since the previous scan (its decode, the IMU and odometry before it, and
``handle_scan`` with the back end). Prints per mode: median / p99 / max per-scan ms (wall and process
CPU), the end-to-end rate and its ratio to the 10 Hz real time, the time per stage, RSS every simulated
minute and the peak, and the closing ``finish()`` (map rebuild + DBH) time; then KISS-ICP's per-scan
time on the first ``--peer-scans`` scans of the same bag (its own child), and the load average.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from frontend_perf import process_cpu_s, rss_mb  # noqa: E402


def run_mode(bag: str, mode: str, config: str | None, max_scans: int) -> dict:
    """Map ``bag`` in ``mode`` the way ``treeslam map`` does; per-scan times, RSS per simulated minute, stats."""
    from slam.bag import BagStats, bag_extrinsics, bag_info, read_events
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    cfg = load_config(config, overrides={"slam": {"mode": mode}})
    info = bag_info(bag, cfg.sensors)
    pipeline = Pipeline(cfg, bag_extrinsics(info, cfg.sensors))
    wall, cpu, rss, t_first = [], [], [], None
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    last_wall, last_cpu = start_wall, start_cpu
    for kind, t, msg in read_events(bag, cfg.sensors, BagStats()):
        pipeline.handle(kind, t, msg)
        if kind != "scan":
            continue
        now_wall, now_cpu = time.perf_counter(), time.process_time()
        wall.append(now_wall - last_wall)
        cpu.append(now_cpu - last_cpu)
        last_wall, last_cpu = now_wall, now_cpu
        t_first = t if t_first is None else t_first
        if t - t_first >= 60.0 * (len(rss) + 1) - 1e-6:
            rss.append((round(t - t_first), rss_mb(), len(pipeline.map)))
        if max_scans and len(wall) >= max_scans:
            break
    pipeline.stats()  # waits for the frames a back end in its own process still has in flight: they count
    total_wall, total_cpu = time.perf_counter() - start_wall, time.process_time() - start_cpu
    backend_pid = getattr(pipeline.backend, "pid", None)
    backend_cpu, backend_peak_mb = (process_cpu_s(backend_pid), rss_mb(backend_pid, "VmHWM")) if backend_pid else (None, None)
    rss.append((round(t - t_first), rss_mb(), len(pipeline.map)))
    f0 = time.perf_counter()
    result = pipeline.finish()
    stats = result.stats
    return {"mode": mode, "scans": len(wall), "wall_ms": [1e3 * x for x in wall], "cpu_ms": [1e3 * x for x in cpu],
            "total_wall_s": total_wall, "total_cpu_s": total_cpu, "rss": rss, "finish_s": time.perf_counter() - f0,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "backend_cpu_s": backend_cpu, "backend_peak_rss_mb": backend_peak_mb,
            "stages": {k[5:-2]: v for k, v in stats.items() if k.startswith("time_")},
            "keyframes_s": float(sum(getattr(pipeline.backend, "keyframe_seconds", []))),
            "isam2_s": float(sum(getattr(pipeline.backend, "update_seconds", []))),
            "fallbacks": stats.get("fallbacks", 0), "map_points": stats.get("map_points", 0), "trees": stats.get("trees", 0),
            "keyframes": stats.get("keyframes", 0), "landmarks_confirmed": stats.get("landmarks_confirmed", 0)}


def run_kiss(bag: str, n_scans: int) -> dict:
    """KISS-ICP's per-scan time (wall and CPU, ms) on the first ``n_scans`` scans of the bag (decoded beforehand)."""
    from kiss_icp.config import load_config as kiss_config
    from kiss_icp.kiss_icp import KissICP

    from slam.bag import BagStats, read_events
    from treeslam.config import load_config

    cfg = load_config(None)
    scans = []
    for kind, _, msg in read_events(bag, cfg.sensors, BagStats()):
        if kind == "scan":
            scans.append((msg.points.astype(np.float64), msg.times.astype(np.float64)))
            if len(scans) >= n_scans:
                break
    kcfg = kiss_config(None)
    kcfg.data.max_range, kcfg.data.min_range, kcfg.mapping.voxel_size = 60.0, 1.0, 0.6
    kiss = KissICP(kcfg)
    wall, cpu = [], []
    for points, times in scans:
        w, c = time.perf_counter(), time.process_time()
        kiss.register_frame(points, times)
        wall.append(1e3 * (time.perf_counter() - w))
        cpu.append(1e3 * (time.process_time() - c))
    return {"mode": "kiss-icp", "scans": len(wall), "wall_ms": wall, "cpu_ms": cpu}


def child(args: list[str]) -> dict:
    """Run one measurement in a fresh interpreter; its JSON answer."""
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def report(r: dict) -> None:
    wall, cpu = np.asarray(r["wall_ms"]), np.asarray(r["cpu_ms"])
    n = r["scans"]
    graph = f"{r['keyframes']} keyframes, {r['landmarks_confirmed']} confirmed landmarks, " if r["mode"] == "graph" else ""
    print(f"\n== {r['mode']} mode: {n} scans ({n / 10:.0f} s of data), {r['fallbacks']} fallbacks, {graph}{r['trees']} trees")
    print(f"per scan, wall: median {np.median(wall):.1f} ms, p99 {np.percentile(wall, 99):.1f} ms, max {wall.max():.1f} ms; "
          f"CPU: median {np.median(cpu):.1f} ms, p99 {np.percentile(cpu, 99):.1f} ms")
    backend_cpu = r.get("backend_cpu_s") or 0.0
    hz_wall, hz_cpu = n / r["total_wall_s"], n / (r["total_cpu_s"] + backend_cpu)
    print(f"end to end (decode + handle, IMU and odometry included; the closing finish() is not): {hz_wall:.1f} Hz = {hz_wall / 10:.2f}x real time on the wall clock; "
          f"{hz_cpu:.1f} scans per CPU-second = {hz_cpu / 10:.2f}x real time"
          + (f" (the back end's own process included: {backend_cpu:.1f} of {r['total_cpu_s'] + backend_cpu:.1f} CPU s)" if backend_cpu else ""))
    minutes = [f"{m + 1}: {np.median(wall[600 * m:600 * (m + 1)]):.0f}/{np.median(cpu[600 * m:600 * (m + 1)]):.0f}"
               for m in range((n + 599) // 600)]
    print("median per scan by simulated minute, wall/CPU ms:", ", ".join(minutes))
    back_end = (f"; back end keyframes {r['keyframes_s']:.1f} s (ISAM2 updates {r['isam2_s']:.1f} s, the rest trunk detection, "
                f"association, factors)" if r["mode"] == "graph" else "")
    print(f"stage seconds (all scans, wall): {({k: round(v, 1) for k, v in r['stages'].items()})}{back_end}")
    print("RSS MB (map voxels, millions) per simulated minute:", ", ".join(f"{t} s: {m:.0f} ({v / 1e6:.2f})" for t, m, v in r["rss"]),
          f"| peak {r['peak_rss_mb']:.0f} MB" + (f" (+ {r['backend_peak_rss_mb']:.0f} MB the back end's process)" if r.get("backend_peak_rss_mb") else "")
          + f" | map {r['map_points']} points | finish (map rebuild + DBH) {r['finish_s']:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="a bag written by treeslam simulate (or any bag treeslam map reads)")
    parser.add_argument("--modes", nargs="+", default=["icp", "graph"], choices=["icp", "graph"])
    parser.add_argument("--config", default=None, help="YAML config (its slam.mode is set per run)")
    parser.add_argument("--peer-scans", type=int, default=200, help="KISS-ICP runs on this many first scans (0: none)")
    parser.add_argument("--max-scans", type=int, default=0, help="stop each mode after this many scans (0: the whole bag)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child == "kiss":
        print(json.dumps(run_kiss(args.bag, args.peer_scans)))
        return
    if args.child:
        print(json.dumps(run_mode(args.bag, args.child, args.config, args.max_scans)))
        return
    if args.peer_scans and importlib.util.find_spec("kiss_icp") is None:  # fail before the long runs, not after
        parser.error("the peer KISS-ICP is not installed: .venv/bin/pip install -e '.[peers]', or --peer-scans 0")
    load = [os.getloadavg()[0]]
    extra = ["--config", args.config] if args.config else []
    results = []
    for mode in args.modes:
        results.append(child([args.bag, "--child", mode, "--max-scans", str(args.max_scans), *extra]))
        load.append(os.getloadavg()[0])
        report(results[-1])
    if args.peer_scans:
        kiss = child([args.bag, "--child", "kiss", "--peer-scans", str(args.peer_scans)])
        load.append(os.getloadavg()[0])
        k_wall, k_cpu = np.median(kiss["wall_ms"]), np.median(kiss["cpu_ms"])
        print(f"\n== KISS-ICP on the first {kiss['scans']} scans: median {k_wall:.1f} ms wall, {k_cpu:.1f} ms CPU per scan")
        for r in results:
            ours_wall, ours_cpu = np.median(r["wall_ms"][: kiss["scans"]]), np.median(r["cpu_ms"][: kiss["scans"]])
            print(f"   {r['mode']} on the same scans: {ours_wall:.1f} ms wall, {ours_cpu:.1f} ms CPU "
                  f"(ratio ours/KISS {ours_wall / k_wall:.2f} wall, {ours_cpu / k_cpu:.2f} CPU)")
    print(f"\nload average (1 min) at start and after each run: {', '.join(f'{x:.1f}' for x in load)} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
