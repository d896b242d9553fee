"""The graph's poses refined on the map's stems (``slam.stem_alignment``): map DBH and APE before and after.

Replays a ``bench/graph_eval.py`` recording (``--cache``) through the back end (``--graph`` overrides), refines its
poses with ``align_on_stems`` (each ``--align`` JSON, keyword arguments), and scores the map DBH of each against the
truth-pose map's on the trees both score (``graph_dbh_excess``'s rule): RMSE, ratio, APE; with ``--doubling`` each
map's stem doubling (``graph_eval.given_radius_doubling``, and the fit-free ``shift_doubling`` the poses alone make),
with ``--icp`` the front end's map as well, and each map's doubling against the front end's tree by tree (the median
difference with a bootstrap 95 % interval: ``paired_difference``).

    .venv/bin/python bench/stem_alignment_eval.py --site young --cache /tmp/s9/w20/SITE.pkl \
        --slam '{"odom_slip_window": 20}' --dbh '{"tape_correction": true}' --align '{}' '{"knot_s": 0.5}' --json A.json
    .venv/bin/python bench/stem_alignment_eval.py --pool A.json B.json ...   # per file and pooled, every variant
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import graph_eval
from graph_dbh_excess import common_trees


def common_errors(errors: dict, truth: dict) -> tuple[np.ndarray, np.ndarray]:
    """The errors (cm) of one map and of the truth-pose map on the trees both score (``common_trees``)."""
    common = common_trees(errors, truth)
    return np.array([errors[k] for k in common]), np.array([truth[k] for k in common])


def paired_difference(values: dict, reference: dict, seed: int = 0, draws: int = 2000) -> dict | None:
    """The median of ``values[t] - reference[t]`` over the trees both hold (cm), with a bootstrap 95 % interval over
    the trees: whether one map's doubling is above another's by more than the measure's scatter. None without trees."""
    common = sorted(set(values) & set(reference))
    if not common:
        return None
    diff = np.array([values[t] - reference[t] for t in common], float)
    rng = np.random.default_rng(seed)
    medians = np.median(diff[rng.integers(0, len(diff), (draws, len(diff)))], axis=1)
    low, high = np.percentile(medians, [2.5, 97.5])
    return {"n": len(common), "median_cm": round(float(np.median(diff)), 3), "ci95_cm": [round(float(low), 3), round(float(high), 3)]}


