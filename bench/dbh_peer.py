"""Real TLS stems side by side: our methods and the pip peer pyransac3d on the same slices.

    nice -n 10 .venv/bin/python bench/dbh_peer.py

For each stem of ``shared/data/real-stems`` (height-normalised pine and
spruce; the lidR slice with a branch) the same points go to: our default
method (A_N + Hyper + C_NLS + V_median, h 60 cm, n_cyls 5, eps 2 cm), our
A_LLS + C_NLSN, a naive Hyper fit on the README's 10 cm slice, and
pyransac3d's ``Cylinder.fit`` (RANSAC, thresh = eps, 1000 iterations; median
of 5 seeds). No tape DBH exists: the pine's reference is about 25.3 cm
(independent fits, see the folder's README).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dbh.config import DbhConfig  # noqa: E402
from dbh.estimate import TreeBox, estimate_trees  # noqa: E402
from dbh.fit import fit_circle_hyper  # noqa: E402
from dbh.ground import GroundModel  # noqa: E402
from dbh.io import read_map  # noqa: E402

STEMS = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-stems"


def cm(value: float) -> str:
    return "   -   " if not np.isfinite(value) else f"{100 * value:7.2f}"


def main() -> None:
    try:
        import pyransac3d
    except ImportError:
        pyransac3d = None
    cases = [("TreeLS_pine.laz", 1.3, 0.6), ("TreeLS_spruce.laz", 1.3, 0.6), ("lidR_dbh.laz", None, 0.1)]
    print(f"{'stem':20s} {'ours default':>13s} {'ours A_LLS+C_NLSN':>18s} {'naive Hyper':>12s} {'pyransac3d':>11s}   (cm; ms)")
    for name, breast, h in cases:
        points = read_map(STEMS / name).points
        if breast is None:  # the lidR file is one slice: its middle is "breast height"
            ground_z = float(points[:, 2].mean()) - 1.3
        else:
            ground_z = 0.0
        ground = GroundModel.flat_ground(ground_z)
        box = [TreeBox(1, *(points.min(axis=0) - 0.01), *(points.max(axis=0) + 0.01))]
        bh = ground_z + 1.3
        slice_points = points[np.abs(points[:, 2] - bh) <= h / 2]
        row = []
        for cfg in (DbhConfig(slice_thickness_m=h, n_cyls=5 if h >= 0.3 else 1),
                    DbhConfig(slice_thickness_m=h, n_cyls=5 if h >= 0.3 else 1, axis="A_LLS", cylinder="C_NLSN")):
            start = time.perf_counter()
            r = estimate_trees(points, box, ground, cfg)[0]
            row.append((r.dbh_m if r.status == "ok" else np.nan, 1000 * (time.perf_counter() - start), r.status))
        thin = points[np.abs(points[:, 2] - bh) <= 0.05]
        start = time.perf_counter()
        naive = 2 * fit_circle_hyper(thin[:, :2])[2]
        row.append((naive, 1000 * (time.perf_counter() - start), "ok"))
        if pyransac3d is not None:
            diameters, times = [], []
            for seed in range(5):
                np.random.seed(seed)
                start = time.perf_counter()
                fit = pyransac3d.Cylinder().fit(slice_points, thresh=0.02, maxIteration=1000)
                times.append(1000 * (time.perf_counter() - start))
                diameters.append(2 * float(fit.radius))
            row.append((float(np.median(diameters)), float(np.median(times)), f"seeds {min(diameters) * 100:.0f}-{max(diameters) * 100:.0f} cm"))
        print(f"{name:20s} " + " ".join(f"{cm(d)} ({t:5.0f})" for d, t, _ in row))
        print(f"{'':20s} " + "   ".join(s for _, _, s in row))


if __name__ == "__main__":
    main()
