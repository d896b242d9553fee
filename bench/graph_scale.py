"""Why graph-mode DBH is biased thin: trajectory scale, along-track RPE, time offset, DBH vs viewpoint spacing.

Runs the front end once on a simulated loop (``bench/graph_eval.record``), caches the
recording (``--cache``, a pickle) and reports for the front end's poses and the graph's:

* the ratio of estimated to true path length, and the Sim(3) (Umeyama) scale;
* the signed along-track RPE per metre (estimated minus true forward motion);
* the time offset that best explains the position error (a lagging pose);
* DBH bias on the map built from each trajectory, and from the same trajectory
  rescaled by the Sim(3) scale (if the scale is the cause, the rescaled map is unbiased).

    nice -n 10 .venv/bin/python bench/graph_scale.py --sites mature --cache /tmp/mature.pkl
"""

from __future__ import annotations

import argparse
import json
import os
import pickle

import numpy as np


def path_length(poses: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


def umeyama_scale(est: np.ndarray, ref: np.ndarray) -> float:
    """Sim(3) scale that best maps the estimated positions (N,3) onto the reference (N,3)."""
    e = est - est.mean(0)
    r = ref - ref.mean(0)
    U, S, Vt = np.linalg.svd(r.T @ e / len(e))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return float(np.trace(np.diag(S) @ D) / np.mean(np.sum(e * e, axis=1)))


def along_track(est: np.ndarray, truth: np.ndarray, step: int = 10) -> dict:
    """Signed forward-motion error per step of ``step`` scans, in the truth's heading: (est - true) / true distance."""
    d_true = truth[step:, :3, 3] - truth[:-step, :3, 3]
    d_est_local = np.einsum("nji,nj->ni", est[:-step, :3, :3], est[step:, :3, 3] - est[:-step, :3, 3])
    d_true_local = np.einsum("nji,nj->ni", truth[:-step, :3, :3], d_true)
    moving = np.linalg.norm(d_true, axis=1) > 0.2
    ratio = d_est_local[moving, 0] / d_true_local[moving, 0]
    lateral = (d_est_local[moving, 1] - d_true_local[moving, 1]) / np.linalg.norm(d_true[moving], axis=1)
    return {"forward_ratio_minus_1_median": float(np.median(ratio) - 1), "forward_ratio_minus_1_mean": float(np.mean(ratio) - 1),
            "lateral_per_m_median": float(np.median(lateral))}


def time_offset(stamps: np.ndarray, est: np.ndarray, truth_fn) -> float:
    """Time shift (s) of the truth that best fits the estimated positions after SE(3)-free centring, by a 1D search."""
    best, best_err = 0.0, np.inf
    for dt in np.arange(-0.1, 0.1001, 0.005):
        ref = truth_fn(stamps + dt)[:, :3, 3]
        e = est[:, :3, 3]
        d = (e - e.mean(0)) - (ref - ref.mean(0))
        # rigid alignment between the two point sets
        U, _, Vt = np.linalg.svd((ref - ref.mean(0)).T @ (e - e.mean(0)))
        D = np.eye(3)
        D[2, 2] = np.sign(np.linalg.det(U @ Vt))
        R = U @ D @ Vt
        d = (e - e.mean(0)) @ R.T - (ref - ref.mean(0))
        err = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
        if err < best_err:
            best, best_err = float(dt), err
    return best


def rescaled(poses: np.ndarray, scale: float) -> np.ndarray:
    out = poses.copy()
    origin = poses[0, :3, 3]
    out[:, :3, 3] = origin + scale * (poses[:, :3, 3] - origin)
    return out


def detection_bias(memo: dict, sim) -> dict:
    """Errors (cm) of cached trunk detections placed with the TRUE keyframe poses, against the true stems.

    ``along_ahead`` / ``along_behind``: along the travel direction for stems more than 3 m ahead / behind
    (opposite signs shrink the trajectory); ``radial``: along the line of sight (negative: too close);
    ``radius``: detected minus true radius; ``surface``: radial minus radius error (the near surface).
    """
    from treeslam.geometry import transform_points

    xy = np.array([[t.x_bh, t.y_bh] for t in sim.forest.trees])
    radius = np.array([t.dbh_m / 2 for t in sim.forest.trees])
    rows = []
    for stamp, detections in memo.items():
        T = sim.base_poses(np.array([stamp]))[0]
        heading = T[:2, 0] / np.linalg.norm(T[:2, 0])
        for d in detections:
            world = transform_points(T, np.asarray(d.point_base, float)[None])[0, :2]
            i = int(np.argmin(np.linalg.norm(xy - world, axis=1)))
            if np.linalg.norm(xy[i] - world) > 0.3 or np.linalg.norm(d.point_base[:2]) > 15.0:
                continue
            los = (xy[i] - T[:2, 3]) / np.linalg.norm(xy[i] - T[:2, 3])
            error = world - xy[i]
            rows.append((los @ heading, error @ heading, error @ los, d.radius - radius[i]))
    r = np.array(rows)
    ahead, behind = r[:, 0] > 3.0 / 15.0, r[:, 0] < -3.0 / 15.0
    cm = lambda v: round(100 * float(np.median(v)), 2)
    return {"detections": len(r), "along_ahead_cm": cm(r[ahead, 1]), "along_behind_cm": cm(r[behind, 1]),
            "radial_cm": cm(r[:, 2]), "radius_cm": cm(r[:, 3]), "surface_cm": cm(r[:, 2] - r[:, 3]),
            "radial_radius_corr": round(float(np.corrcoef(r[:, 2], r[:, 3])[0, 1]), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", default="mature")
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=None)
    parser.add_argument("--cache", default="", help="pickle of the front-end recording (written if missing)")
    parser.add_argument("--graph", action="store_true", help="also replay the default graph back end")
    parser.add_argument("--dbh", action="store_true", help="also measure DBH bias per trajectory (slow)")
    parser.add_argument("--variants", default="[]", help='JSON list of [name, graph-config overrides], e.g. '
                        '[["tangential 5 cm", {"landmark": {"sigma_tangential_m": 0.05}}]]')
    parser.add_argument("--skip-icp-dbh", action="store_true", help="no DBH on the front end's trajectory")
    parser.add_argument("--rescaled", action="store_true", help="also DBH on each trajectory rescaled by its Sim(3) scale")
    args = parser.parse_args()
    import graph_eval
    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector

    for site in args.sites.split(","):
        cache = args.cache.replace("SITE", site) if args.cache else ""
        config, sim, pipeline, events, front_seconds, hits = graph_eval.load_or_record(site, args.speed, args.seed,
                                                                                      args.duration, cache)
        frames = [m for k, m in events if k == "frame"]
        detection_clouds = {float(f.stamp): f.detection_cloud_base for f in frames}
        stamps = np.array([f.stamp for f in frames])
        trajectories = {"icp (front end)": np.stack([f.T_world_base for f in frames])}
        detector = graph_eval.CachedDetector(make_dbh_detector(config), cache.replace(".pkl", "-detections.pkl") if cache else "")
        for name, overrides in ([("graph (default)", {})] if args.graph else []) + [tuple(v) for v in json.loads(args.variants)]:
            graph_config = GraphConfig.model_validate(graph_eval.merge(config.slam.graph.model_dump(), overrides))
            backend, _ = graph_eval.replay(events, graph_config, pipeline.extrinsics, detector)
            s, p = backend.trajectory()
            trajectories[name] = p
        detector.save()
        if detector.memo:
            print(json.dumps({"site": site, "detector_bias_true_poses": detection_bias(detector.memo, sim)}), flush=True)
        truth = sim.base_poses(stamps)
        trajectories["truth"] = truth
        for name, poses in trajectories.items():
            scale = umeyama_scale(poses[:, :3, 3], truth[:, :3, 3])
            row = {"site": site, "trajectory": name, "path_ratio_minus_1": path_length(poses) / path_length(truth) - 1,
                   "sim3_scale_minus_1": scale - 1, **along_track(poses, truth),
                   "time_offset_s": time_offset(stamps, poses, sim.base_poses)}
            if args.dbh and not (args.skip_icp_dbh and name.startswith("icp")):
                runs = [("", poses)] + ([("rescaled_", rescaled(poses, scale))] if args.rescaled else [])
                for prefix, p in runs:
                    r = graph_eval.evaluate_variant(name, stamps, p, [], sim, pipeline, config, detection_clouds, cloud_hits=hits)
                    for key in ("ape_rmse_m", "rmse_cm", "bias_cm", "fail_rate_percent", "doubling_median_cm", "doubling_p95_cm"):
                        row[prefix + key] = r.get(key)
            print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)


if __name__ == "__main__":
    main()
