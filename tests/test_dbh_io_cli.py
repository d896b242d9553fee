"""Map, box and trees files, the evaluation, and the dbh / evaluate-dbh commands end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dbh.estimate import TreeBox, TreeDbh
from dbh.evaluate import evaluate_dbh, match_trees
from dbh.io import TREES_COLUMNS, read_boxes, read_map, read_trees_csv, write_boxes, write_map_ply, write_trees_csv
from dbh.synthetic import boxes_for, make_forest
from treeslam.errors import InputError


@pytest.fixture(scope="module")
def small_forest():
    return make_forest(n_trees=12, size_m=15.0, seed=5, n_shrubs=5, ground_density=60)


def write_all_formats(folder, points):
    import laspy
    import open3d as o3d

    paths = {}
    paths["ply"] = folder / "map.ply"
    write_map_ply(paths["ply"], points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    paths["pcd"] = folder / "map.pcd"
    o3d.io.write_point_cloud(str(paths["pcd"]), pcd)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = points.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points[:, 0], points[:, 1], points[:, 2]
    paths["laz"] = folder / "map.laz"
    las.write(str(paths["laz"]))
    paths["xyz"] = folder / "map.xyz"
    np.savetxt(paths["xyz"], points, fmt="%.4f", header="x y z")
    return paths


def test_every_map_format_reads_the_same_points(tmp_path, rng):
    points = rng.uniform(-5, 5, (500, 3))
    for kind, path in write_all_formats(tmp_path, points).items():
        cloud = read_map(path)
        assert cloud.points.shape == (500, 3), kind
        np.testing.assert_allclose(cloud.points, points, atol=2e-3 if kind != "pcd" else 1e-9, err_msg=kind)


def test_non_finite_points_are_dropped_and_counted_and_empty_maps_refused(tmp_path, rng):
    points = rng.uniform(-5, 5, (100, 3))
    points[[3, 50]] = np.nan
    points[7, 2] = np.inf
    path = tmp_path / "m.xyz"
    np.savetxt(path, points)
    cloud = read_map(path)
    assert cloud.n_dropped == 3 and len(cloud.points) == 97
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_map(tmp_path / "empty.ply")
    write_map_ply(tmp_path / "none.ply", np.zeros((0, 3)))
    with pytest.raises(InputError, match="no points"):
        read_map(tmp_path / "none.ply")
    (tmp_path / "bad.xyz").write_text("1 2 3\n4 five 6\n")
    with pytest.raises(InputError, match="bad.xyz:2"):
        read_map(tmp_path / "bad.xyz")
    with pytest.raises(InputError, match="unknown map format"):
        read_map(tmp_path / "bad.xyz.gz") if (tmp_path / "bad.xyz.gz").write_text("x") else None
    with pytest.raises(InputError, match="not found"):
        read_map(tmp_path / "missing.ply")


def test_boxes_round_trip_and_malformed_rows(tmp_path):
    boxes = [TreeBox(1, 0, 0, -1, 1, 1, 3), TreeBox(7, 2.5, 3.5, -1, 3.0, 4.0, 3)]
    write_boxes(tmp_path / "b.csv", boxes)
    assert read_boxes(tmp_path / "b.csv") == boxes
    (tmp_path / "bad.csv").write_text("tree_id,xmin,ymin,zmin,xmax,ymax,zmax\n1,0,0,0,1,1,1\n2,0,zero,0,1,1,1\n")
    with pytest.raises(InputError, match="bad.csv:3"):
        read_boxes(tmp_path / "bad.csv")
    (tmp_path / "inv.csv").write_text("tree_id,xmin,ymin,zmin,xmax,ymax,zmax\n1,2,0,0,1,1,1\n")
    with pytest.raises(InputError, match="min not below"):
        read_boxes(tmp_path / "inv.csv")
    (tmp_path / "cols.csv").write_text("tree_id,x,y\n1,2,3\n")
    with pytest.raises(InputError, match="missing column"):
        read_boxes(tmp_path / "cols.csv")


def test_trees_csv_keeps_the_documented_columns_and_extra_ones(tmp_path):
    trees = [
        TreeDbh(3, 1.0, 2.0, 0.5, 0.31, 0.004, 400, "ok", "", (0.3, 0.31, float("nan")), (0.0, 0.0, 1.0), 0.003,
                extra={"landmark_id": 12, "n_observations": 40}),
        TreeDbh(4, 5.0, 6.0, 0.4, float("nan"), float("nan"), 2, "too_few_points", "2 slice points"),
    ]
    path = write_trees_csv(tmp_path / "trees.csv", trees)
    header = path.read_text().splitlines()[0].split(",")
    assert tuple(header[: len(TREES_COLUMNS)]) == TREES_COLUMNS
    assert header[len(TREES_COLUMNS):] == ["landmark_id", "n_observations"]
    table = read_trees_csv(path)
    assert table["status"] == ["ok", "too_few_points"]
    np.testing.assert_allclose(table["dbh_m"], [0.31, np.nan])
    np.testing.assert_allclose(table["landmark_id"], [12, np.nan])
    (tmp_path / "short.csv").write_text("tree_id,x,y,dbh_m,status\n1,2,3,0.3\n")
    with pytest.raises(InputError, match="short.csv:2"):
        read_trees_csv(tmp_path / "short.csv")


def test_matching_is_optimal_and_gated():
    truth = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 10.0]])
    estimates = np.array([[0.6, 0.0], [1.3, 0.0], [20.0, 20.0]])
    t, e = match_trees(estimates, truth, 0.5)
    # greedy would give estimate 0 to truth 1 (0.4 m) and leave truth 0 unmatched
    assert sorted(zip(t.tolist(), e.tolist())) == [(0, 0), (1, 1)] or sorted(zip(t.tolist(), e.tolist())) == [(1, 1)]
    t, e = match_trees(np.array([[0.45, 0.0], [1.3, 0.0]]), truth, 0.5)
    assert sorted(zip(t.tolist(), e.tolist())) == [(0, 0), (1, 1)]


def test_evaluation_the_papers_way():
    truth_xy = np.array([[0, 0], [5, 0], [10, 0], [15, 0], [20, 0]], float)
    truth_dbh = np.array([0.30, 0.20, 0.40, 0.25, 0.35])
    est_xy = np.array([[0.1, 0], [5, 0.1], [10, 0], [15, 0], [40, 0]], float)
    est_dbh = np.array([0.32, 0.19, 0.65, np.nan, 0.3])
    status = ["ok", "ok", "ok", "too_few_points", "ok"]
    result = evaluate_dbh(est_xy, est_dbh, status, truth_xy, truth_dbh, estimate_sigma=np.array([0.03, 0.005, 0.01, np.nan, 0.01]))
    assert result.n_matched == 4 and result.n_failed == 2  # |error| 25 cm and too_few_points
    assert result.fail_rate == pytest.approx(0.5)
    assert result.rmse_m == pytest.approx(np.sqrt((0.02**2 + 0.01**2) / 2))
    assert result.bias_m == pytest.approx(0.005)
    assert result.precision == pytest.approx(4 / 5) and result.recall == pytest.approx(4 / 5)
    assert result.coverage_1sigma == pytest.approx(0.5)
    trajectory = np.array([[0, 3, 0], [30, 3, 0]], float)
    near = evaluate_dbh(est_xy, est_dbh, status, truth_xy, truth_dbh, trajectory_xyz=trajectory, max_distance_m=3.5)
    # only the tree at x = 0 was seen from closer than 3.5 m; estimates matched to the others are out of
    # scope, the unmatched one at x = 40 stays a false detection
    assert (near.n_truth, near.n_matched, near.n_estimates) == (1, 1, 2)
    assert near.pairs["min_distance_m"][0] == pytest.approx(3.0)


def run_cli(args):
    """Exit code of ``treeslam ARGS`` in process: typer ends a success with SystemExit(0), our errors return 2."""
    from treeslam.cli import main

    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_dbh_and_evaluate_commands_end_to_end(tmp_path, small_forest, capsys):
    points, trees = small_forest
    paths = write_all_formats(tmp_path, points)
    truth = tmp_path / "truth.csv"
    truth.write_text("tree_id,species,x,y,z_ground,dbh_m,lean_deg\n" + "".join(
        f"{t.tree_id},fir,{t.x + 1.5 * np.tan(np.radians(t.lean_deg)) * np.cos(t.lean_azimuth)},"
        f"{t.y + 1.5 * np.tan(np.radians(t.lean_deg)) * np.sin(t.lean_azimuth)},{t.z_ground},{t.dbh_m},{t.lean_deg}\n"
        for t in trees))
    write_boxes(tmp_path / "boxes.csv", boxes_for(trees))
    out_boxes = tmp_path / "boxes_trees.csv"
    assert run_cli(["dbh", "--map", str(paths["laz"]), "--boxes", str(tmp_path / "boxes.csv"), "--out", str(out_boxes), "-q"]) == 0
    assert (tmp_path / "boxes_trees.config.yaml").is_file()
    out_auto = tmp_path / "auto_trees.csv"
    assert run_cli(["dbh", "--map", str(paths["ply"]), "--out", str(out_auto), "-q"]) == 0
    capsys.readouterr()
    for out in (out_boxes, out_auto):
        table = read_trees_csv(out)
        assert len(table) == len(trees)
        traj = tmp_path / "traj.tum"
        traj.write_text("0 0 0 0 0 0 0 1\n1 15 15 0 0 0 0 1\n")
        plots = tmp_path / f"plots_{out.stem}"
        summary = tmp_path / f"{out.stem}.json"
        assert run_cli(["evaluate-dbh", str(out), "--truth", str(truth), "--trajectory", str(traj), "--plots", str(plots), "--json", str(summary)]) == 0
        figures = json.loads(summary.read_text())
        assert figures["n_matched"] == len(trees) and figures["rmse_cm"] < 1.0 and figures["fail_rate_percent"] == 0
        assert (plots / "dbh_error_histogram.png").stat().st_size > 1000
        assert (plots / "dbh_error_vs_distance.png").stat().st_size > 1000
    assert "RMSE" in capsys.readouterr().out
    # refusing to overwrite, and bad input, are one-line errors with exit code 2
    assert run_cli(["dbh", "--map", str(paths["ply"]), "--out", str(out_auto)]) == 2
    (tmp_path / "empty.laz").write_bytes(b"")
    assert run_cli(["dbh", "--map", str(tmp_path / "empty.laz"), "--out", str(tmp_path / "x.csv")]) == 2
    bad_cfg = tmp_path / "bad.yaml"
    bad_cfg.write_text("dbh:\n  axis: A_XYZ\n")
    assert run_cli(["dbh", "--map", str(paths["ply"]), "--config", str(bad_cfg), "--out", str(tmp_path / "y.csv")]) == 2
    err = capsys.readouterr().err
    assert "treeslam: error:" in err and "dbh.axis" in err
    far = tmp_path / "far.csv"
    far.write_text("tree_id,xmin,ymin,zmin,xmax,ymax,zmax\n1,500,500,0,501,501,3\n")
    assert run_cli(["dbh", "--map", str(paths["ply"]), "--boxes", str(far), "--out", str(tmp_path / "far_trees.csv"), "-q"]) == 0
    assert read_trees_csv(tmp_path / "far_trees.csv")["status"] == ["outside_map"]


def test_matching_by_groups_equals_one_dense_assignment():
    """The per-group assignment finds the same total distance as one dense assignment over all trees."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(3)
    truth = rng.uniform(0, 30, (300, 2))
    estimates = np.vstack([truth[:250] + rng.normal(0, 0.2, (250, 2)), rng.uniform(0, 30, (60, 2))])
    t, e = match_trees(estimates, truth, 0.5)
    assert len(set(t.tolist())) == len(t) and len(set(e.tolist())) == len(e)
    distance = np.linalg.norm(truth[:, None] - estimates[None], axis=2)
    assert np.all(distance[t, e] <= 0.5)
    cost = np.where(distance <= 0.5, distance, 1e6)
    rows, cols = linear_sum_assignment(cost)
    dense = cost[rows, cols] <= 0.5
    assert len(t) == int(dense.sum())
    assert distance[t, e].sum() == pytest.approx(cost[rows, cols][dense].sum(), abs=1e-9)


