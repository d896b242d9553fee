"""APE of the back end alone, replayed over one front-end recording for a list of graph-config variants.

A quick sweep: no map and no DBH, only the trajectory. Per variant it prints the APE RMSE (evo, SE(3) alignment), the
aligned error's rms per world axis and the height error at the run's end (cm), which tells a tilt that integrates
into height apart from drift in the plane. The first line is the front end alone (ICP, the paper's baseline).

    nice -n 5 .venv/bin/python bench/graph_ape_sweep.py --site maple --cache /tmp/rec/maple-s1.pkl \\
        --graph '{"isam2": {"final_batch": true}}' \\
        --variants '[["default", {}], ["tilt 2 mrad", {"icp_min_sigma_tilt_rad": 0.002}]]'

``--graph`` applies to every variant, on top of the recording's own graph config (a recording keeps the config it
was made with: pass the defaults you mean to test). The recording is ``bench/graph_eval.py``'s ``--cache`` pickle; it
is made when missing (``--trajectory``, ``--duration`` and ``--slam`` as there). Detections are memoised beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import graph_eval  # noqa: E402


def axis_errors_cm(stamps: np.ndarray, poses: np.ndarray, truth: np.ndarray) -> dict:
    """APE RMSE and the SE(3)-aligned position error's rms per world axis and at the last pose, centimetres."""
    from slam.evaluation import trajectory_errors

    ape = trajectory_errors(stamps, poses, stamps, truth)
    aligned = np.einsum("ij,njk->nik", ape["alignment"], poses)
    error = aligned[:, :3, 3] - truth[:, :3, 3]
    rms = np.sqrt(np.mean(error**2, axis=0))
    return {"ape_cm": 100 * ape["ape_rmse"], "x_cm": 100 * rms[0], "y_cm": 100 * rms[1], "z_cm": 100 * rms[2],
            "z_end_cm": 100 * error[-1, 2]}


def rounded(row: dict) -> dict:
    """A row with its floats to 3 decimals, for printing."""
    return {key: round(value, 3) if isinstance(value, float) else value for key, value in row.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--site", default="young")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cache", required=True, help="the front-end recording (pickle; made when missing)")
    parser.add_argument("--trajectory", choices=("loop", "exhaustive"), default="loop")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: the whole path)")
    parser.add_argument("--slam", default='{"odom_slip_window": 20}', help="JSON of front-end overrides of the recording")
    parser.add_argument("--graph", default="{}", help="JSON of graph-config overrides for every variant")
    parser.add_argument("--variants", default='[["default", {}]]', help="JSON list of [name, graph-config overrides]")
    parser.add_argument("--json", default="", help="write the rows to this JSON file")
    args = parser.parse_args()

    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector

    config, sim, pipeline, events, _, _ = graph_eval.load_or_record(
        args.site, 1.0, args.seed, args.duration, args.cache, trajectory=args.trajectory,
        slam_overrides=json.loads(args.slam) if args.slam else None)
    detector = graph_eval.CachedDetector(make_dbh_detector(config), args.cache.replace(".pkl", "-detections.pkl"))
    frames = [msg for kind, msg in events if kind == "frame"]
    stamps = np.array([f.stamp for f in frames])
    rows = [{"variant": "icp (paper)", **axis_errors_cm(stamps, np.stack([f.T_world_base for f in frames]),
                                                        sim.base_poses(stamps))}]
    print(json.dumps(rounded(rows[0])), flush=True)
    base = graph_eval.merge(config.slam.graph.model_dump(), json.loads(args.graph))
    for name, overrides in json.loads(args.variants):
        graph_config = GraphConfig.model_validate(graph_eval.merge(base, overrides))
        backend, seconds = graph_eval.replay(events, graph_config, pipeline.extrinsics, detector)
        detector.save()
        times, poses = backend.trajectory()
        rows.append({"variant": name, **axis_errors_cm(times, poses, sim.base_poses(times)),
                     "keyframes": backend.stats().get("keyframes"), "back_end_s": seconds})
        print(json.dumps(rounded(rows[-1])), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"site": args.site, "seed": args.seed, "trajectory": args.trajectory, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
