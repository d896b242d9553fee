"""The graph back end in its own process (``slam.graph.remote``, ``slam.graph.own_process``).

The points: it is fed exactly what the in-process back end is fed, so every output is the same bit for bit;
the per-scan answers it gives without waiting stay close to the graph's; exceptions cross back with their type;
and a back end process that dies leaves the front end's trajectory, its map and its trees, never a crash.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from sim.run import Simulation, make_config
from slam.graph.remote import BackendDied, RemoteBackend
from slam.pipeline import Pipeline, StateError


def _config(own_process: bool, duration_s: float = 8.0):
    config = make_config(site="mature", trajectory="loop", speed_m_s=1.0, duration_s=duration_s)
    slam = config.slam.model_copy(update={"mode": "graph", "graph": config.slam.graph.model_copy(update={"own_process": own_process})})
    return config.model_copy(update={"slam": slam})


def _drive(own_process: bool, kill_after_scans: int | None = None):
    """Map the short mature drive; the per-scan results, the finished map and the pipeline (closed)."""
    config = _config(own_process)
    simulation = Simulation(config)
    pipeline = Pipeline(config, anchor=simulation.truth_trajectory())
    results = []
    for kind, t, msg in simulation.events():
        result = pipeline.handle(kind, t, msg)
        if result is not None:
            results.append(result)
            if kill_after_scans is not None and len(results) == kill_after_scans:
                os.kill(pipeline.backend.pid, signal.SIGKILL)
    finished = pipeline.finish()
    return results, finished, pipeline


@pytest.fixture(scope="module")
def both_ways():
    remote = _drive(own_process=True)
    local = _drive(own_process=False)
    yield remote, local
    remote[2].close()


def test_make_backend_puts_the_graph_in_its_own_process_by_default(both_ways):
    (_, _, remote), (_, _, local) = both_ways
    assert isinstance(remote.backend, RemoteBackend) and remote.backend.pid != os.getpid()
    assert not isinstance(local.backend, RemoteBackend)


def test_the_back_end_in_its_own_process_gives_the_same_results_bit_for_bit(both_ways):
    (_, remote, _), (_, local, _) = both_ways
    assert remote.stats["keyframes"] >= 6 and len(remote.trees) >= 5, remote.stats
    np.testing.assert_array_equal(remote.stamps, local.stamps)
    np.testing.assert_array_equal(remote.poses, local.poses)
    np.testing.assert_array_equal(remote.map_points, local.map_points)
    assert [(t.tree_id, t.dbh_m, t.dbh_sigma_m) for t in remote.trees] == [(t.tree_id, t.dbh_m, t.dbh_sigma_m) for t in local.trees]
    timing = ("time_", "_ms_", "_s")
    same = {k: v for k, v in local.stats.items() if not any(p in k for p in timing)}
    assert {k: remote.stats.get(k) for k in same} == same


def test_per_scan_poses_lag_the_graph_by_millimetres_and_every_tree_change_is_reported(both_ways):
    """A scan's pose comes from the last correction the child reported, a few frames old: on this drive it stays
    within 3 cm of the in-process back end's, 1 cm median (measured with keyframes every 0.5 m: 5.2 mm median, 2.2 cm
    at most; the graph corrects its poses at every keyframe); the tree changes reported per scan name the same trees."""
    (remote_results, _, remote), (local_results, _, _) = both_ways
    gap = [np.linalg.norm(a.T_world_base[:3, 3] - b.T_world_base[:3, 3]) for a, b in zip(remote_results, local_results)]
    assert len(gap) == len(local_results) and np.median(gap) < 0.01 and max(gap) < 0.03, np.percentile(gap, [50, 100])
    reported = {t.tree_id for r in remote_results for t in r.trees_changed}
    reported_locally = {t.tree_id for r in local_results for t in r.trees_changed}
    # the changes of the last frames in flight when the drive ended come with no further scan
    assert reported <= reported_locally and len(reported) >= len(reported_locally) - 2, (reported, reported_locally)
    assert remote.backend.frames_pending == 0


def test_an_error_in_the_back_end_process_comes_back_with_its_type(both_ways):
    (_, _, remote), _ = both_ways
    with pytest.raises(StateError, match="only be restored before"):
        remote.backend.restore(remote.backend.state())  # the child's back end already has inputs


def test_a_killed_back_end_process_leaves_the_front_end_trajectory_its_map_and_trees(both_ways, caplog):
    """SIGKILL halfway: no exception reaches the caller; the trajectory falls back to the front end's poses
    (every scan keeps one), the pipeline maps the next scans itself, the map and its DBH are still made, and a
    checkpoint says why it cannot be taken."""
    (_, remote, _), _ = both_ways
    results, finished, pipeline = _drive(own_process=True, kill_after_scans=40)
    assert "died (killed by signal 9)" in caplog.text
    assert finished.stats["graph_backend_died"] == 1
    assert len(finished.stamps) == len(remote.stamps)  # no scan lost
    step = np.linalg.norm(np.diff(finished.poses[:, :3, 3], axis=0), axis=1)
    assert np.all(step < 0.3)  # the front end's poses: a continuous drive at 1 m/s, 10 Hz
    assert len(finished.map_points) > 0.9 * len(remote.map_points)
    # the frames in flight at the kill and the hit counts are lost (the DBH goes unweighted), not the drive's second half
    assert len([t for t in finished.trees if t.status == "ok"]) >= 0.8 * len([t for t in remote.trees if t.status == "ok"])
    with pytest.raises(BackendDied, match="no graph to checkpoint"):
        pipeline.state()
    assert pipeline.backend.died.startswith("the graph back end's process")


def test_close_ends_the_back_end_process():
    config = _config(own_process=True)
    backend = RemoteBackend(config)
    pid = backend.pid
    assert backend.trajectory()[0].size == 0  # a round trip: the child is up
    backend.close(timeout=10.0)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and os.path.exists(f"/proc/{pid}"):
        time.sleep(0.05)
    assert not os.path.exists(f"/proc/{pid}")
    assert "graph_backend_died" not in backend.stats()  # closed on purpose is not a death


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (exited, not reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_pipeline_dropped_without_close_lets_its_back_end_process_go():
    """No child outlives its pipeline: the sender thread holds no reference to the back end, whose finaliser then
    closes the socket (a test suite or a long service would otherwise keep one idle child per pipeline made)."""
    import gc

    pipeline = Pipeline(_config(own_process=True, duration_s=2.0))
    pid = pipeline.backend.pid
    assert pipeline.backend.trajectory()[0].size == 0 and _running(pid)
    del pipeline
    gc.collect()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and _running(pid):
        time.sleep(0.05)
    assert not _running(pid)


def test_a_back_end_process_that_cannot_start_leaves_the_back_end_in_this_process(monkeypatch, caplog):
    """``spawn_child`` failing (fd or process limits: OSError) is no reason to stop mapping."""
    import slam.graph.remote as remote
    from slam.backend import make_backend
    from slam.graph import GraphBackend

    def no_process(*args, **kwargs):
        raise OSError(24, "Too many open files")

    monkeypatch.setattr(remote, "spawn_child", no_process)
    backend = make_backend(_config(own_process=True, duration_s=2.0))
    assert isinstance(backend, GraphBackend)
    assert "cannot start the graph back end's process" in caplog.text