def test_a_tree_keeps_its_id_when_a_neighbour_comes_first():
    """A detection 0.4 m off a published stem, listed first, must not take the id of the one 0.05 m off it."""
    from slam.trees import keep_landmark_ids
    from slam.types import TreeRecord

    def record(tree_id, x, y):
        return TreeRecord(tree_id=tree_id, x=x, y=y, z_ground=0.0, dbh_m=0.3, dbh_sigma_m=0.01, status="ok")

    published = [record(1, 0.0, 0.0), record(7, 5.0, 0.0)]
    found = [record(0, 0.4, 0.0), record(1, 0.05, 0.0), record(2, 5.1, 0.0)]
    ids = [t.tree_id for t in keep_landmark_ids(found, published)]
    assert ids == [8, 1, 7]


def test_a_ply_maps_hit_counts_round_trip_and_weight_the_cli_dbh(tmp_path, small_forest):
    """``write_map_ply(hits=)`` adds a ``hits`` property: ``read_map`` returns it as weights (open3d still reads the
    points), a PLY without it reads with no weights, and ``treeslam dbh`` fits with them."""
    import open3d as o3d

    points, trees = small_forest
    hits = np.random.default_rng(2).integers(1, 300, len(points))
    write_map_ply(tmp_path / "hits.ply", points, hits)
    cloud = read_map(tmp_path / "hits.ply")
    np.testing.assert_array_equal(cloud.weights, hits)
    np.testing.assert_allclose(cloud.points, np.asarray(points, np.float32), atol=0)
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "hits.ply")).points), cloud.points)
    write_map_ply(tmp_path / "plain.ply", points)
    assert read_map(tmp_path / "plain.ply").weights is None
    write_boxes(tmp_path / "boxes.csv", boxes_for(trees))
    for name in ("hits", "plain"):
        assert run_cli(["dbh", "--map", str(tmp_path / f"{name}.ply"), "--boxes", str(tmp_path / "boxes.csv"),
                        "--out", str(tmp_path / f"{name}.csv"), "-q"]) == 0
    weighted, plain = (np.array(read_trees_csv(tmp_path / f"{n}.csv")["dbh_m"], float) for n in ("hits", "plain"))
    truth = np.array([t.dbh_m for t in trees])
    assert np.all(np.abs(weighted - truth) < 0.02) and not np.allclose(weighted, plain)  # random weights: other fits
