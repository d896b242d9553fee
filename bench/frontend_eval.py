"""Front-end evaluation on simulated sites: trajectory error, DBH on our map vs the truth-pose map,
deskewing on/off, and KISS-ICP (the peer) on the same scans.

    .venv/bin/python bench/frontend_eval.py [--sites young mixed mature maple] [--trajectories loop exhaustive]
        [--speeds 0.5 1.0] [--duration 60] [--deskew-off-sites mature] [--no-dbh] [--no-peer]
        [--jsonl FILE] [--save-dir DIR --save-sites young]
    .venv/bin/python bench/frontend_eval.py --report FILE.jsonl | --diagnose RUN.npz | --rescore RUN.npz ...

Every scan of a run is simulated once and fed in lockstep to our front end (icp mode, anchored at the first
truth pose), KISS-ICP and the truth-pose map (each scan placed with its exact per-point pose, 2 cm voxels as
our map); at 1 m/s on ``--deskew-off-sites`` also to ours without deskewing. Per run it prints APE/RPE (evo,
SE(3)-aligned, metres) and median per-scan time of ours and KISS-ICP, DBH RMSE / bias / fail rate (cm, %) on
our map and on the truth-pose map, and the trunk-surface spread (RMS distance of slice points to the true stem).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import sim  # noqa: F401  (sim before treeslam.config)


def _simulation(site, trajectory, speed, duration):
    from sim.run import Simulation, make_config

    return Simulation(make_config(None, site=site, trajectory=trajectory, duration_s=duration, speed_m_s=speed))


def _ours(deskew: bool, anchor):
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    return Pipeline(load_config(overrides={"slam": {"mode": "icp", "deskew": deskew}}), anchor=anchor)


class KissPeer:
    """KISS-ICP 1.x fed scan by scan (lidar frame, its own deskewing); poses converted to the base frame."""

    def __init__(self, simulation):
        from kiss_icp.config import load_config as kiss_config
        from kiss_icp.kiss_icp import KissICP

        from treeslam.geometry import invert_se3

        cfg = kiss_config(None)
        cfg.data.max_range, cfg.data.min_range, cfg.data.deskew = 60.0, 1.0, True
        cfg.mapping.voxel_size = 0.6  # KISS-ICP's default rule: max_range / 100
        self.odom = KissICP(cfg)
        self.T_bl = simulation.lidar.T_base_lidar
        self.T_lb = invert_se3(self.T_bl)
        self.stamps, self.poses, self.times = [], [], []

    def feed(self, scan) -> None:
        t0 = time.perf_counter()
        self.odom.register_frame(scan.points.astype(np.float64), scan.times.astype(np.float64))
        self.times.append(time.perf_counter() - t0)
        self.stamps.append(scan.stamp)
        self.poses.append(self.T_bl @ self.odom.last_pose @ self.T_lb)


def world_points(simulation, scan) -> np.ndarray:
    """The scan's points placed with the exact base pose at each point's time, world frame (N,3) float64.

    The same points ``sim.api.truth_map`` gives (the simulator's ``ScanHits.world_points``), without a second
    raycast: one truth pose per distinct firing time, gathered per point."""
    t_unique, inverse = np.unique(scan.times, return_inverse=True)
    T = simulation.base_poses(scan.stamp + t_unique.astype(np.float64)) @ simulation.lidar.T_base_lidar
    p = scan.points.astype(np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    return np.einsum("nij,nj->ni", R[inverse], p) + t[inverse]


def dbh_records(points_world):
    """The DBH library's trees on a world-frame map: ``TreeRecord`` list and the per-tree ``TreeDbh`` (reasons, points)."""
    from slam.trees import trees_on_map
    from treeslam.config import load_config

    return trees_on_map(points_world, load_config())


def dbh_scores(records, simulation, trajectory_xyz, details: bool = False):
    """DBH RMSE, bias (cm) and fail rate (%) of DBH-library records on a world-frame map vs the site truth."""
    from dbh.evaluate import evaluate_dbh

    trees = simulation.forest.trees
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in trees])
    truth_dbh = np.array([t.dbh_m for t in trees])
    est_xy = np.array([[r.x, r.y] for r in records]).reshape(-1, 2)
    ev = evaluate_dbh(est_xy, np.array([r.dbh_m for r in records]), [r.status for r in records], truth_xy, truth_dbh,
                      trajectory_xyz=trajectory_xyz, max_distance_m=15.0)
    return (ev.summary(), ev) if details else ev.summary()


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


