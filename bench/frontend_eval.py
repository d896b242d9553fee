"""Front-end evaluation on simulated sites: trajectory error, DBH on our map vs the truth-pose map,
deskewing on/off, and KISS-ICP (the peer) on the same scans.

    .venv/bin/python bench/frontend_eval.py [--sites young mixed mature maple] [--trajectories loop exhaustive]
        [--speeds 0.5 1.0] [--duration 30] [--no-dbh] [--markdown]

Per run it prints: APE/RPE (evo, SE(3)-aligned, metres) and per-scan time for ours (icp mode) and
KISS-ICP; DBH RMSE / bias / fail rate (cm, %) on our map and on the map built from ground-truth
poses (``sim.api.truth_map``, thinned to the same 2 cm voxels); at 1 m/s also ours without
deskewing, with the trunk-surface spread (RMS distance of slice points to the true stem circle).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import sim  # noqa: F401  (sim before treeslam.config)


def _simulation(site, trajectory, speed, duration):
    from sim.run import Simulation, make_config

    return Simulation(make_config(None, site=site, trajectory=trajectory, duration_s=duration, speed_m_s=speed))


def run_ours(simulation, deskew: bool = True, anchor=None):
    from slam.mapper import run_events
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    pipeline = Pipeline(load_config(overrides={"slam": {"mode": "icp", "deskew": deskew}}), anchor=anchor)
    timing = run_events(pipeline, simulation.events())
    result = pipeline.finish(estimate_trees=False)
    return result, timing


def run_kiss_icp(simulation):
    """KISS-ICP 1.x on the same scans (lidar frame, its own deskewing); poses converted to the base frame."""
    from kiss_icp.config import load_config as kiss_config
    from kiss_icp.kiss_icp import KissICP

    from slam.frame import Extrinsics
    from treeslam.geometry import invert_se3

    cfg = kiss_config(None)
    cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = 60.0, 1.0, True
    cfg.mapping.voxel_size = 0.6  # KISS-ICP's default rule: max_range / 100
    odom = KissICP(cfg)
    T_bl = Extrinsics.from_sensors(simulation.config.sensors).T_base_lidar
    stamps, poses, times = [], [], []
    for kind, _, msg in simulation.events():
        if kind != "scan":
            continue
        t0 = time.perf_counter()
        odom.register_frame(msg.points.astype(np.float64), msg.times.astype(np.float64))
        times.append(time.perf_counter() - t0)
        stamps.append(msg.stamp)
        poses.append(T_bl @ odom.last_pose @ invert_se3(T_bl))
    return np.array(stamps), np.stack(poses), np.array(times)


def dbh_scores(points_world, simulation, trajectory_xyz):
    """DBH RMSE, bias (cm) and fail rate (%) of the DBH library on a world-frame map vs the site truth."""
    from dbh.evaluate import evaluate_dbh
    from slam.trees import trees_on_map
    from treeslam.config import load_config

    records, _ = trees_on_map(points_world, load_config())
    trees = simulation.forest.trees
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in trees])
    truth_dbh = np.array([t.dbh_m for t in trees])
    est_xy = np.array([[r.x, r.y] for r in records]).reshape(-1, 2)
    ev = evaluate_dbh(est_xy, np.array([r.dbh_m for r in records]), [r.status for r in records], truth_xy, truth_dbh,
                      trajectory_xyz=trajectory_xyz, max_distance_m=15.0)
    return ev.summary()


def trunk_spread(points_world, simulation):
    """RMS distance (cm) of points 1.2-1.4 m above ground within 10 cm of a true stem surface to that surface."""
    from scipy.spatial import cKDTree

    trees = simulation.forest.trees
    centers = np.array([[t.x_bh, t.y_bh] for t in trees])
    radii = np.array([t.dbh_m / 2 for t in trees])
    z_ground = np.array([t.z_ground for t in trees])
    dist, idx = cKDTree(centers).query(points_world[:, :2].astype(np.float64))
    height = points_world[:, 2] - z_ground[idx]
    off = dist - radii[idx]
    sel = (height > 1.2) & (height < 1.4) & (np.abs(off) < 0.10)
    return float(100 * np.sqrt(np.mean(off[sel] ** 2))) if sel.any() else float("nan")


def truth_map_points(site, trajectory, speed, duration):
    from sim.api import truth_map
    from slam.localmap import VoxelMap

    truth = truth_map(site, trajectory, speed, duration=duration)
    vm = VoxelMap(0.02)
    vm.insert(truth.points)
    return vm.points(), truth.poses[:, :3, 3]


def evaluate_run(site, trajectory, speed, duration, with_dbh=True, with_peer=True):
    """One simulated run. Our map is anchored at the first truth pose (``Pipeline(anchor=...)``, what
    ``treeslam map --anchor`` does), so trees and trunk spread are scored in the world frame without fitting
    (an SE(3) fit of a short, nearly straight path leaves the roll about it unconstrained)."""
    from slam.evaluation import trajectory_errors

    simulation = _simulation(site, trajectory, speed, duration)
    truth_stamps, truth_poses = simulation.truth_trajectory()
    row = {"site": site, "trajectory": trajectory, "speed": speed, "scans": 0}
    variants = [True, False] if speed >= 1.0 else [True]
    for deskew in variants:
        result, timing = run_ours(simulation, deskew, anchor=(truth_stamps, truth_poses))
        err = trajectory_errors(result.stamps, result.poses, truth_stamps, truth_poses)
        tag = "ours" if deskew else "ours_nodeskew"
        row["scans"] = len(result.stamps)
        row[f"{tag}_ape"], row[f"{tag}_rpe"] = err["ape_rmse"], err["rpe_rmse"]
        row[f"{tag}_ms"] = 1e3 * timing["scan_time_median_s"]
        row[f"{tag}_fallbacks"] = result.stats["fallbacks"]
        row[f"{tag}_spread_cm"] = trunk_spread(result.map_points, simulation)
        if with_dbh:
            row[f"{tag}_dbh"] = dbh_scores(result.map_points, simulation, result.poses[:, :3, 3])
        del result
    if with_peer:
        stamps, poses, times = run_kiss_icp(simulation)
        err = trajectory_errors(stamps, poses, truth_stamps, truth_poses)
        row["kiss_ape"], row["kiss_rpe"], row["kiss_ms"] = err["ape_rmse"], err["rpe_rmse"], 1e3 * float(np.median(times))
    else:
        row["kiss_ape"] = row["kiss_rpe"] = row["kiss_ms"] = float("nan")
    if with_dbh:
        points, traj = truth_map_points(site, trajectory, speed, duration)
        row["truth_spread_cm"] = trunk_spread(points, simulation)
        row["truth_dbh"] = dbh_scores(points, simulation, traj)
    return row


def _dbh_cell(d):
    return f"{d['rmse_cm']:.2f} / {d['bias_cm']:+.2f} / {d['fail_rate_percent']:.1f} ({d['n_matched']})" if d else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", nargs="+", default=["young", "mixed", "mature", "maple"])
    parser.add_argument("--trajectories", nargs="+", default=["loop", "exhaustive"])
    parser.add_argument("--speeds", nargs="+", type=float, default=[0.5, 1.0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds of each run (short runs: say so)")
    parser.add_argument("--no-dbh", action="store_true")
    parser.add_argument("--no-peer", action="store_true", help="leave KISS-ICP out (its columns show nan)")
    parser.add_argument("--jsonl", help="also append each run's figures to this JSON-lines file as it finishes")
    args = parser.parse_args()
    rows = []
    print(f"# front-end evaluation, {args.duration:.0f} s per run")
    print("| site | traj | m/s | scans | APE ours m | APE KISS-ICP m | RPE ours m/1m | RPE KISS m/1m | ms/scan ours | ms/scan KISS | fallbacks |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for site in args.sites:
        for trajectory in args.trajectories:
            for speed in args.speeds:
                row = evaluate_run(site, trajectory, speed, args.duration, with_dbh=not args.no_dbh, with_peer=not args.no_peer)
                rows.append(row)
                if args.jsonl:
                    with open(args.jsonl, "a") as f:
                        f.write(json.dumps(row, default=float) + "\n")
                print(f"| {site} | {trajectory} | {speed:.1f} | {row['scans']} | {row['ours_ape']:.3f} | {row['kiss_ape']:.3f} | {row['ours_rpe']:.3f} | "
                      f"{row['kiss_rpe']:.3f} | {row['ours_ms']:.1f} | {row['kiss_ms']:.1f} | {row['ours_fallbacks']} |", flush=True)
    if not args.no_dbh:
        print("\n| site | traj | m/s | DBH ours: RMSE cm / bias cm / fail % (matched) | DBH truth-pose map | trunk spread ours cm | truth cm |")
        print("|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['site']} | {r['trajectory']} | {r['speed']:.1f} | {_dbh_cell(r.get('ours_dbh'))} | {_dbh_cell(r.get('truth_dbh'))} | "
                  f"{r['ours_spread_cm']:.2f} | {r.get('truth_spread_cm', float('nan')):.2f} |")
    fast = [r for r in rows if "ours_nodeskew_ape" in r]
    if fast:
        print("\n| site | traj | deskew | APE m | trunk spread cm | DBH RMSE cm / bias cm / fail % (matched) |")
        print("|---|---|---|---|---|---|")
        for r in fast:
            for tag, label in (("ours", "on"), ("ours_nodeskew", "off")):
                print(f"| {r['site']} | {r['trajectory']} | {label} | {r[f'{tag}_ape']:.3f} | {r[f'{tag}_spread_cm']:.2f} | {_dbh_cell(r.get(f'{tag}_dbh'))} |")
    if not args.no_peer:
        wins = sum(r["ours_ape"] < r["kiss_ape"] for r in rows)
        print(f"\nours has lower APE than KISS-ICP on {wins} of {len(rows)} runs")


if __name__ == "__main__":
    main()
