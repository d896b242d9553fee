"""How well the simulated scans agree with the tape DBH they are scored against.

A perfectly localised truth map (``sim.truth_map``), the stem points labelled by
the simulator 1.2-1.4 m above the ground, one Hyper circle fit per tree: the
residual to the tape DBH is the floor any DBH estimator can reach on these
sites (range noise, bark relief, ovality), not the estimator's accuracy.

    nice -n 10 .venv/bin/python bench/sim_truth_dbh.py --site mature --stride 4
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from circle_fit import hyperLSQ

    from sim import truth_map

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", default="mature")
    parser.add_argument("--trajectory", default="loop")
    parser.add_argument("--stride", type=int, default=4, help="use every n-th scan")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: one lap)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    t = time.perf_counter()
    tm = truth_map(args.site, args.trajectory, seed=args.seed, duration=args.duration, scan_stride=args.stride)
    wall = time.perf_counter() - t
    arr = tm.trees_array()
    errors = [2 * hyperLSQ(pts[:, :2].astype(float))[2] - arr["dbh_m"][tree]
              for tree, pts in tm.breast_height_slices(0.1, min_points=200).items() if arr["dbh_m"][tree] >= 0.10]
    e = 100 * np.asarray(errors)
    # clutter: what else the lidar returns within 30 cm of a stem surface, 1.0-1.6 m above its ground
    from scipy.spatial import cKDTree

    from sim.forest import CLASS_NAMES, STEM

    dist, near = cKDTree(np.column_stack([arr["x_bh"], arr["y_bh"]])).query(tm.points[:, :2])
    close = (dist < arr["dbh_m"][near] / 2 + 0.3) & (np.abs(tm.points[:, 2] - arr["z_ground"][near] - 1.3) < 0.3)
    counts = np.bincount(tm.classes[close], minlength=len(CLASS_NAMES))
    print(f"truth map {args.site} {args.trajectory} seed {args.seed}: {len(tm.stamps)} scans (stride {args.stride}), "
          f"{len(tm.points) / 1e6:.1f} M points in {wall:.1f} s")
    print(f"trees >= 10 cm with >= 200 stem points at 1.3 +- 0.1 m: {len(e)} of {int(np.sum(arr['dbh_m'] >= 0.10))}")
    print(f"Hyper circle fit vs tape DBH: RMSE {np.sqrt(np.mean(e**2)):.2f} cm, bias {np.mean(e):+.2f} cm, "
          f"median {np.median(e):+.2f} cm, max |error| {np.max(np.abs(e)):.2f} cm")
    others = ", ".join(f"{CLASS_NAMES[c]} {100 * counts[c] / counts.sum():.1f} %" for c in range(len(CLASS_NAMES)) if c != STEM and counts[c])
    print(f"returns within 30 cm of a stem at 1.0-1.6 m: stem {100 * counts[STEM] / counts.sum():.1f} %, {others or 'nothing else'}")


if __name__ == "__main__":
    main()