def evaluate_run(site, trajectory, speed, duration, with_dbh=True, with_peer=True, deskew_off=False, save=None, truth_window=True):
    """One simulated run, every scan simulated once and fed in lockstep to our front end (icp mode), optionally
    ours without deskewing, KISS-ICP and the truth-pose map (2 cm voxels, as our map). ``truth_window`` adds a
    second truth-pose map of the points our map takes (lidar range ``slam.min_range``..``slam.map_max_range``).

    Our map is anchored at the first truth pose (``Pipeline(anchor=...)``, what ``treeslam map --anchor`` does),
    so trees and trunk spread are scored in the world frame without fitting. ``save`` (a path) keeps both maps
    and both tree lists in an ``.npz`` for later diagnosis."""
    from slam.evaluation import trajectory_errors
    from slam.localmap import VoxelMap

    started = time.perf_counter()
    simulation = _simulation(site, trajectory, speed, duration)
    truth_stamps, truth_poses = simulation.truth_trajectory()
    anchor = (truth_stamps, truth_poses)
    tags = {"ours": True, **({"ours_nodeskew": False} if deskew_off else {})}
    pipelines = {tag: _ours(deskew, anchor) for tag, deskew in tags.items()}
    scan_times = {tag: [] for tag in tags}
    peer = KissPeer(simulation) if with_peer else None
    truth_map = VoxelMap(0.02) if with_dbh else None
    window = None
    if with_dbh and truth_window:
        slam_cfg = next(iter(pipelines.values())).config.slam
        window, truth_window_map = (slam_cfg.min_range, min(slam_cfg.max_range, slam_cfg.map_max_range)), VoxelMap(0.02)
    for kind, t, msg in simulation.events():
        for tag, pipeline in pipelines.items():
            t0 = time.perf_counter()
            pipeline.handle(kind, t, msg)
            if kind == "scan":
                scan_times[tag].append(time.perf_counter() - t0)
        if kind == "scan":
            if peer is not None:
                peer.feed(msg)
            if truth_map is not None:
                points = world_points(simulation, msg)
                truth_map.insert(points)
                if window is not None:
                    ranges = np.linalg.norm(msg.points, axis=1)
                    truth_window_map.insert(points[(ranges >= window[0]) & (ranges <= window[1])])
    row = {"site": site, "trajectory": trajectory, "speed": speed, "duration_s": duration, "scans": 0,
           "path_m": float(simulation.trajectory.distance(np.array([simulation.duration]))[0])}
    saved = {}
    for tag, pipeline in pipelines.items():
        result = pipeline.finish(estimate_trees=False)
        err = trajectory_errors(result.stamps, result.poses, truth_stamps, truth_poses)
        row["scans"] = len(result.stamps)
        row[f"{tag}_ape"], row[f"{tag}_rpe"] = err["ape_rmse"], err["rpe_rmse"]
        row[f"{tag}_ms"] = 1e3 * float(np.median(scan_times[tag]))
        row[f"{tag}_fallbacks"] = result.stats["fallbacks"]
        row[f"{tag}_spread_cm"] = trunk_spread(result.map_points, simulation)
        if with_dbh:
            records, estimates = dbh_records(result.map_points)
            row[f"{tag}_dbh"] = dbh_scores(records, simulation, result.poses[:, :3, 3])
            if save and tag == "ours":
                saved.update(ours_map=result.map_points, ours_trees=_records_array(records, estimates), ours_path=result.poses[:, :3, 3])
        del result
        pipelines[tag] = None
    if peer is not None:
        err = trajectory_errors(np.array(peer.stamps), np.stack(peer.poses), truth_stamps, truth_poses)
        row["kiss_ape"], row["kiss_rpe"], row["kiss_ms"] = err["ape_rmse"], err["rpe_rmse"], 1e3 * float(np.median(peer.times))
    else:
        row["kiss_ape"] = row["kiss_rpe"] = row["kiss_ms"] = float("nan")
    if truth_map is not None:
        points = truth_map.points()
        path = simulation.base_poses(simulation.scan_stamps())[:, :3, 3]
        row["truth_spread_cm"] = trunk_spread(points, simulation)
        records, estimates = dbh_records(points)
        row["truth_dbh"] = dbh_scores(records, simulation, path)
        if save:
            saved.update(truth_map=points, truth_trees=_records_array(records, estimates), truth_path=path)
        if window is not None:
            points = truth_window_map.points()
            records, estimates = dbh_records(points)
            row["truthwin_spread_cm"] = trunk_spread(points, simulation)
            row["truthwin_dbh"] = dbh_scores(records, simulation, path)
            if save:
                saved.update(truthwin_map=points, truthwin_trees=_records_array(records, estimates))
    if save and saved:
        np.savez(save, **saved)
    row["wall_s"] = time.perf_counter() - started
    return row


