"""Is dbh_sigma_m honest? Coverage of the true DBH errors by 1 and 2 sigma, per site and map.

    nice -n 10 .venv/bin/python bench/dbh_sigma.py [--seeds 1 2] [--sites young mixed mature maple]
                                                   [--slam mature:1 mixed:2] [--no-slam]

For a Gaussian error with an honest sigma, 68.3 % of |error| fall within 1 sigma, 95.4 % within
2 sigma, and the median of |error| / sigma is 0.674. Two kinds of maps:

* truth-pose maps, "loop": every 5th scan of each site's loop at 0.5 m/s placed with its exact
  pose, the trees' truth boxes, the scored trees of ``bench/dbh_table.py`` (DBH >= 10 cm, seen
  closer than 10 m, at most 60 per site), per simulation seed (built once, cached under ``runs/cache/``);
  most stems are seen from several sides;
* truth-pose maps, "30 s": the first 30 s of the loop at 1 m/s, every 3rd scan, exact poses, the
  same scoring: most stems are seen from one side only;
* SLAM maps: ``treeslam simulate --site S --seed N --speed 1.0 --duration 30`` then ``treeslam map``
  anchored on the truth (graph mode, the default), cached under ``runs/cache/dbh_sigma_slam_S_seedN``;
  the DBH of the map is recomputed with the current code, weighted by the map's hit counts as ``treeslam map``
  does (``slam.trees.trees_on_map``: DTM,
  automatic trunk detection, the default method), and matched to the truth within 0.5 m.

The sigma model's constants (``dbh.model_error_ratio``, ``dbh.out_of_roundness``: Gaussian maximum
likelihood, every map weighted alike; ``dbh.surface_noise_m``: the shell thickness of the truth-pose
maps) were calibrated on seed 1 (truth-pose maps and the mature seed-1 SLAM map); seed 2 and the
mixed seed-2 SLAM map are held out. Failures (not ok, or |error| > 20 cm) are left out, as in the paper's RMSE. A first run
builds the maps (about 10 minutes on 2 cores); later runs take about a minute.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from dbh_data import CACHE, SITES  # noqa: E402
from dbh_table import MAX_DISTANCE_M, MIN_DBH_M, site_slices, truth_boxes  # noqa: E402

from dbh.config import DbhConfig  # noqa: E402
from dbh.estimate import TreeSlices, fit_slices, select_slices  # noqa: E402

SIGMA_KEYS = ("model_error_ratio", "out_of_roundness", "surface_noise_m")
"""The config keys of the sigma model (printed with the table)."""
CALIBRATION_SEED = 1
CALIBRATION_SLAM = ("mature", 1)
GATE_M = 0.5
MAX_ERROR_M = 0.20


def coverage(error: np.ndarray, sigma: np.ndarray) -> dict:
    """Share of |error| within 1 and 2 sigma, median |error| / sigma, RMSE and bias (cm), median sigma (cm)."""
    z = np.abs(error) / sigma
    return {"n": len(error), "cov1": float(np.mean(z <= 1)), "cov2": float(np.mean(z <= 2)), "median_z": float(np.median(z)),
            "rmse_cm": 100 * float(np.sqrt(np.mean(error**2))), "bias_cm": 100 * float(np.mean(error)),
            "sigma_cm": 100 * float(np.median(sigma))}


def scored(dbh: np.ndarray, sigma: np.ndarray, ok: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Errors and sigmas of the non-failed trees (ok, finite, |error| <= 20 cm)."""
    error = dbh - truth
    good = ok & np.isfinite(error) & np.isfinite(sigma) & (np.abs(np.nan_to_num(error, nan=1.0)) <= MAX_ERROR_M)
    return error[good], sigma[good]


SHORT_DRIVE_S = 30.0
"""Seconds of the short truth-pose drives (1 m/s, every 3rd scan): most stems seen from one side."""