def pool(paths: list[str]) -> None:
    """Per file and pooled over the files: each variant's RMSE and ratio to the truth-pose map on common trees."""
    pooled: dict[str, list] = {}
    print("| file | variant | trees | RMSE / truth-pose map (cm) | ratio | APE (cm) | bias (cm) | doubling median / p95 (cm) |")
    print("|---|---|---|---|---|---|---|---|")
    for path in paths:
        data = json.load(open(path))
        truth = data["rows"][0]["errors"]
        for row in data["rows"]:
            e, t = common_errors(row["errors"], truth)
            pooled.setdefault(row["variant"], []).append((e, t))
            print(f"| {path} | {row['variant']} | {len(e)} | {np.sqrt(np.mean(e**2)):.3f} / {np.sqrt(np.mean(t**2)):.3f} | "
                  f"{np.sqrt(np.mean(e**2) / np.mean(t**2)):.3f} | {row['ape_rmse_cm']} | {row['bias_cm']} | "
                  f"{row.get('doubling_given_radius_median_cm', '')} / {row.get('doubling_given_radius_p95_cm', '')} |")
    for variant, parts in pooled.items():
        e, t = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
        print(f"| pooled ({len(parts)} files) | {variant} | {len(e)} | {np.sqrt(np.mean(e**2)):.3f} / {np.sqrt(np.mean(t**2)):.3f} | "
              f"{np.sqrt(np.mean(e**2) / np.mean(t**2)):.3f} | | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pool", nargs="+", default=None, help="only summarise these --json files, per file and pooled")
    parser.add_argument("--site", default="young")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--trajectory", choices=("loop", "exhaustive"), default="loop")
    parser.add_argument("--duration", type=float, default=None)
    parser.add_argument("--cache", default="")
    parser.add_argument("--slam", default="")
    parser.add_argument("--dbh", default="")
    parser.add_argument("--graph", default="", help="JSON of slam.graph overrides for the replay")
    parser.add_argument("--align", nargs="*", default=["{}"], help="JSON keyword arguments of align_on_stems, one per variant")
    parser.add_argument("--from-truth", action="store_true", help="also refine the true poses (the method's own bias)")
    parser.add_argument("--doubling", action="store_true", help="also the stem doubling of each map (first pass against "
                        "last, each pass's axes fitted alone with the map DBH's radius: doubling_given_radius_*; the poses' "
                        "own, fit-free: doubling_shift_*; with --icp each against ICP alone's: doubling_minus_icp_cm)")
    parser.add_argument("--same-boxes", action="store_true", help="score each aligned map in the ground and trunk boxes of "
                        "the map it was aligned from, not its own (measured 25 Dec: young pooled ratio 0.97 -> 1.04)")
    parser.add_argument("--icp", action="store_true", help="also score the map of the front end's poses (icp, the paper)")
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    if args.pool:
        pool(args.pool)
        return
    if not args.cache:
        parser.error("--cache is required (or --pool)")
    from slam.graph.config import GraphConfig
    from slam.graph.detect import make_dbh_detector
    from slam.stem_alignment import align_on_stems, stems_from_estimates
    from slam.trees import trees_on_map

    cache = args.cache.replace("SITE", args.site)
    config, sim, pipeline, events, _, hits = graph_eval.load_or_record(
        args.site, 1.0, args.seed, args.duration, cache, trajectory=args.trajectory,
        slam_overrides=json.loads(args.slam) if args.slam else None)
    recorded, config = config, graph_eval.with_dbh_overrides(config, args.dbh)
    graph_config = GraphConfig.model_validate(graph_eval.merge(config.slam.graph.model_dump(), json.loads(args.graph) if args.graph else {}))
    detector = graph_eval.CachedDetector(make_dbh_detector(recorded), cache.replace(".pkl", "-detections.pkl"))
    backend, seconds = graph_eval.replay(events, graph_config, pipeline.extrinsics, detector)
    detector.save()
    stamps, poses = backend.trajectory()
    truth_poses = sim.base_poses(stamps)
    lidar_in_base = pipeline.extrinsics.T_base_lidar[:3, 3]

    def refined(pose_array, kwargs):
        """``align_on_stems`` from these poses, on the stems of their map's first DBH, as Pipeline.finish runs it."""
        by_stamp = {float(s): p for s, p in zip(stamps, pose_array)}
        points, _, weights = graph_eval.placed_clouds(pipeline._clouds, by_stamp, pipeline.extrinsics.T_base_lidar, hits)
        _, estimates = trees_on_map(points, config, weights=weights)
        started = time.perf_counter()
        result = align_on_stems(pipeline._clouds, by_stamp, stems_from_estimates(estimates, config.dbh.breast_height_m),
                                hits, lidar_in_base, **kwargs)
        stats = {"align_s": round(time.perf_counter() - started, 1), **result.stats}
        return np.stack([result.poses_by_stamp[float(s)] for s in stamps]), stats

    frames = [m for k, m in events if k == "frame"]
    detection_clouds = {float(f.stamp): f.detection_cloud_base for f in frames}
    truth_xy = np.array([[t.x_bh, t.y_bh] for t in sim.forest.trees])

    maps = {}

    def score(name, pose_array, extra=None, boxes_of=None):
        """One map's row; ``boxes_of``: the name of the map whose ground and trunk boxes it keeps (``--same-boxes``),
        else its own (as ``Pipeline.finish`` detects the trunks again on the map of the stem-aligned poses)."""
        truth, ape, aligned, points, _, weights, ground, boxes = graph_eval.map_in_truth_frame(
            stamps, pose_array, sim, pipeline, config, hits, maps.get(boxes_of) if args.same_boxes else None)
        if args.same_boxes:
            maps[name] = ground, boxes
        evaluation, radii = graph_eval.scored_map_and_radii(points, config, sim, truth, (), ground, boxes, None, weights)
        errors = {int(t): 100 * float(e) for t, e in zip(evaluation.pairs["truth_index"], evaluation.pairs["error_m"])}
        summary = evaluation.summary()
        doubling = {}
        if args.doubling:  # the stem doubling, each pass alone with the map DBH's radius
            T_base_lidar = pipeline.extrinsics.T_base_lidar
            values, trees = graph_eval.given_radius_doubling_of(detection_clouds, stamps, aligned, ground, boxes, truth_xy,
                                                                config, T_base_lidar, radii)
            # the doubling the poses alone make: the same points' shift from their true places, first pass - last
            placed, true_placed = graph_eval.paired_pass_clouds(detection_clouds, stamps, aligned, truth, config.slam.map_voxel,
                                                                T_base_lidar)
            shift, shift_trees = graph_eval.shift_doubling(placed, true_placed, ground, boxes, truth_xy, config)
            doubling = {**graph_eval.doubling_summary("doubling_given_radius", values),
                        **graph_eval.doubling_summary("doubling_shift", shift),
                        "doubling_per_tree_cm": {key: {int(t): round(100 * float(d), 3) for t, d in zip(which, found)}
                                                 for key, which, found in (("given_radius", trees, values),
                                                                           ("shift", shift_trees, shift))}}
        return {"variant": name, "ape_rmse_cm": round(100 * ape["ape_rmse"], 3), **{k: summary[k] for k in ("rmse_cm", "bias_cm", "fail_rate_percent", "recall")},
                **doubling, **(extra or {}), "errors": errors}

    print(f"# {args.site} seed {args.seed}: {len(stamps)} poses, back end {seconds:.0f} s", flush=True)
    rows = [score("truth poses", truth_poses), score("graph", poses)]
    icp = None  # the front end's row, the one the doublings are compared with tree by tree
    if args.icp:  # the front end's poses as they are, the paper's mapper
        front = {float(f.stamp): f.T_world_base for f in frames}
        icp = score("icp (paper)", np.stack([front[float(s)] for s in stamps]))
        rows.append(icp)
    for spec in args.align:
        kwargs = json.loads(spec)
        rows.append(score(f"aligned {spec}", *refined(poses, kwargs), boxes_of="graph"))
        if args.from_truth:
            rows.append(score(f"truth aligned {spec}", *refined(truth_poses, kwargs), boxes_of="truth poses"))
    truth = rows[0]["errors"]
    for row in rows:
        if args.doubling and icp is not None and row is not icp:  # JSON keys are strings once reloaded; here both are ints
            row["doubling_minus_icp_cm"] = {key: paired_difference(row["doubling_per_tree_cm"][key], icp["doubling_per_tree_cm"][key])
                                            for key in ("given_radius", "shift")}
        e, t = common_errors(row["errors"], truth)
        row["common_trees"] = len(e)
        row["common_rmse_cm"] = round(float(np.sqrt(np.mean(e**2))), 4)
        row["common_truth_rmse_cm"] = round(float(np.sqrt(np.mean(t**2))), 4)
        row["ratio"] = round(row["common_rmse_cm"] / row["common_truth_rmse_cm"], 3)
        print(json.dumps({k: v for k, v in row.items() if k not in ("errors", "doubling_per_tree_cm")}), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"site": args.site, "seed": args.seed, "rows": rows}, fh, indent=1)


if __name__ == "__main__":
    main()