def _records_array(records, estimates) -> np.ndarray:
    """Trees as a structured array: x, y, dbh_m (m), status, reason, n_points (breast-height slice)."""
    dtype = [("x", "f8"), ("y", "f8"), ("dbh_m", "f8"), ("status", "U32"), ("reason", "U160"), ("n_points", "i8")]
    return np.array([(r.x, r.y, r.dbh_m, r.status, e.reason[:160], e.n_points) for r, e in zip(records, estimates)], dtype=dtype)


def _dbh_cell(d):
    return f"{d['rmse_cm']:.2f} / {d['bias_cm']:+.2f} / {d['fail_rate_percent']:.1f} ({d['n_matched']})" if d else "-"


def rescore(npz_path) -> dict:
    """DBH scores and trunk spread of the maps of a run saved with ``--save-dir``, with the DBH library as it is now.

    A long run's maps outlive the library it was scored with: this re-scores them (seed-1 site, as ``evaluate_run``)
    without simulating again. Returns ``{"ours": ..., "truth": ..., "truthwin": ...}`` per saved map, each
    ``{"dbh": dbh_scores(...), "spread_cm": trunk_spread(...)}``."""
    from types import SimpleNamespace

    from sim.forest import build_forest

    site = Path(npz_path).name.split("-")[0]
    data = np.load(npz_path)
    holder = SimpleNamespace(forest=build_forest(site, 1, build_scene=False))
    out = {}
    for m in ("ours", "truth", "truthwin"):
        if f"{m}_map" in data:
            points = data[f"{m}_map"]
            records, _ = dbh_records(points)
            path = data["ours_path"] if m == "ours" else data["truth_path"]
            out[m] = {"dbh": dbh_scores(records, holder, path), "spread_cm": trunk_spread(points, holder)}
    return out