def short_drive_slices(site: str, config: DbhConfig, seed: int = 1) -> tuple[TreeSlices, dict]:
    """The 0.60 m slices of the scored trees of a 30 s truth-pose drive at 1 m/s, and their truth (cached)."""
    path = CACHE / f"dbh_sigma_short_{site}_seed{seed}.npz"
    if not path.is_file():
        from dbh.evaluate import min_observation_distance
        from dbh.ground import build_dtm
        from sim import truth_map

        CACHE.mkdir(parents=True, exist_ok=True)
        tm = truth_map(site, "loop", speed=1.0, seed=seed, duration=SHORT_DRIVE_S, scan_stride=3)
        trees = tm.trees_array()
        distance = min_observation_distance(np.column_stack([trees["x_bh"], trees["y_bh"]]), tm.poses[:, :3, 3])
        trees = trees[(distance <= MAX_DISTANCE_M) & (trees["dbh_m"] >= MIN_DBH_M)]
        points = tm.points.astype(float)
        s = select_slices(points, truth_boxes(trees), build_dtm(points, config.ground), config)
        np.savez(path, tree_ids=s.tree_ids, center_xy=s.center_xy, z_ground=s.z_ground, breast_z=s.breast_z,
                 points=s.points.astype(np.float32), tree_index=s.tree_index, thickness=s.thickness_m, dbh_m=trees["dbh_m"])
    d = np.load(path)
    n = len(d["tree_ids"])
    slices = TreeSlices(d["tree_ids"], d["center_xy"], d["z_ground"], d["breast_z"], d["points"].astype(float),
                        d["tree_index"], float(d["thickness"]), [""] * n, [""] * n)
    return slices, {"dbh_m": d["dbh_m"]}


def truth_pose_rows(sites: list[str], seeds: list[int], config: DbhConfig) -> list[tuple]:
    rows = []
    for seed in seeds:
        for site, kind in [(s, k) for k in ("truth poses, loop", "truth poses, 30 s") for s in sites]:
            load = site_slices if kind.endswith("loop") else short_drive_slices
            slices, truth = load(site, config, seed=seed)
            results = fit_slices(slices, config)
            dbh = np.array([r.dbh_m for r in results])
            sigma = np.array([r.dbh_sigma_m for r in results])
            ok = np.array([r.status == "ok" for r in results])
            split = "calibration" if seed == CALIBRATION_SEED else "held out"
            rows.append((split, kind, site, seed, coverage(*scored(dbh, sigma, ok, truth["dbh_m"]))))
            print(f"  {kind} {site} seed {seed}: {len(results)} trees", flush=True)
    return rows


def slam_map(site: str, seed: int) -> Path:
    """The cached SLAM run folder of ``site``/``seed`` (simulated and mapped on first use)."""
    base = CACHE / f"dbh_sigma_slam_{site}_seed{seed}"
    sim_dir, map_dir = base / "sim", base / "map"
    exe = str(Path(sys.executable).parent / "treeslam")
    if not (sim_dir / "truth" / "trees.csv").is_file():
        subprocess.run([exe, "simulate", "--site", site, "--seed", str(seed), "--speed", "1.0", "--duration", "30",
                        "--out", str(sim_dir), "--force"], check=True)
    if not (map_dir / "map.ply").is_file():
        subprocess.run([exe, "map", str(sim_dir / "sim.bag"), "--out", str(map_dir), "--anchor",
                        str(sim_dir / "truth" / "trajectory.tum"), "--force"], check=True)
    return base


