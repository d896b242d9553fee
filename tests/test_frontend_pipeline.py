"""The icp-mode pipeline end to end: accuracy on a simulated forest drive, fallbacks, the map command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from frontend_support import simulate_drive, write_bag
from slam.evaluation import trajectory_errors
from slam.mapper import map_bag, run_events
from slam.pipeline import Pipeline
from treeslam.config import load_config

APE_BOUND_M = 0.10
"""APE RMSE bound on a 10 s, 1 m/s drive through the simulated mature site (measured: about 3 cm)."""


@pytest.fixture(scope="module")
def mature_drive():
    from sim.run import Simulation, make_config

    sim = Simulation(make_config(None, site="mature", trajectory="loop", duration_s=10.0, speed_m_s=1.0))
    return sim, list(sim.events())


ICP = {"slam": {"mode": "icp"}}
"""The front end alone: these tests do not depend on which mode is the default."""


def _run(events, **slam):
    pipeline = Pipeline(load_config(overrides={"slam": {"mode": "icp", **slam}}))
    results = []
    for kind, t, msg in events:
        result = pipeline.handle(kind, t, msg)
        if kind == "scan":
            results.append(result)
    return pipeline, results


def test_simulated_forest_drive_has_ape_under_the_bound(mature_drive):
    sim, events = mature_drive
    pipeline, results = _run(events)
    result = pipeline.finish(estimate_trees=False)
    truth_stamps, truth_poses = sim.truth_trajectory()
    err = trajectory_errors(result.stamps, result.poses, truth_stamps, truth_poses)
    assert err["matched"] == len(results) == 100
    assert err["ape_rmse"] < APE_BOUND_M, err
    assert result.stats["fallbacks"] == 0 and result.stats["registered"] == 100
    # the map is a 2 cm voxel map: no two points share a voxel
    from slam.localmap import voxel_keys

    keys = voxel_keys(result.map_points, 0.02)
    assert len(np.unique(keys)) == len(keys) > 100_000
    assert result.map_points.dtype == np.float32


def test_a_garbage_scan_falls_back_to_odometry_and_stays_out_of_the_maps(mature_drive):
    from slam.types import Scan

    _, events = mature_drive
    events = list(events[: len(events) // 3])
    k = max(i for i, e in enumerate(events) if e[0] == "scan")
    scan = events[k][2]
    rng = np.random.default_rng(0)
    garbage = Scan(scan.stamp, rng.uniform(-30, 30, (len(scan), 3)).astype(np.float32), scan.times, scan.intensity, scan.ring)
    pipeline, results = _run(events[:k])
    voxels_before, map_before = len(pipeline.local_map), len(pipeline.map)
    out = pipeline.handle_scan(events[k][1], garbage)
    assert out.status == "odometry_fallback" and out.reason in {"no_overlap", "too_few_inliers", "jump", "degenerate"}
    assert pipeline.stats()["fallbacks"] == 1
    assert len(pipeline.map) == map_before and len(pipeline.local_map) <= voxels_before + 0
    # the fallback pose is the odometry prediction: close to where the vehicle went
    step = np.linalg.norm(out.T_world_base[:3, 3] - results[-1].T_world_base[:3, 3])
    assert 0.05 < step < 0.2


def test_a_lost_front_end_restarts_its_local_map_and_recovers(mature_drive):
    """Ten garbage sweeps in a row: each falls back, then the local map restarts; real sweeps register again."""
    from slam.types import Scan

    _, events = mature_drive
    scan_idx = [i for i, e in enumerate(events) if e[0] == "scan"]
    stop = scan_idx[40]
    rng = np.random.default_rng(1)
    garbage = set(scan_idx[10:20])
    fed = []
    for i, (kind, t, msg) in enumerate(events[: stop + 1]):
        if i in garbage:
            msg = Scan(msg.stamp, rng.uniform(-30, 30, (len(msg), 3)).astype(np.float32), msg.times)
        fed.append((kind, t, msg))
    pipeline, results = _run(fed)
    stats = pipeline.stats()
    assert stats["fallbacks"] >= 10 and stats["local_map_resets"] >= 1
    assert [r.status for r in results[-5:]] == ["ok"] * 5
    assert len(pipeline.map) > 0


def test_information_matrix_is_weak_along_a_corridor():
    """Two walls and a floor along x: ICP cannot see motion along x, the Hessian's weakest axis is trans_x."""
    from slam.localmap import LocalMap
    from slam.registration import preprocess, register_scan

    rng = np.random.default_rng(3)
    n = 20000
    x = rng.uniform(-20, 20, n)
    walls = np.column_stack([x, np.where(rng.random(n) < 0.5, -2.0, 2.0), rng.uniform(0, 3, n)])
    floor = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-2, 2, n), np.zeros(n)])
    cloud = np.vstack([walls, floor]) + rng.normal(0, 0.005, (2 * n, 3))
    cfg = load_config(overrides=ICP).slam
    local = LocalMap(cfg.local_map_voxel, cfg.local_map_radius)
    local.insert(cloud, np.zeros(3))
    reg = register_scan(local, preprocess(cloud[::2], cfg.registration_voxel), np.eye(4), cfg.model_copy(update={"max_condition_number": 1e12}))
    assert reg.ok and reg.information.shape == (6, 6)
    w, v = np.linalg.eigh(reg.information)
    assert abs(v[3, 0]) > 0.99, "weakest direction must be trans_x (index 3 in [rot, trans] order)"
    assert w[-1] / w[0] > 100
    strict = register_scan(local, preprocess(cloud[::2], cfg.registration_voxel), np.eye(4), cfg.model_copy(update={"max_condition_number": 50.0}))
    assert not strict.ok and strict.reason == "degenerate" and strict.information is None