def diagnose(npz_path, seeds=(0, 1, 2)) -> None:  # noqa: C901 (a report, read top to bottom)
    """Why DBH fails on one saved run (``--save-dir``): per map (ours, truth-pose, truth-pose in our range window),
    failures by true DBH and by reason, the stems that fail on ours only with their local surface spread and
    slice points on both maps, and the fail rate of the DBH library's RANSAC seeds on each map."""
    from dbh.evaluate import evaluate_dbh
    from scipy.spatial import cKDTree
    from sim.forest import build_forest
    from slam.trees import trees_on_map
    from treeslam.config import load_config

    site = Path(npz_path).name.split("-")[0]
    data = np.load(npz_path)
    trees = build_forest(site, 1, build_scene=False).trees
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in trees])
    truth_dbh = np.array([t.dbh_m for t in trees])
    z_ground = np.array([t.z_ground for t in trees])
    nn = cKDTree(truth_xy).query(truth_xy, k=2)[0][:, 1]
    maps = [m for m in ("ours", "truth", "truthwin") if f"{m}_map" in data]
    paths = {"ours": data["ours_path"], "truth": data["truth_path"], "truthwin": data["truth_path"]}

    def score(trees_arr, path):
        return evaluate_dbh(np.column_stack([trees_arr["x"], trees_arr["y"]]), trees_arr["dbh_m"], list(trees_arr["status"]),
                            truth_xy, truth_dbh, trajectory_xyz=path, max_distance_m=15.0)

    def stem_stats(points, ti):
        """Per true stem: slice points (1.0-1.6 m, within 10 cm of the surface), their RMS distance to it (cm),
        and, from a circle fitted to them (Kasa), the shell RMS about that circle (blur, cm) and its centre's
        offset from the true centre (cm): blur spoils a DBH fit, an offset of the whole stem does not."""
        dist, idx = cKDTree(truth_xy).query(points[:, :2].astype(np.float64))
        h = points[:, 2] - z_ground[idx]
        off = dist - truth_dbh[idx] / 2
        sel = (h > 1.0) & (h < 1.6) & (np.abs(off) < 0.10) & np.isin(idx, ti)
        n = np.bincount(idx[sel], minlength=len(trees))
        rms = np.sqrt(np.bincount(idx[sel], off[sel] ** 2, minlength=len(trees)) / np.maximum(n, 1))
        order = np.argsort(idx[sel], kind="stable")
        xy, owner = points[sel][order, :2].astype(np.float64), idx[sel][order]
        blur, shift = np.full(len(trees), np.nan), np.full(len(trees), np.nan)
        for t, group in zip(*np.unique(owner, return_index=True)):  # one small least-squares per stem
            q = xy[group : group + n[t]] - truth_xy[t]
            if len(q) < 10:
                continue
            sol = np.linalg.lstsq(np.column_stack([2 * q, np.ones(len(q))]), (q**2).sum(1), rcond=None)[0]
            r = np.sqrt(max(sol[2] + sol[0] ** 2 + sol[1] ** 2, 0.0))
            blur[t] = 100 * np.sqrt(np.mean((np.linalg.norm(q - sol[:2], axis=1) - r) ** 2))
            shift[t] = 100 * np.hypot(sol[0], sol[1])
        return n[ti], 100 * rms[ti], blur[ti], shift[ti]

    per = {}
    for m in maps:
        ev = score(data[f"{m}_trees"], paths[m])
        p = ev.pairs
        est = data[f"{m}_trees"][p["estimate_index"]]
        per[m] = {int(t): (bool(f), str(e["reason"] or e["status"]), float(err)) for t, f, e, err in zip(p["truth_index"], p["failed"], est, p["error_m"])}
        print(f"{m}: {ev.n_matched} matched of {ev.n_truth} in scope, {ev.n_failed} failed ({100 * ev.fail_rate:.1f} %)")
    bins = [(0.0, 0.10), (0.10, 0.15), (0.15, 0.20), (0.20, 1.0)]
    print("\n| true DBH | " + " | ".join(f"{m}: failed / matched" for m in maps) + " |")
    print("|---|" + "---|" * len(maps))
    for lo, hi in bins:
        cells = []
        for m in maps:
            ts = [t for t in per[m] if lo <= truth_dbh[t] < hi]
            cells.append(f"{sum(per[m][t][0] for t in ts)} / {len(ts)}")
        print(f"| {100 * lo:.0f}-{100 * hi:.0f} cm | " + " | ".join(cells) + " |")
    print("\nfailure reasons (first words):")
    for m in maps:
        reasons = {}
        for f, r, err in per[m].values():
            if f:
                key = "ok but |error| > 20 cm" if r == "ok" else " ".join(r.split()[:5])
                reasons[key] = reasons.get(key, 0) + 1
        print(f"  {m}: {reasons}")
    only = sorted(t for t in per["ours"] if per["ours"][t][0] and t in per["truth"] and not per["truth"][t][0])
    both = [t for t in per["ours"] if t in per["truth"]]
    if only:
        n_o, s_o, b_o, c_o = stem_stats(data["ours_map"], np.array(only))
        n_t, s_t, b_t, c_t = stem_stats(data["truth_map"], np.array(only))
        print(f"\n{len(only)} stems fail on ours only (of {len(both)} matched on both):")
        print("| tree | true DBH cm | nearest stem m | reason on ours | slice points ours / truth | surface RMS cm ours / truth "
              "| shell about fitted circle cm ours / truth | fitted centre offset cm ours / truth |")
        print("|---|---|---|---|---|---|---|---|")
        for k, t in enumerate(only):
            print(f"| {t} | {100 * truth_dbh[t]:.1f} | {nn[t]:.2f} | {per['ours'][t][1][:70]} | {n_o[k]} / {n_t[k]} | {s_o[k]:.2f} / {s_t[k]:.2f} "
                  f"| {b_o[k]:.2f} / {b_t[k]:.2f} | {c_o[k]:.2f} / {c_t[k]:.2f} |")
    if both:
        n_ao, s_ao, b_ao, c_ao = stem_stats(data["ours_map"], np.array(both))
        n_at, s_at, b_at, c_at = stem_stats(data["truth_map"], np.array(both))
        print(f"all {len(both)} stems matched on both, medians ours / truth: slice points {np.median(n_ao):.0f} / {np.median(n_at):.0f}, "
              f"surface RMS {np.median(s_ao):.2f} / {np.median(s_at):.2f} cm, shell about the fitted circle "
              f"{np.nanmedian(b_ao):.2f} / {np.nanmedian(b_at):.2f} cm, fitted centre offset {np.nanmedian(c_ao):.2f} / {np.nanmedian(c_at):.2f} cm")
    flips = sum(per["ours"][t][0] != per["truth"][t][0] for t in both)
    print(f"stems whose pass/fail differs between ours and truth: {flips} of {len(both)}")
    if seeds:
        print("\nfail rate % by DBH RANSAC seed (dbh.seed):")
    for m in maps if seeds else []:
        rates = []
        for seed in seeds:
            records, _ = trees_on_map(data[f"{m}_map"], load_config(overrides={"dbh": {"seed": int(seed)}}))
            arr = _records_array(records, _)
            rates.append(100 * score(arr, paths[m]).fail_rate)
        print(f"  {m}: " + ", ".join(f"seed {sd}: {r:.1f}" for sd, r in zip(seeds, rates)))


