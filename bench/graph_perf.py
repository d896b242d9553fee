"""ISAM2 update time per keyframe against the keyframe index over a long run, and the back end's real-time factor.

A synthetic 15-minute drive (``slam.graph.synthetic``: laps of a circle through
a ring of trunks, drifting front end, wheel odometry, IMU with a bias) goes
through ``GraphBackend`` with every factor on. Prints the median and p99
ISAM2 update time (the solver's update(s) and reading the estimate back) and
the whole keyframe's time (factors, trunk association, loop search, solver)
in the first and last fifth of the run (bounded means the ratio stays near 1),
the back end's total time against the drive's duration, and writes a PNG plot.
``--window-s`` sets ``isam2.window_s`` (``none``: full smoothing, no marginalisation).

    nice -n 10 .venv/bin/python bench/graph_perf.py --minutes 15 --plot bench/graph_perf.png
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from slam.graph import GraphBackend, GraphConfig
from slam.graph.synthetic import loop_scenario, position_errors, run_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=15.0, help="drive duration, minutes")
    parser.add_argument("--speed", type=float, default=1.0, help="m/s")
    parser.add_argument("--plot", default="bench/graph_perf.png", help="PNG path ('' for none)")
    defaults = GraphConfig().isam2
    parser.add_argument("--relinearize-skip", type=int, default=defaults.relinearize_skip)
    parser.add_argument("--relinearize-threshold", type=float, default=defaults.relinearize_threshold)
    parser.add_argument("--extra-iterations", type=int, default=defaults.extra_iterations)
    parser.add_argument("--window-s", default=str(defaults.window_s), help="isam2.window_s, seconds, or 'none'")
    args = parser.parse_args()
    window = None if args.window_s.lower() == "none" else float(args.window_s)
    radius = 15.0
    laps = args.minutes * 60 * args.speed / (2 * np.pi * radius)
    scenario = loop_scenario(radius_m=radius, laps=laps, speed=args.speed, frame_hz=10.0, imu_hz=200.0, odom_hz=50.0,
                             front_yaw_drift_deg_per_m=0.05, accel_bias=(0.03, -0.02, 0.01), n_trunks=120, seed=11)
    config = GraphConfig(isam2=dict(relinearize_skip=args.relinearize_skip, relinearize_threshold=args.relinearize_threshold,
                                    extra_iterations=args.extra_iterations, window_s=window))
    backend = GraphBackend(config, trunk_detector=scenario.detector())
    started = time.perf_counter()
    run_scenario(backend, scenario)
    total = time.perf_counter() - started
    updates = np.asarray(backend.update_seconds) * 1e3
    keyframes = np.asarray(backend.keyframe_seconds) * 1e3
    n = len(updates)
    fifth = max(n // 5, 1)
    stats = backend.stats()
    duration = scenario.stamps[-1] - scenario.stamps[0]
    errors = position_errors(backend.trajectory()[1], scenario.truth)
    print(f"drive: {duration / 60:.1f} min, {len(scenario.stamps)} frames, {n} keyframes, "
          f"{stats.get('landmarks_confirmed', 0)} landmarks, {stats.get('loop_closures', 0)} loop closures; "
          f"window {window} s: {stats.get('keyframes_marginalised', 0)} keyframes marginalised")
    for name, times in (("isam2 update", updates), ("whole keyframe", keyframes)):
        first, last = times[:fifth], times[-fifth:]
        print(f"{name} ms: median {np.median(times):.2f}, p99 {np.percentile(times, 99):.2f}, max {times.max():.2f}, "
              f"mean {times.mean():.2f}; first fifth: median {np.median(first):.2f} p99 {np.percentile(first, 99):.2f}; "
              f"last fifth: median {np.median(last):.2f} p99 {np.percentile(last, 99):.2f}; "
              f"ratio of medians last/first {np.median(last) / np.median(first):.2f}")
    print(f"back end total {total:.1f} s for {duration:.0f} s of data: {duration / total:.1f}x real time "
          f"(frames, IMU, odometry, landmarks, loop search, ISAM2)")
    print(f"position error vs truth: median {np.median(errors):.3f} m, max {errors.max():.3f} m")
    tenths = np.array_split(np.arange(n), 10)
    print("isam2 update ms, median per tenth of the keyframes: " + " ".join(f"{np.median(updates[t]):.1f}" for t in tenths))
    print("position error m, median per tenth of the frames: "
          + " ".join(f"{np.median(e):.3f}" for e in np.array_split(errors, 10)))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        span = 25
        for times, colour, name in ((keyframes, "tab:gray", "whole keyframe"), (updates, "tab:blue", "ISAM2 update")):
            ax.plot(np.arange(n), times, ".", ms=2, alpha=0.4, color=colour, label=f"{name}, per keyframe")
            if n > span:
                ax.plot(np.arange(span - 1, n), np.convolve(times, np.ones(span) / span, "valid"), "-", color=colour,
                        lw=1.5, label=f"{name}, mean of {span}")
        ax.set_xlabel("keyframe index")
        ax.set_ylabel("time per keyframe (ms)")
        ax.set_yscale("log")
        ax.set_title(f"GraphBackend, {duration / 60:.0f}-min synthetic drive, {n} keyframes, window {window} s")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
