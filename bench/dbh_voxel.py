"""Does thinning the map to one point per voxel bias DBH? Truth-pose maps, raw against voxelised.

Builds a map from exact ground-truth poses (``sim.api.truth_map``), thins it the
way the mapper's output map is thinned (``slam.localmap.voxel_downsample``:
first point per voxel), and scores automatic segmentation + the default DBH
method against the truth on each. Any difference is the thinning's alone.

    .venv/bin/python bench/dbh_voxel.py --site mature --duration 60
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import sim  # noqa: F401  (sim before treeslam.config)


def score(points: np.ndarray, truth_xy, truth_dbh, trajectory_xyz) -> dict:
    from dbh.estimate import estimate_trees
    from dbh.evaluate import evaluate_dbh
    from dbh.ground import build_dtm
    from dbh.segment import boxes_from_detections, detect_trunks

    ground = build_dtm(points)
    results = estimate_trees(points, boxes_from_detections(detect_trunks(points, ground=ground)), ground)
    evaluation = evaluate_dbh(
        np.array([[r.x, r.y] for r in results]).reshape(-1, 2), np.array([r.dbh_m for r in results]), [r.status for r in results],
        truth_xy, truth_dbh, trajectory_xyz=trajectory_xyz, max_distance_m=10.0, min_dbh_m=0.10,
    )
    return evaluation.summary()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", default="mature")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds of driving at 1 m/s")
    parser.add_argument("--scan-stride", type=int, default=2)
    parser.add_argument("--voxels", type=float, nargs="+", default=[0.01, 0.02], help="voxel sizes, metres")
    args = parser.parse_args()

    from sim.api import truth_map
    from slam.localmap import voxel_downsample

    start = time.perf_counter()
    tm = truth_map(args.site, speed=1.0, duration=args.duration, scan_stride=args.scan_stride)
    print(f"truth-pose map of {args.site}, {args.duration:.0f} s at 1 m/s: {len(tm.points)} points in {time.perf_counter() - start:.1f} s")
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in tm.trees])
    truth_dbh = np.array([t.dbh_m for t in tm.trees])
    points = tm.points.astype(np.float32)
    rows = [("raw", points)] + [(f"voxel {100 * v:.0f} cm", voxel_downsample(points, v)) for v in args.voxels]
    print(f"{'map':>12} {'points':>10} {'scored':>6} {'RMSE cm':>8} {'bias cm':>8} {'fail %':>7} {'recall':>7}")
    for name, cloud in rows:
        s = score(cloud, truth_xy, truth_dbh, tm.poses[:, :3, 3])
        print(f"{name:>12} {len(cloud):>10} {s['n_truth']:>6} {s['rmse_cm']:8.2f} {s['bias_cm']:+8.2f} {s['fail_rate_percent']:7.1f} {s['recall']:7.3f}")


if __name__ == "__main__":
    main()