def map_scores(map_path: Path, base: Path, config=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """The scored trees of a SLAM map of the run folder ``base`` (DBH weighted by the map's hit counts, as ``treeslam map``
    scores it; ``config`` the treeslam config, default ``load_config()``): each one's DBH error (m), sigma (m), ok flag,
    and its true DBH (m) (trees >= MIN_DBH_M seen within MAX_DISTANCE_M, matched within GATE_M), and how many trees the
    map has."""
    from dbh.evaluate import match_trees, min_observation_distance
    from dbh.io import read_map, read_truth_csv
    from slam.trees import trees_on_map
    from treeslam.config import load_config
    from treeslam.tum import read_tum

    cloud = read_map(map_path)
    _, estimates = trees_on_map(cloud.points, config or load_config(), weights=cloud.weights)
    truth = read_truth_csv(base / "sim" / "truth" / "trees.csv")
    truth_xy = np.column_stack([truth["x"], truth["y"]])
    trajectory = read_tum(base / "sim" / "truth" / "trajectory.tum")[1][:, :3, 3]
    distance = min_observation_distance(truth_xy, trajectory)
    ti, ei = match_trees(np.array([[e.x, e.y] for e in estimates]).reshape(-1, 2), truth_xy, GATE_M)
    keep = (truth["dbh_m"][ti] >= MIN_DBH_M) & (distance[ti] <= MAX_DISTANCE_M)
    ti, ei = ti[keep], ei[keep]
    dbh = np.array([estimates[e].dbh_m for e in ei])
    sigma = np.array([estimates[e].dbh_sigma_m for e in ei])
    ok = np.array([estimates[e].status == "ok" for e in ei], bool)
    return dbh, sigma, ok, truth["dbh_m"][ti], len(estimates)


def slam_row(site: str, seed: int) -> tuple:
    base = slam_map(site, seed)
    dbh, sigma, ok, truth_dbh, n_trees = map_scores(base / "map" / "map.ply", base)
    split = "calibration" if (site, seed) == CALIBRATION_SLAM else "held out"
    print(f"  SLAM map {site} seed {seed}: {n_trees} trees on the map, {len(dbh)} scored", flush=True)
    return (split, "SLAM (graph)", site, seed, coverage(*scored(dbh, sigma, ok, truth_dbh)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--sites", nargs="+", default=list(SITES), choices=SITES)
    parser.add_argument("--slam", nargs="*", default=["mature:1", "mixed:2"], help="SITE:SEED of the SLAM maps")
    parser.add_argument("--no-slam", action="store_true")
    args = parser.parse_args()
    started = time.perf_counter()
    config = DbhConfig()
    rows = truth_pose_rows(args.sites, args.seeds, config)
    if not args.no_slam:
        for spec in args.slam:
            site, seed = spec.split(":")
            rows.append(slam_row(site, int(seed)))
    constants = ", ".join(f"{key} {getattr(config, key)}" for key in SIGMA_KEYS if hasattr(config, key))
    print(f"\ndbh_sigma_m with {constants} (default method); a Gaussian gives 68.3 % / 95.4 % / 0.674\n")
    print("| split | map | site | seed | trees | RMSE cm | bias cm | median sigma cm | within 1 sigma | within 2 sigma | median abs(error)/sigma |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for split, kind, site, seed, c in rows:
        print(f"| {split} | {kind} | {site} | {seed} | {c['n']} | {c['rmse_cm']:.2f} | {c['bias_cm']:+.2f} | {c['sigma_cm']:.2f} | "
              f"{100 * c['cov1']:.0f} % | {100 * c['cov2']:.0f} % | {c['median_z']:.2f} |")
    print()
    for split in ("calibration", "held out"):
        for group in ("truth poses, loop", "truth poses, 30 s", "SLAM (graph)"):
            sel = [c for s, kind, _, _, c in rows if s == split and kind == group]
            if sel:
                n = sum(c["n"] for c in sel)
                cov1 = sum(c["cov1"] * c["n"] for c in sel) / n
                cov2 = sum(c["cov2"] * c["n"] for c in sel) / n
                print(f"{split}, {group}, pooled: {n} trees, {100 * cov1:.1f} % within 1 sigma, {100 * cov2:.1f} % within 2 sigma")
    print(f"\n{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
