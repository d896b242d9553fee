"""DBH evaluation against ground truth, the paper's way.

Estimated trees are matched to true trees by an optimal assignment
(``scipy.optimize.linear_sum_assignment``) on the horizontal distance, gated
at 0.5 m. For matched trees a failure is a status other than ``ok`` (too few
points, fit failed, outside the map) or an |error| above 20 cm; failures are
left out of the RMSE and the bias and counted in the fail rate. Detection
precision is matched / estimated rows, recall matched / true trees. With a
trajectory, each true tree gets its minimal observation distance (closest
approach of the vehicle), for the error-vs-distance figure and the paper's
"observed closer than 10 m" filter. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from treeslam.errors import InputError


@dataclass(frozen=True)
class DbhEvaluation:
    """Scores of one set of estimates against the truth (metres; rates in [0, 1]).

    ``pairs`` holds, per matched tree: ``truth_index``, ``estimate_index``,
    ``error_m`` (estimate - truth, NaN when the estimate is not ok),
    ``offset_m`` (horizontal distance), ``failed`` and ``min_distance_m``.
    """

    n_truth: int
    n_estimates: int
    n_matched: int
    n_failed: int
    rmse_m: float
    bias_m: float
    fail_rate: float
    precision: float
    recall: float
    coverage_1sigma: float
    pairs: dict = field(repr=False)

    def summary(self) -> dict:
        """The headline figures as a plain dict (for JSON and printing)."""
        return {
            "n_truth": self.n_truth,
            "n_estimates": self.n_estimates,
            "n_matched": self.n_matched,
            "n_failed": self.n_failed,
            "rmse_cm": round(100 * self.rmse_m, 3),
            "bias_cm": round(100 * self.bias_m, 3),
            "fail_rate_percent": round(100 * self.fail_rate, 2),
            "precision": round(self.precision, 4),
            "recall": round(self.recall, 4),
            "coverage_1sigma": round(self.coverage_1sigma, 3),
        }


def match_trees(estimate_xy: np.ndarray, truth_xy: np.ndarray, gate_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one matching of estimates to truth by horizontal distance; pairs farther than ``gate_m`` are dropped.

    Returns (truth indices, estimate indices), sorted by truth index. The assignment is solved on each
    connected group of pairs within the gate, so thousands of trees cost no dense N x M matrix.
    """
    estimate_xy = np.asarray(estimate_xy, float).reshape(-1, 2)
    truth_xy = np.asarray(truth_xy, float).reshape(-1, 2)
    none = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(estimate_xy) == 0 or len(truth_xy) == 0:
        return none
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(truth_xy).sparse_distance_matrix(cKDTree(estimate_xy), gate_m, output_type="ndarray")
    if len(pairs) == 0:
        return none
    rows, cols, dist = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64), pairs["v"]
    n_truth = len(truth_xy)
    graph = coo_matrix((np.ones(len(rows)), (rows, n_truth + cols)), shape=(n_truth + len(estimate_xy),) * 2)
    _, label = connected_components(graph, directed=False)
    group = label[rows]
    order = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.diff(group[order])) + 1
    matched_truth, matched_estimate = [], []
    for members in np.split(order, bounds):  # one small assignment per group of neighbouring trees
        r_ids, r = np.unique(rows[members], return_inverse=True)
        c_ids, c = np.unique(cols[members], return_inverse=True)
        cost = np.full((len(r_ids), len(c_ids)), 1e6)  # a pair outside the gate costs more than any real one
        cost[r, c] = dist[members]
        best_r, best_c = linear_sum_assignment(cost)
        keep = cost[best_r, best_c] <= gate_m
        matched_truth.append(r_ids[best_r[keep]])
        matched_estimate.append(c_ids[best_c[keep]])
    truth_index, estimate_index = np.concatenate(matched_truth), np.concatenate(matched_estimate)
    order = np.argsort(truth_index)
    return truth_index[order], estimate_index[order]


def min_observation_distance(truth_xy: np.ndarray, trajectory_xyz: np.ndarray) -> np.ndarray:
    """Closest horizontal distance (T,) from each tree to the trajectory's positions (M, 3)."""
    from scipy.spatial import cKDTree

    if len(trajectory_xyz) == 0:
        raise InputError("the trajectory is empty")
    distance, _ = cKDTree(np.asarray(trajectory_xyz)[:, :2]).query(np.asarray(truth_xy, float).reshape(-1, 2))
    return distance


