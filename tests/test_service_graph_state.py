"""Graph mode checkpoints: ``Pipeline.state()`` through the service's SQLite state file and back.

A real simulated drive in graph mode (real GTSAM), checkpointed half way,
restored into a new pipeline that maps the second half: the same tree ids and
the same trajectory as the uninterrupted run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.state import ServiceState
from sim.run import Simulation, make_config
from slam.pipeline import Pipeline, StateError


@pytest.fixture(scope="module")
def drive():
    config = make_config(site="mature", trajectory="loop", speed_m_s=1.0, duration_s=8.0)
    config = config.model_copy(update={"slam": config.slam.model_copy(update={"mode": "graph"})})
    simulation = Simulation(config)
    return config, list(simulation.events()), simulation.truth_trajectory()


def _run(config, anchor, events, pipeline=None) -> Pipeline:
    pipeline = pipeline or Pipeline(config, anchor=anchor)
    for kind, t, msg in events:
        pipeline.handle(kind, t, msg)
    return pipeline


def test_graph_mode_resumes_from_a_checkpoint_with_the_same_ids_and_poses(drive, tmp_path):
    config, events, anchor = drive
    half = len(events) // 2
    straight = _run(config, anchor, events)
    first = _run(config, anchor, events[:half])
    assert first.stats()["landmarks_confirmed"] >= 3, "the checkpoint should hold confirmed landmarks"
    state = ServiceState(tmp_path)
    state.checkpoint(first.state(), stamp=events[half - 1][1], meta={"seq": 0})
    state.close()
    stored = ServiceState(tmp_path).load()
    assert stored.meta["checkpoint_clouds"] == len(first._clouds) > 0

    resumed = Pipeline(config, anchor=anchor)
    resumed.restore(stored.pipeline_state)
    assert [t.tree_id for t in resumed.trees()] == [t.tree_id for t in first.trees()]
    _run(config, anchor, events[half:], resumed)

    expected = {t.tree_id: t for t in straight.trees()}
    got = {t.tree_id: t for t in resumed.trees()}
    assert sorted(got) == sorted(expected) and len(expected) >= 5
    for tree_id, tree in expected.items():
        assert np.hypot(got[tree_id].x - tree.x, got[tree_id].y - tree.y) < 1e-3
        assert got[tree_id].dbh_m == pytest.approx(tree.dbh_m, abs=1e-3)
        assert got[tree_id].n_observations == tree.n_observations
    stamps_a, poses_a = straight.backend.trajectory()
    stamps_b, poses_b = resumed.backend.trajectory()
    np.testing.assert_array_equal(stamps_a, stamps_b)
    assert np.max(np.abs(poses_a[:, :3, 3] - poses_b[:, :3, 3])) < 1e-3
    counts = {k: v for k, v in straight.stats().items() if not k.startswith(("time_", "isam2_")) and "_ms_" not in k}  # wall-clock timings differ
    # the counts exactly; the fitted figures (icp_scale, trunk_range_bias_m) to 1e-6: since the one-point-per-voxel
    # registration cloud (a451181) the resumed run's agree with the uninterrupted run's to about 1e-11, not to the bit
    # (preprocess itself gives the same bits every call; where the order of a sum changes is not found yet)
    assert {k: resumed.stats().get(k) for k in counts} == pytest.approx(counts, rel=1e-6)
    assert all(resumed.stats()[k] == v for k, v in counts.items() if isinstance(v, int))
    assert len(resumed._clouds) == len(straight._clouds)
    np.testing.assert_allclose(resumed.map_points(), straight.map_points(), atol=1e-3)


def test_a_graph_restore_refuses_a_used_back_end_and_a_diverging_replay(drive):
    config, events, anchor = drive
    first = _run(config, anchor, events[: len(events) // 4])
    checkpoint = first.backend.state()
    with pytest.raises(StateError, match="before it gets any input"):
        first.backend.restore(checkpoint)
    tampered = dataclasses.replace(checkpoint, keyframe_poses=checkpoint.keyframe_poses + 0.01)
    fresh = Pipeline(config, anchor=anchor)
    with pytest.raises(StateError, match="differs"):
        fresh.backend.restore(tampered)
    assert len(fresh.backend.state().imu) == 0 and fresh.backend.trajectory()[0].size == 0  # left untouched
    fresh.backend.restore(checkpoint)
    np.testing.assert_array_equal(fresh.backend.keyframes()[1], first.backend.keyframes()[1])


@dataclasses.dataclass
class _WithClouds:
    clouds: list
    name: str = "pipeline"


def test_clouds_are_written_once_and_rewritten_for_another_map(tmp_path):
    rng = np.random.default_rng(0)
    clouds = [(float(i), rng.normal(size=(500, 3)).astype(np.float32)) for i in range(4)]
    state = ServiceState(tmp_path)
    state.checkpoint(_WithClouds(clouds[:3]), stamp=2.0, meta={})
    state.checkpoint(_WithClouds(clouds), stamp=3.0, meta={})
    one_cloud = 500 * 3 * 4
    assert state.load().meta["checkpoint_bytes"] < 2 * one_cloud  # only the fourth cloud was new
    loaded = state.load().pipeline_state
    assert [s for s, _ in loaded.clouds] == [0.0, 1.0, 2.0, 3.0]
    for (_, a), (_, b) in zip(loaded.clouds, clouds):
        np.testing.assert_array_equal(a, b)
    # a fresh map (e.g. a restore that failed) starts its clouds over: the old ones are dropped, not mixed in
    state.checkpoint(_WithClouds([(10.0, clouds[0][1])]), stamp=10.0, meta={})
    state.close()
    again = ServiceState(tmp_path)
    assert [s for s, _ in again.load().pipeline_state.clouds] == [10.0]
    again.close()


def _checkpointed(config, anchor, events, tmp_path) -> Pipeline:
    """A pipeline that mapped the first half of ``events``, checkpointed through the state file and restored into a new one."""
    half = len(events) // 2
    first = _run(config, anchor, events[:half])
    state = ServiceState(tmp_path)
    state.checkpoint(first.state(), stamp=events[half - 1][1], meta={"seq": 0})
    state.close()
    resumed = Pipeline(config, anchor=anchor)
    resumed.restore(ServiceState(tmp_path).load().pipeline_state)
    return resumed


def test_a_resumed_graph_run_keeps_the_map_hits_and_gives_the_same_dbh(drive, tmp_path):
    """The map's hit counts (what the DBH fit weights by) survive a checkpoint: a run resumed half way ends with the same
    hits per map point as the uninterrupted run, so the same weighted DBH per tree."""
    config, events, anchor = drive
    straight = _run(config, anchor, events).finish()
    resumed = _run(config, anchor, events[len(events) // 2:], _checkpointed(config, anchor, events, tmp_path)).finish()
    assert straight.map_hits is not None and straight.map_hits.max() > 1  # weighted: some voxel stands for several returns
    assert resumed.map_hits is not None
    np.testing.assert_array_equal(resumed.map_hits, straight.map_hits)
    assert len(straight.tree_estimates) >= 5
    assert [t.tree_id for t in resumed.tree_estimates] == [t.tree_id for t in straight.tree_estimates]
    for a, b in zip(resumed.tree_estimates, straight.tree_estimates):
        assert a.dbh_m == pytest.approx(b.dbh_m, abs=1e-4, nan_ok=True) and a.status == b.status


def test_an_older_checkpoint_without_hits_still_restores(drive, tmp_path):
    """A checkpoint written before the hits were saved (no ``cloud_slots``/``cloud_hits``) restores; its map goes unweighted."""
    config, events, anchor = drive
    first = _run(config, anchor, events[: len(events) // 2])
    torn = first.state()
    torn.cloud_hits = torn.cloud_hits[:-1]  # hits that do not fit the clouds: refused before anything is restored
    untouched = Pipeline(config, anchor=anchor)
    with pytest.raises(StateError, match="hit counts"):
        untouched.restore(torn)
    assert len(untouched.backend.state().imu) == 0 and untouched.counters["scans"] == 0
    old = first.state()
    del old.__dict__["cloud_slots"], old.__dict__["cloud_hits"]  # what unpickling an older state gives
    resumed = Pipeline(config, anchor=anchor)
    resumed.restore(old)
    _run(config, anchor, events[len(events) // 2:], resumed)
    assert resumed.map_hits() is None and len(resumed.map_points()) > 0
