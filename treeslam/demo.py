"""The embedded default job: simulate a small forest, replay it through the service, score the trees.

``run_demo`` is what ``treeslam demo`` (and so the README's first command)
runs. It chains the real parts with no shortcut: the simulator writes a ROS
bag and its ground truth, the bag is replayed through the Zenoh service's own
queues, worker and pipeline (``service.replay.replay_bag``, in process), and
the resulting trees are matched to the truth the way ``treeslam evaluate-dbh``
does it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from treeslam.config import TreeslamConfig
from treeslam.geometry import align_rigid, interpolate_poses, transform_points
from treeslam.progress import ProgressCallback


SCORED_MIN_DBH_M = 0.10
"""Trees thinner than this are not scored, as in the paper (no commercial value)."""
SCORED_MAX_DISTANCE_M = 10.0
"""Trees the vehicle never came closer to than this are not scored, as in the paper's table."""


@dataclass(frozen=True)
class DemoTreeRow:
    """One line of the demo's tree table (metres; NaN where a side is missing)."""

    tree_id: int
    x: float
    y: float
    dbh_m: float
    dbh_sigma_m: float
    true_dbh_m: float
    nearest_pass_m: float
    scored: bool
    status: str

    @property
    def error_m(self) -> float:
        return self.dbh_m - self.true_dbh_m


@dataclass(frozen=True)
class DemoResult:
    """What the demo produced: where, the tree table, the DBH scores and the trajectory error."""

    out: Path
    sim_dir: Path
    map_dir: Path
    rows: list[DemoTreeRow]
    dbh_summary: dict
    trajectory: dict
    stats: dict
    n_true_trees: int


def run_demo(
    out: Path,
    config: TreeslamConfig,
    force: bool = False,
    on_sim_progress: ProgressCallback | None = None,
    on_map_progress: ProgressCallback | None = None,
) -> DemoResult:
    """Simulate ``config.sim`` into ``out/sim``, replay it into ``out/map``, and compare with the truth."""
    from dbh.evaluate import evaluate_dbh, match_trees, min_observation_distance
    from dbh.io import read_trees_csv, read_truth_csv
    from service.replay import replay_bag
    from sim.run import write_run
    from treeslam.outputs import prepare_output_dir
    from treeslam.tum import read_tum

    out = prepare_output_dir(out, force=force)
    summary = write_run(out / "sim", config, fmt="ros1", force=force, on_progress=on_sim_progress)
    map_dir = out / "map"
    replay = replay_bag(summary.bag, config, out_dir=map_dir, force=force, on_progress=on_map_progress)

    estimates = read_trees_csv(map_dir / "trees.csv")
    truth = read_truth_csv(summary.out / "truth" / "trees.csv")
    truth_stamps, truth_poses = read_tum(summary.out / "truth" / "trajectory.tum")
    stamps, poses = read_tum(map_dir / "trajectory.tum")
    T_truth_map, trajectory = _align_to_truth(stamps, poses, truth_stamps, truth_poses)
    tree_xy = transform_points(T_truth_map, np.column_stack([estimates["x"], estimates["y"], np.zeros(len(estimates))]))[:, :2]
    truth_xy = np.column_stack([truth["x_bh"], truth["y_bh"]]) if "x_bh" in truth else np.column_stack([truth["x"], truth["y"]])
    sigma = estimates["dbh_sigma_m"] if "dbh_sigma_m" in estimates else None
    evaluation = evaluate_dbh(
        tree_xy,
        estimates["dbh_m"],
        estimates["status"],
        truth_xy,
        truth["dbh_m"],
        estimate_sigma=sigma,
        trajectory_xyz=truth_poses[:, :3, 3],
        max_distance_m=SCORED_MAX_DISTANCE_M,
        min_dbh_m=SCORED_MIN_DBH_M,
    )
    # the table shows the truth for every matched tree, scored or not
    truth_index, estimate_index = match_trees(tree_xy, truth_xy)
    true_dbh = np.full(len(estimates), np.nan)
    true_dbh[estimate_index] = truth["dbh_m"][truth_index]
    nearest_pass = np.full(len(estimates), np.nan)
    nearest_pass[estimate_index] = min_observation_distance(truth_xy[truth_index], truth_poses[:, :3, 3])
    scored = np.zeros(len(estimates), bool)
    scored[evaluation.pairs["estimate_index"]] = True
    rows = [
        DemoTreeRow(
            tree_id=int(estimates["tree_id"][i]),
            x=float(estimates["x"][i]),
            y=float(estimates["y"][i]),
            dbh_m=float(estimates["dbh_m"][i]),
            dbh_sigma_m=float(sigma[i]) if sigma is not None else float("nan"),
            true_dbh_m=float(true_dbh[i]),
            nearest_pass_m=float(nearest_pass[i]),
            scored=bool(scored[i]),
            status=str(estimates["status"][i]),
        )
        for i in range(len(estimates))
    ]
    return DemoResult(
        out=out,
        sim_dir=summary.out,
        map_dir=map_dir,
        rows=rows,
        dbh_summary=evaluation.summary(),
        trajectory=trajectory,
        stats=dict(replay.map_result.stats),
        n_true_trees=len(truth),
    )