def evaluate_dbh(
    estimate_xy: np.ndarray,
    estimate_dbh: np.ndarray,
    estimate_status: list[str],
    truth_xy: np.ndarray,
    truth_dbh: np.ndarray,
    estimate_sigma: np.ndarray | None = None,
    trajectory_xyz: np.ndarray | None = None,
    gate_m: float = 0.5,
    max_error_m: float = 0.20,
    max_distance_m: float | None = None,
    min_dbh_m: float = 0.0,
) -> DbhEvaluation:
    """Score estimates against the truth (see the module docstring).

    True trees thinner than ``min_dbh_m`` or (with a trajectory) farther than
    ``max_distance_m`` from it are out of scope: estimates matched to them
    count neither as hits nor as false detections.
    """
    estimate_xy = np.asarray(estimate_xy, float).reshape(-1, 2)
    estimate_dbh = np.asarray(estimate_dbh, float)
    truth_xy = np.asarray(truth_xy, float).reshape(-1, 2)
    truth_dbh = np.asarray(truth_dbh, float)
    status = list(estimate_status)
    if not (len(estimate_xy) == len(estimate_dbh) == len(status)):
        raise ValueError("estimate arrays differ in length")
    sigma = np.full(len(estimate_dbh), np.nan) if estimate_sigma is None else np.asarray(estimate_sigma, float)
    distance = min_observation_distance(truth_xy, trajectory_xyz) if trajectory_xyz is not None else np.full(len(truth_xy), np.nan)
    in_scope = truth_dbh >= min_dbh_m
    if max_distance_m is not None and trajectory_xyz is not None:
        in_scope &= distance <= max_distance_m
    t_idx, e_idx = match_trees(estimate_xy, truth_xy, gate_m)
    out_of_scope_hits = ~in_scope[t_idx]
    valid_estimates = np.ones(len(estimate_xy), bool)
    valid_estimates[e_idx[out_of_scope_hits]] = False
    t_idx, e_idx = t_idx[~out_of_scope_hits], e_idx[~out_of_scope_hits]
    ok = np.array([status[j] == "ok" for j in e_idx], bool)
    error = np.where(ok, estimate_dbh[e_idx] - truth_dbh[t_idx], np.nan)
    failed = ~ok | ~np.isfinite(error) | (np.abs(np.nan_to_num(error, nan=np.inf)) > max_error_m)
    good = ~failed
    n_matched = len(t_idx)
    rmse = float(np.sqrt(np.mean(error[good] ** 2))) if good.any() else float("nan")
    bias = float(np.mean(error[good])) if good.any() else float("nan")
    s = sigma[e_idx]
    with_sigma = good & np.isfinite(s)
    coverage = float(np.mean(np.abs(error[with_sigma]) <= s[with_sigma])) if with_sigma.any() else float("nan")
    n_est = int(valid_estimates.sum())
    n_truth = int(in_scope.sum())
    pairs = {
        "truth_index": t_idx,
        "estimate_index": e_idx,
        "error_m": error,
        "sigma_m": s,
        "offset_m": np.linalg.norm(estimate_xy[e_idx] - truth_xy[t_idx], axis=1),
        "failed": failed,
        "min_distance_m": distance[t_idx],
    }
    return DbhEvaluation(
        n_truth=n_truth,
        n_estimates=n_est,
        n_matched=n_matched,
        n_failed=int(failed.sum()),
        rmse_m=rmse,
        bias_m=bias,
        fail_rate=float(failed.mean()) if n_matched else float("nan"),
        precision=n_matched / n_est if n_est else float("nan"),
        recall=n_matched / n_truth if n_truth else float("nan"),
        coverage_1sigma=coverage,
        pairs=pairs,
    )


def error_by_distance(evaluation: DbhEvaluation, edges_m=(0, 2, 4, 6, 8, 10, 15, 20, 30)) -> list[dict]:
    """RMSE, bias and interquartile range of the non-failed errors per band of minimal observation distance."""
    p = evaluation.pairs
    d = p["min_distance_m"]
    e = p["error_m"]
    good = ~p["failed"] & np.isfinite(d)
    rows = []
    for lo, hi in zip(edges_m[:-1], edges_m[1:]):
        sel = good & (d >= lo) & (d < hi)
        n_all = int(((d >= lo) & (d < hi)).sum())
        if n_all == 0:
            continue
        es = e[sel]
        rows.append({
            "from_m": lo, "to_m": hi, "n": n_all, "n_ok": int(sel.sum()),
            "rmse_cm": float(100 * np.sqrt(np.mean(es**2))) if len(es) else float("nan"),
            "bias_cm": float(100 * np.mean(es)) if len(es) else float("nan"),
            "iqr_cm": float(100 * (np.percentile(es, 75) - np.percentile(es, 25))) if len(es) else float("nan"),
        })
    return rows


def write_plots(evaluation: DbhEvaluation, folder, title: str = "") -> list:
    """PNG figures: the error histogram and (with distances) error vs minimal observation distance."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    p = evaluation.pairs
    good = ~p["failed"]
    errors_cm = 100 * p["error_m"][good]
    written = []
    fig, ax = plt.subplots(figsize=(6, 4))
    if len(errors_cm):
        ax.hist(errors_cm, bins=max(10, min(60, len(errors_cm) // 3)), color="tab:blue", alpha=0.8)
    for x in (-2, 2):
        ax.axvline(x, color="tab:red", lw=1)
    ax.set_xlabel("DBH error (cm)")
    ax.set_ylabel("trees")
    ax.set_title(title or f"RMSE {100 * evaluation.rmse_m:.2f} cm, bias {100 * evaluation.bias_m:.2f} cm, n = {int(good.sum())}")
    fig.tight_layout()
    path = folder / "dbh_error_histogram.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    d = p["min_distance_m"]
    if np.isfinite(d).any():
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.scatter(d[good], errors_cm, s=8, alpha=0.6)
        edges = np.arange(0, np.nanmax(d[good]) + 2.0, 2.0) if good.any() else np.array([0.0, 2.0])
        groups, centres = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (d[good] >= lo) & (d[good] < hi)
            if sel.sum() >= 3:
                groups.append(errors_cm[sel])
                centres.append(0.5 * (lo + hi))
        if groups:
            ax.boxplot(groups, positions=centres, widths=1.2, showfliers=False, manage_ticks=False)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("minimal observation distance (m)")
        ax.set_ylabel("DBH error (cm)")
        ax.set_title("Error vs minimal observation distance")
        fig.tight_layout()
        path = folder / "dbh_error_vs_distance.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written
