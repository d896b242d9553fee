"""DBH speed figures: the default method on 1000 trees, automatic segmentation of 1 ha, keyframe submaps.

    nice -n 10 .venv/bin/python bench/dbh_bench.py [--repeats 3]

Synthetic plots (``dbh.synthetic``: sloped bumpy terrain, shrubs, a branch per
tree, leaning stems seen over partial arcs, 7 mm noise) so the answer is known.
Prints medians and p99 over the repeats, and the same slices fitted by the
pip peer pyransac3d (``Cylinder.fit``, eps 2 cm, 1000 iterations) for a
per-tree time ratio and an accuracy comparison. Targets (issue 3): 1000 trees
<= 10 s, 1 ha segmentation <= 60 s, keyframe detection well under 100 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dbh.config import DbhConfig  # noqa: E402
from dbh.estimate import estimate_trees, fit_slices, select_slices  # noqa: E402
from dbh.evaluate import match_trees  # noqa: E402
from dbh.ground import build_dtm  # noqa: E402
from dbh.segment import detect_trunks  # noqa: E402
from dbh.synthetic import boxes_for, make_forest  # noqa: E402


def timed(fn, repeats):
    """Median and p99 seconds of ``repeats`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), float(np.percentile(times, 99)), out


def breast_xy(trees):
    return np.array([[t.x + 1.5 * np.tan(np.radians(t.lean_deg)) * np.cos(t.lean_azimuth),
                      t.y + 1.5 * np.tan(np.radians(t.lean_deg)) * np.sin(t.lean_azimuth)] for t in trees])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peer-trees", type=int, default=100, help="Trees fitted by the peer (it is slow).")
    args = parser.parse_args()
    cfg = DbhConfig()

    # ---- 1000 trees, boxes given (the paper's workflow)
    points, trees = make_forest(n_trees=1000, size_m=100.0, seed=1, n_shrubs=200, ground_density=30)
    boxes = boxes_for(trees)
    print(f"1000-tree plot: {len(points)} points, {len(trees)} trees")
    dtm_med, dtm_p99, ground = timed(lambda: build_dtm(points, cfg.ground), args.repeats)
    sel_med, sel_p99, slices = timed(lambda: select_slices(points, boxes, ground, cfg), args.repeats)
    fit_med, fit_p99, results = timed(lambda: fit_slices(slices, cfg), args.repeats)
    dbh = np.array([r.dbh_m for r in results])
    truth = np.array([t.dbh_m for t in trees])
    ok = np.array([r.status == "ok" for r in results])
    err = dbh - truth
    print(f"  DTM            median {dtm_med:6.2f} s  p99 {dtm_p99:6.2f} s")
    print(f"  slice select   median {sel_med:6.2f} s  p99 {sel_p99:6.2f} s")
    print(f"  fit + vote     median {fit_med:6.2f} s  p99 {fit_p99:6.2f} s  ({1000 * fit_med / len(trees):.2f} ms/tree)")
    print(f"  total          median {dtm_med + sel_med + fit_med:6.2f} s  (target <= 10 s)")
    print(f"  accuracy: {ok.sum()} ok of {len(trees)}, RMSE {100 * np.sqrt(np.nanmean(err[ok] ** 2)):.2f} cm, "
          f"bias {100 * np.nanmean(err[ok]):+.2f} cm, |error| <= 1 sigma {100 * np.mean(np.abs(err[ok]) <= dbh_sigma(results)[ok]):.1f} %")

    # ---- the peer on the same slices
    try:
        import pyransac3d
    except ImportError:
        print("  peer: pyransac3d not installed (pip install pyransac3d)")
    else:
        n_peer = min(args.peer_trees, len(trees))
        peer_d, peer_t = [], []
        for t in range(n_peer):
            p = slices.points[slices.tree_index == t]
            np.random.seed(t)
            start = time.perf_counter()
            fit = pyransac3d.Cylinder().fit(p, thresh=cfg.ransac_eps_m, maxIteration=1000)
            peer_t.append(time.perf_counter() - start)
            radius = fit.radius if hasattr(fit, "radius") else fit[2]
            peer_d.append(2 * float(radius) if radius is not None and np.size(radius) else np.nan)
        peer_d = np.array(peer_d)
        perr = peer_d - truth[:n_peer]
        good = np.isfinite(perr) & (np.abs(perr) <= 0.2)
        ours_ms = 1000 * fit_med / len(trees)
        print(f"  peer pyransac3d Cylinder on {n_peer} slices: median {1000 * np.median(peer_t):.1f} ms/tree, "
              f"p99 {1000 * np.percentile(peer_t, 99):.1f} ms; ours {ours_ms:.2f} ms/tree -> {np.median(peer_t) * 1000 / ours_ms:.0f}x faster")
        print(f"  peer accuracy: RMSE {100 * np.sqrt(np.mean(perr[good] ** 2)):.2f} cm, fail (|err| > 20 cm) "
              f"{100 * np.mean(~good):.1f} %; ours on the same trees RMSE {100 * np.sqrt(np.nanmean(err[:n_peer][ok[:n_peer]] ** 2)):.2f} cm")

    # ---- automatic segmentation of a 1 ha map
    points, trees = make_forest(n_trees=700, size_m=100.0, seed=2, n_shrubs=400, ground_density=40, max_lean_deg=15)
    print(f"1 ha plot: {len(points)} points, {len(trees)} trees (leans up to 15 deg, 400 shrubs)")

    def segment_and_estimate():
        ground = build_dtm(points, cfg.ground)
        from dbh.segment import boxes_from_detections

        detections = detect_trunks(points, ground, cfg)
        return detections, estimate_trees(points, boxes_from_detections(detections), ground, cfg)

    seg_med, seg_p99, (detections, found) = timed(segment_and_estimate, args.repeats)
    t_idx, d_idx = match_trees(np.array([d.center[:2] for d in detections]), breast_xy(trees), 0.5)
    print(f"  DTM + detect + DBH  median {seg_med:6.2f} s  p99 {seg_p99:6.2f} s  (target <= 60 s)")
    print(f"  detection: {len(detections)} found, precision {len(t_idx) / max(len(detections), 1):.3f}, recall {len(t_idx) / len(trees):.3f}")

    # ---- keyframe submaps: 25 m radius discs of the 1 ha map
    ground = build_dtm(points, cfg.ground)
    rng = np.random.default_rng(3)
    times, sizes = [], []
    for _ in range(max(10, 5 * args.repeats)):
        c = rng.uniform(25, 75, 2)
        sub = points[np.hypot(points[:, 0] - c[0], points[:, 1] - c[1]) < 25.0]
        sizes.append(len(sub))
        start = time.perf_counter()
        detect_trunks(sub, ground, cfg)
        times.append(time.perf_counter() - start)
    times_dtm = []
    for _ in range(5):
        c = rng.uniform(25, 75, 2)
        sub = points[np.hypot(points[:, 0] - c[0], points[:, 1] - c[1]) < 25.0]
        start = time.perf_counter()
        detect_trunks(sub, None, cfg)
        times_dtm.append(time.perf_counter() - start)
    print(f"keyframe submaps (25 m radius, median {int(np.median(sizes))} points):")
    print(f"  detect_trunks with a given ground: median {1000 * np.median(times):.0f} ms  p99 {1000 * np.percentile(times, 99):.0f} ms")
    print(f"  detect_trunks building its own DTM: median {1000 * np.median(times_dtm):.0f} ms  p99 {1000 * np.percentile(times_dtm, 99):.0f} ms")


def dbh_sigma(results):
    return np.array([r.dbh_sigma_m for r in results])


if __name__ == "__main__":
    main()