_HEADER = ("| site | traj | m/s | scans | path m | APE ours m | APE KISS-ICP m | RPE ours m/1m | RPE KISS m/1m | ms/scan ours | ms/scan KISS "
           "| fallbacks |\n|---|---|---|---|---|---|---|---|---|---|---|---|")


def _trajectory_line(r) -> str:
    return (f"| {r['site']} | {r['trajectory']} | {r['speed']:.1f} | {r['scans']} | {r['path_m']:.0f} | {r['ours_ape']:.3f} | {r['kiss_ape']:.3f} | "
            f"{r['ours_rpe']:.3f} | {r['kiss_rpe']:.3f} | {r['ours_ms']:.1f} | {r['kiss_ms']:.1f} | {r['ours_fallbacks']} |")


def print_tables(rows) -> None:
    """The trajectory, DBH, deskew and KISS-ICP verdict tables (markdown) of evaluated runs."""
    print(_HEADER)
    for r in rows:
        print(_trajectory_line(r))
    dbh = [r for r in rows if "ours_dbh" in r]
    if dbh:
        print("\n| site | traj | m/s | DBH ours: RMSE cm / bias cm / fail % (matched) | DBH truth-pose map, all ranges | "
              "truth-pose map, ours' range window | trunk spread cm: ours / truth / truth window |")
        print("|---|---|---|---|---|---|---|")
        for r in dbh:
            print(f"| {r['site']} | {r['trajectory']} | {r['speed']:.1f} | {_dbh_cell(r.get('ours_dbh'))} | {_dbh_cell(r.get('truth_dbh'))} | "
                  f"{_dbh_cell(r.get('truthwin_dbh'))} | {r['ours_spread_cm']:.2f} / {r.get('truth_spread_cm', float('nan')):.2f} / "
                  f"{r.get('truthwin_spread_cm', float('nan')):.2f} |")
    fast = [r for r in rows if "ours_nodeskew_ape" in r]
    if fast:
        print("\n| site | traj | m/s | deskew | APE m | trunk spread cm | DBH RMSE cm / bias cm / fail % (matched) |")
        print("|---|---|---|---|---|---|---|")
        for r in fast:
            for tag, label in (("ours", "on"), ("ours_nodeskew", "off")):
                print(f"| {r['site']} | {r['trajectory']} | {r['speed']:.1f} | {label} | {r[f'{tag}_ape']:.3f} | {r[f'{tag}_spread_cm']:.2f} | "
                      f"{_dbh_cell(r.get(f'{tag}_dbh'))} |")
    peer = [r for r in rows if np.isfinite(r["kiss_ape"])]
    if peer:
        wins = sum(r["ours_ape"] < r["kiss_ape"] for r in peer)
        print(f"\nours has lower APE than KISS-ICP on {wins} of {len(peer)} runs")
        for r in peer:
            verdict = "ours lower" if r["ours_ape"] < r["kiss_ape"] else "KISS-ICP lower or equal"
            print(f"  {r['site']} {r['trajectory']} {r['speed']:.1f} m/s: APE {r['ours_ape']:.3f} vs {r['kiss_ape']:.3f} m "
                  f"({r['kiss_ape'] / r['ours_ape']:.1f}x), {verdict}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", nargs="+", default=["young", "mixed", "mature", "maple"])
    parser.add_argument("--trajectories", nargs="+", default=["loop", "exhaustive"])
    parser.add_argument("--speeds", nargs="+", type=float, default=[0.5, 1.0])
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of each run (short runs: say so)")
    parser.add_argument("--deskew-off-sites", nargs="*", default=["mature"], help="sites also run without deskewing at >= 1 m/s")
    parser.add_argument("--save-dir", help="keep maps and tree lists of --save-sites here (<site>-<traj>-<speed>.npz)")
    parser.add_argument("--save-sites", nargs="*", default=["young"])
    parser.add_argument("--no-dbh", action="store_true")
    parser.add_argument("--no-truth-window", action="store_true", help="leave out the truth-pose map cut to our map's range window")
    parser.add_argument("--no-peer", action="store_true", help="leave KISS-ICP out (its columns show nan)")
    parser.add_argument("--jsonl", help="also append each run's figures to this JSON-lines file as it finishes")
    parser.add_argument("--report", help="run nothing: print the tables of the runs in this JSON-lines file")
    parser.add_argument("--diagnose", help="run nothing: why DBH fails on the run saved in this .npz (--save-dir)")
    parser.add_argument("--rescore", nargs="+", help="run nothing: DBH table rows of runs saved in these .npz (--save-dir), "
                        "scored with the DBH library as it is now")
    parser.add_argument("--diagnose-seeds", nargs="*", type=int, default=[0, 1, 2], help="DBH RANSAC seeds tried on each map")
    args = parser.parse_args()
    # everything a run imports late, imported now: a library edited during a long grid cannot split versions
    import dbh.estimate, dbh.evaluate, kiss_icp.kiss_icp, slam.evaluation, slam.localmap, slam.trees  # noqa: E401, F401
    if args.diagnose:
        diagnose(args.diagnose, args.diagnose_seeds)
        return
    if args.rescore:
        print("| run | DBH ours: RMSE cm / bias cm / fail % (matched) | DBH truth-pose map, all ranges | "
              "truth-pose map, ours' range window | trunk spread cm: ours / truth / truth window |\n|---|---|---|---|---|")
        for path in args.rescore:
            r = rescore(path)
            spread = " / ".join(f"{r[m]['spread_cm']:.2f}" if m in r else "-" for m in ("ours", "truth", "truthwin"))
            print(f"| {Path(path).stem} | " + " | ".join(_dbh_cell(r[m]["dbh"] if m in r else None) for m in ("ours", "truth", "truthwin"))
                  + f" | {spread} |", flush=True)
        return
    if args.report:
        with open(args.report) as f:
            print_tables([json.loads(line) for line in f if line.strip()])
        return
    rows = []
    print(f"# front-end evaluation, {args.duration:.0f} s per run")
    print(_HEADER)
    for site in args.sites:
        for trajectory in args.trajectories:
            for speed in args.speeds:
                save = None
                if args.save_dir and site in args.save_sites:
                    Path(args.save_dir).mkdir(parents=True, exist_ok=True)
                    save = Path(args.save_dir) / f"{site}-{trajectory}-{speed:.1f}.npz"
                try:
                    row = evaluate_run(site, trajectory, speed, args.duration, with_dbh=not args.no_dbh, with_peer=not args.no_peer,
                                       deskew_off=speed >= 1.0 and site in args.deskew_off_sites, save=save,
                                       truth_window=not args.no_truth_window)
                except Exception as exc:  # one broken run (e.g. a library edited mid-grid) must not lose the others
                    print(f"| {site} | {trajectory} | {speed:.1f} | failed: {type(exc).__name__}: {exc} |", flush=True)
                    continue
                rows.append(row)
                if args.jsonl:
                    with open(args.jsonl, "a") as f:
                        f.write(json.dumps(row, default=float) + "\n")
                print(f"{_trajectory_line(row)}  (wall {row['wall_s']:.0f} s)", flush=True)
    print()
    print_tables(rows)


if __name__ == "__main__":
    main()