def test_preprocessing_keeps_one_point_per_voxel_on_any_number_of_threads(mature_drive):
    """The registration cloud and its covariances are the same on 1 and 2 threads, one point per voxel.

    small_gicp's own parallel path (``preprocess_points``) gave each thread's share of a voxel its own point, so a
    scan of this drive kept about 1 % more points on 2 threads, in an order that changed from run to run."""
    from slam.localmap import voxel_keys
    from slam.registration import preprocess

    _, events = mature_drive
    scan = next(msg for kind, _, msg in events if kind == "scan")
    voxel = load_config(overrides=ICP).slam.registration_voxel
    one = preprocess(scan.points, voxel, num_threads=1)
    for _ in range(3):
        two = preprocess(scan.points, voxel, num_threads=2)
        np.testing.assert_array_equal(np.asarray(two.points()), np.asarray(one.points()))
        np.testing.assert_array_equal(np.asarray(two.covs()), np.asarray(one.covs()))
    points = np.asarray(one.points())[:, :3]
    assert len(points) > 1000 and len(np.unique(voxel_keys(points, voxel))) == len(points)


def test_poses_do_not_depend_on_the_thread_count(mature_drive):
    """Two small_gicp threads give the poses of one to a micrometre over 100 scans (GICP's sums only change order)."""
    _, events = mature_drive
    events = events[: len(events) // 2]
    _, one = _run(events, num_threads=1)
    _, two = _run(events, num_threads=2)
    assert len(one) == len(two) > 40
    for a, b in zip(one, two):
        np.testing.assert_allclose(b.T_world_base, a.T_world_base, atol=1e-6)


def _cli(args: list[str]) -> int:
    """Exit code of ``treeslam ARGS`` run in process (typer exits with SystemExit on success)."""
    from treeslam.cli import main

    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_map_command_writes_outputs_and_refuses_to_overwrite(tmp_path, capsys):

    drive = simulate_drive(duration=2.0, speed=1.0, azimuth_step_deg=0.8)
    bag = write_bag(tmp_path / "d.bag", drive, fmt="ros1")
    out = tmp_path / "out"
    assert _cli(["map", str(bag), "--out", str(out), "--no-trees", "--quiet", "--mode", "icp"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("mapped 20 scans at") and "0 odometry fallbacks" in line
    for name in ("trajectory.tum", "map.ply", "trees.csv", "config.yaml", "summary.json"):
        assert (out / name).is_file(), name
    from slam.mapper import read_ply_points
    from treeslam.tum import read_tum

    stamps, poses = read_tum(out / "trajectory.tum")
    assert len(stamps) == 20 and np.allclose(stamps, [s.stamp for s in drive.scans])
    assert len(read_ply_points(out / "map.ply")) == json.loads((out / "summary.json").read_text())["map_points"]
    assert _cli(["map", str(bag), "--out", str(out), "--quiet"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert _cli(["map", str(tmp_path / "missing.bag"), "--out", str(tmp_path / "o2"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("treeslam: error: bag not found") and len(err.splitlines()) == 1
    # --anchor puts the map in the truth's frame: poses match the truth without any alignment
    from treeslam.geometry import interpolate_poses
    from treeslam.tum import write_tum

    write_tum(tmp_path / "truth.tum", drive.truth_stamps, drive.truth_poses)
    assert _cli(["map", str(bag), "--out", str(tmp_path / "anchored"), "--no-trees", "--quiet", "--mode", "icp", "--anchor", str(tmp_path / "truth.tum")]) == 0
    stamps, poses = read_tum(tmp_path / "anchored" / "trajectory.tum")
    truth = interpolate_poses(drive.truth_stamps, drive.truth_poses, stamps)
    np.testing.assert_allclose(poses[0], truth[0], atol=1e-6)
    assert np.abs(poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.1


def test_interrupted_run_writes_what_it_has_marked_incomplete(tmp_path):
    drive = simulate_drive(duration=1.5, speed=1.0, azimuth_step_deg=1.0)
    bag = write_bag(tmp_path / "d", drive, fmt="ros2")
    out = tmp_path / "out"
    out.mkdir()

    def interrupt(done, total):
        if done == 8:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        map_bag(bag, out, load_config(overrides=ICP), on_progress=interrupt, estimate_trees=False)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["scans"] == 8
    from treeslam.tum import read_tum

    assert len(read_tum(out / "trajectory.tum")[0]) == 8


def test_graph_mode_rebuilds_the_map_from_the_back_ends_final_poses(mature_drive):
    """The front end's side of the graph contract: one pose per scan from the back end, map rebuilt from them."""
    _, events = mature_drive
    scans_seen = 0
    cut = 0
    for cut, (kind, _, _) in enumerate(events):
        scans_seen += kind == "scan"
        if scans_seen == 30:
            break
    pipeline, results = _run(events[: cut + 1], mode="graph")
    result = pipeline.finish(estimate_trees=False)
    assert len(result.stamps) == 30 and result.poses.shape == (30, 4, 4)
    assert len(pipeline._clouds) == pipeline.stats()["registered"]
    from slam.localmap import voxel_keys
    from treeslam.geometry import transform_points

    by_stamp = dict(zip(result.stamps.tolist(), result.poses))
    expected = np.concatenate([transform_points(by_stamp[stamp], cloud.astype(np.float64)) for stamp, cloud in pipeline._clouds])
    np.testing.assert_allclose(result.map_points, expected, atol=1e-5)  # every kept point, moved by its final pose
    # each scan kept only voxels not mapped yet, so the map stays near one point per 2 cm voxel without a second thinning
    # (79 % of the points in distinct voxels on this drive: the back end places the frames between keyframes by the IMU,
    # which moves the scans by the front end's millimetre jitter against each other; > 80 % with the front end's motion)
    assert len(np.unique(voxel_keys(result.map_points, 0.02))) > 0.75 * len(result.map_points)


def test_checkpoint_and_restore_continue_exactly_where_the_run_stopped(mature_drive):
    """A pipeline restored from ``state()`` (through pickle, as the service stores it) gives the same poses."""
    import pickle

    _, events = mature_drive
    events = events[: len(events) // 3]
    half = len(events) // 2
    straight, straight_results = _run(events)
    first, _ = _run(events[:half])
    resumed = Pipeline(load_config(overrides=ICP))
    resumed.restore(pickle.loads(pickle.dumps(first.state())))
    later = []
    for kind, t, msg in events[half:]:
        result = resumed.handle(kind, t, msg)
        if kind == "scan":
            later.append(result)
    assert later and resumed.stats()["scans"] == straight.stats()["scans"]
    for a, b in zip(later, straight_results[-len(later):]):
        np.testing.assert_allclose(a.T_world_base, b.T_world_base, atol=1e-6)
    from slam.pipeline import StateError

    with pytest.raises(StateError, match="mode"):
        Pipeline(load_config(overrides={"slam": {"mode": "graph"}})).restore(first.state())


def test_handle_routes_events_and_refuses_an_unknown_kind():
    pipeline = Pipeline(load_config(overrides=ICP))
    with pytest.raises(ValueError, match="unknown event kind 'gps'"):
        pipeline.handle("gps", 0.0, None)
    assert pipeline.stats()["scans"] == 0
