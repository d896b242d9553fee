"""Which part of the graph's pose error costs DBH: the true poses plus its smooth part, its jitter, or one of them.

Replays a ``bench/graph_eval.py`` recording (``--cache``) through the default back end, aligns its trajectory to the
truth (evo, SE(3)), splits the per-frame error (translation, m; rotation vector, rad, world frame) into a smooth part
(a Gaussian over ``--sigma-frames`` frames) and the rest, and scores the map DBH (``slam.trees.trees_on_map``, hit
weights, as ``graph_eval`` does) with the true poses, the graph's, and the true poses carrying each part.

    .venv/bin/python bench/graph_error_parts.py --site young --cache /tmp/s9/w20/SITE.pkl --slam '{"odom_slip_window": 20}' \
        [--graph '{"landmark": {"radius_consensus": 0}}']
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

import graph_eval


def with_error(truth: np.ndarray, translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The true poses (N,4,4) moved by a world-frame error: translation (N,3) m, rotation vectors (N,3) rad."""
    out = truth.copy()
    out[:, :3, :3] = np.einsum("nij,njk->nik", Rotation.from_rotvec(rotation).as_matrix(), truth[:, :3, :3])
    out[:, :3, 3] = truth[:, :3, 3] + translation
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--site", default="young")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--trajectory", choices=("loop", "exhaustive"), default="loop")
    parser.add_argument("--cache", required=True, help="graph_eval's recording (SITE is replaced)")
    parser.add_argument("--slam", default="", help="the front-end overrides the recording was made with (JSON)")
    parser.add_argument("--graph", default="", help="JSON of slam.graph overrides for the replay")
    parser.add_argument("--sigma-frames", type=float, nargs="+", default=[5.0, 20.0])
    args = parser.parse_args()
    from slam.evaluation import trajectory_errors
    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector
    from slam.trees import map_trees

    cache = args.cache.replace("SITE", args.site)
    config, sim, pipeline, events, _, hits = graph_eval.load_or_record(
        args.site, 1.0, args.seed, None, cache, trajectory=args.trajectory,
        slam_overrides=json.loads(args.slam) if args.slam else None)
    detector = graph_eval.CachedDetector(make_dbh_detector(config), cache.replace(".pkl", "-detections.pkl"))
    graph_config = GraphConfig.model_validate(graph_eval.merge(config.slam.graph.model_dump(), json.loads(args.graph) if args.graph else {}))
    backend, _ = graph_eval.replay(events, graph_config, pipeline.extrinsics, detector)
    stamps, poses = backend.trajectory()
    truth = sim.base_poses(stamps)
    ape = trajectory_errors(stamps, poses, stamps, truth)
    aligned = np.einsum("ij,njk->nik", ape["alignment"], poses)
    d_t = aligned[:, :3, 3] - truth[:, :3, 3]
    d_r = Rotation.from_matrix(np.einsum("nij,nkj->nik", aligned[:, :3, :3], truth[:, :3, :3])).as_rotvec()

    def score(placed: np.ndarray, label: str) -> None:
        points, _, weights = graph_eval.placed_clouds(pipeline._clouds, dict(zip(stamps.tolist(), placed)),
                                                      pipeline.extrinsics.T_base_lidar, hits)
        ground, boxes = map_trees(points, config)
        summary = graph_eval.scored_map(points, config, sim, truth, ground=ground, boxes=boxes, weights=weights).summary()
        print(f"| {label} | {summary['rmse_cm']:.3f} | {summary['bias_cm']:+.3f} | {summary['n_matched']} |", flush=True)

    print(f"{args.site}: APE {100 * ape['ape_rmse']:.2f} cm; error rms per axis: translation "
          f"{np.round(1000 * np.sqrt((d_t ** 2).mean(0)), 2).tolist()} mm, rotation {np.round(1000 * np.sqrt((d_r ** 2).mean(0)), 3).tolist()} mrad")
    print("| poses | DBH RMSE (cm) | bias (cm) | trees matched |\n|---|---|---|---|")
    score(truth, "true")
    score(aligned, "graph")
    for sigma in args.sigma_frames:
        smooth_t = gaussian_filter1d(d_t, sigma, axis=0, mode="nearest")
        smooth_r = gaussian_filter1d(d_r, sigma, axis=0, mode="nearest")
        score(with_error(truth, smooth_t, smooth_r), f"true + smooth part (sigma {sigma:g} frames)")
        score(with_error(truth, d_t - smooth_t, d_r - smooth_r), f"true + jitter (sigma {sigma:g} frames)")
    score(with_error(truth, d_t, np.zeros_like(d_r)), "true + translation error")
    score(with_error(truth, np.zeros_like(d_t), d_r), "true + rotation error")
    detector.save()


if __name__ == "__main__":
    main()