def _align_to_truth(stamps, poses, truth_stamps, truth_poses) -> tuple[np.ndarray, dict]:
    """The map-to-truth transform and the translation APE (m) after it.

    The map frame is the odometry frame, which starts at the origin wherever the
    vehicle is, so positions are compared after the rigid alignment of the two
    trajectories (the APE convention of evo).
    """
    inside = (stamps >= truth_stamps[0]) & (stamps <= truth_stamps[-1])
    if inside.sum() < 3:
        return np.eye(4), {"ape_rmse_m": float("nan"), "ape_max_m": float("nan"), "n_poses": int(inside.sum())}
    truth_xyz = interpolate_poses(truth_stamps, truth_poses, stamps[inside])[:, :3, 3]
    T_truth_map = align_rigid(poses[inside, :3, 3], truth_xyz)
    error = np.linalg.norm(transform_points(T_truth_map, poses[inside, :3, 3]) - truth_xyz, axis=1)
    return T_truth_map, {"ape_rmse_m": float(np.sqrt(np.mean(error**2))), "ape_max_m": float(error.max()), "n_poses": int(inside.sum())}


def format_tree_table(result: DemoResult) -> list[str]:
    """The demo's printed table: every estimated tree with its DBH beside the true value, in cm."""

    def cm(value: float, width: int, signed: bool = False) -> str:
        if not np.isfinite(value):
            return "-".rjust(width)
        return f"{100 * value:+{width}.1f}" if signed else f"{100 * value:{width}.1f}"

    lines = [f"{'tree':>5} {'x m':>7} {'y m':>7} {'DBH cm':>7} {'±1σ cm':>7} {'true cm':>7} {'error cm':>8} {'pass m':>6}  status"]
    for row in sorted(result.rows, key=lambda r: r.tree_id):
        nearest = f"{row.nearest_pass_m:6.1f}" if np.isfinite(row.nearest_pass_m) else "-".rjust(6)
        lines.append(
            f"{row.tree_id:>5d} {row.x:7.2f} {row.y:7.2f} {cm(row.dbh_m, 7)} {cm(row.dbh_sigma_m, 7)} "
            f"{cm(row.true_dbh_m, 7)} {cm(row.error_m, 8, signed=True)} {nearest}  {row.status}{'' if row.scored else ' (not scored)'}"
        )
    lines.append("x, y: map frame (the odometry frame at the start); pass: closest distance of the vehicle to the tree.")
    return lines


def format_summary(result: DemoResult) -> list[str]:
    """Closing lines: DBH scores the paper's way, detection, trajectory error, where the files are."""
    s = result.dbh_summary
    t = result.trajectory
    return [
        f"trees      {s['n_estimates']} estimated, {result.n_true_trees} in the site; scored: {s['n_truth']} true trees with DBH >= "
        f"{100 * SCORED_MIN_DBH_M:.0f} cm seen closer than {SCORED_MAX_DISTANCE_M:.0f} m, {s['n_matched']} matched within 0.5 m"
        f" (precision {s['precision']:.2f}, recall {s['recall']:.2f})",
        f"DBH        RMSE {s['rmse_cm']:.2f} cm, bias {s['bias_cm']:+.2f} cm, fail rate {s['fail_rate_percent']:.1f} %"
        f" (the paper: RMSE 3.45 cm, bias -0.41 cm, fail rate 6.46 %)",
        f"trajectory APE RMSE (aligned) {100 * t['ape_rmse_m']:.1f} cm, max {100 * t['ape_max_m']:.1f} cm over {t['n_poses']} scans",
        f"files      bag and truth in {result.sim_dir}, map.ply / trees.csv / trajectory.tum in {result.map_dir}",
    ]
