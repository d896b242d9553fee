"""The pipeline's child process (``service.process``): killed mid-drive, and orphaned by a killed parent.

A real graph-mode pipeline in a spawned child maps a simulated drive fed
through the service's queues; the child is killed with SIGKILL once trees are
published. The death is counted and shown in ``status``, every published tree
is still served with the same payload, a new child resumes from the last
checkpoint, and mapping goes on. A parent killed with SIGKILL takes its child
with it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from service.core import ServiceCore
from service.replay import feed_events, make_pipeline
from service.state import ServiceState

REPO = Path(__file__).resolve().parents[1]


class _Trees:
    """A listener keeping the newest payload of every published tree."""

    def __init__(self):
        self.seen: dict[int, dict] = {}
        self.lock = threading.Lock()

    def on_trees(self, payloads: list[dict]) -> None:
        with self.lock:
            self.seen.update({p["id"]: p for p in payloads})

    def on_pose(self, payload: dict) -> None:
        pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:  # a zombie is dead too
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_a_killed_pipeline_process_is_reported_and_loses_no_published_tree(tmp_path):
    from sim.api import simulate_events
    from treeslam.config import load_config

    config = load_config(overrides={"slam": {"mode": "graph"}, "service": {"state": {"checkpoint_interval_s": 0.5}}})
    pipeline = make_pipeline(config)
    core = ServiceCore(config, pipeline, state_dir=str(tmp_path / "state"))
    trees = _Trees()
    core.listeners.append(trees)
    events = list(simulate_events(site="young", duration=16.0, seed=4))
    n_scans = sum(kind == "scan" for kind, _, _ in events)
    core.start()
    try:
        it = iter(events)
        first_pid = pipeline.pid
        deadline = time.monotonic() + 120
        for event in it:  # feed until trees are published and a checkpoint holds the map
            feed_events(core, [event])
            if len(trees.seen) >= 2 and core.status()["state"]["last_checkpoint_ms"] is not None:
                break
            assert time.monotonic() < deadline, "no trees published within 120 s"
        time.sleep(0.5)  # let the worker take the queued scans
        with trees.lock:
            before = dict(trees.seen)
        handled_before = core.status()["handled"]["lidar"]
        os.kill(first_pid, signal.SIGKILL)
        fed = feed_events(core, it)  # the rest of the drive: the first scan finds the child dead
    finally:
        core.stop(timeout=120)
    try:
        status = core.status()
        assert fed > 10
        assert status["errors"]["pipeline_errors_process_died"] == 1
        process = status["pipeline_process"]
        assert process["deaths"] == 1 and process["last_exitcode"] == -signal.SIGKILL
        assert process["alive"] and process["pid"] != first_pid
        assert not _alive(first_pid)
        assert core.resumed, "the new pipeline did not resume from the checkpoint"
        # every tree published before the kill is still served, unchanged or updated later
        served = core.store.snapshot().payloads
        assert set(before) <= set(served)
        for tree_id, tree in before.items():
            assert served[tree_id]["seq"] >= tree["seq"]
            if served[tree_id]["seq"] == tree["seq"]:
                assert served[tree_id] == tree
        # ... and on disk, for a restart
        stored = {t["id"]: t for t in ServiceState(tmp_path / "state").load().trees}
        assert all(stored[i]["seq"] >= t["seq"] for i, t in before.items())
        # mapping went on in the new child: at most the scans in flight (2: one mapped, one sent) and those queued were lost
        handled = status["handled"]["lidar"]
        assert handled >= n_scans - 2 - config.service.queues.lidar_ring - 1 and handled > handled_before
        assert status["pipeline"]["scans"] > 0
    finally:
        pipeline.close()
    assert not pipeline.alive


ORPHAN_SCRIPT = """
import sys, time
from service.process import PipelineProcess
from treeslam.config import load_config
p = PipelineProcess(load_config())
p.stats()  # the child is up
print(p.pid, flush=True)
time.sleep(120)
"""


def test_the_pipeline_process_dies_with_a_killed_parent():
    parent = subprocess.Popen([sys.executable, "-c", ORPHAN_SCRIPT], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child), f"pipeline process {child} outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_deferred_imu_errors_are_counted_and_the_child_goes_on():
    from service.process import PipelineProcess
    from slam.types import ImuSample
    from treeslam.config import load_config

    import numpy as np

    with PipelineProcess(load_config()) as pipeline:
        pipeline.handle_imu(1.0, None)  # not an ImuSample: raises in the child, after this call returned
        pipeline.handle_imu(1.01, ImuSample(1.01, np.zeros(3), np.array([0.0, 0.0, 9.81])))
        stats = pipeline.stats()  # sends both first
        assert pipeline.take_deferred_errors() == {"imu": 1}
        assert stats["imu"] >= 1 and pipeline.take_deferred_errors() == {}  # the good sample reached the pipeline
    assert not pipeline.alive


def test_finish_reports_progress_across_the_process_boundary():
    from service.process import PipelineProcess
    from sim.api import simulate_events
    from treeslam.config import load_config

    config = load_config(overrides={"slam": {"mode": "graph"}})
    with PipelineProcess(config) as pipeline:
        for kind, t, msg in simulate_events(site="young", duration=1.5, seed=1):
            pipeline.handle(kind, t, msg)
        scans = pipeline.stats()["scans"]
        progress: list[tuple[int, int]] = []
        result = pipeline.finish(lambda i, n: progress.append((i, n)), estimate_trees=False)
    assert scans >= 10 and len(result.stamps) > 0
    assert progress and progress[-1][0] == progress[-1][1] > 0  # the map rebuild counted every cloud


def test_a_scan_brings_the_stats_back_in_its_own_round_trip():
    """``stats()`` after ``handle_scan`` is what the child says (no second request), and not once a sample was sent since."""
    from operator import methodcaller

    from service.process import PipelineProcess
    from sim.api import simulate_events
    from treeslam.config import load_config

    # the graph in the pipeline's own process: its stats after a scan are then exact, not as of the last frame placed
    config = load_config(overrides={"slam": {"mode": "graph", "graph": {"own_process": False}}})
    fed = {"imu": 0, "odom": 0, "scan": 0}
    with PipelineProcess(config) as pipeline:
        for kind, t, msg in simulate_events(site="young", duration=1.0, seed=1):
            getattr(pipeline, f"handle_{kind}")(t, msg)
            fed[kind] += 1
            if kind == "scan":
                cached = pipeline.stats()
                assert cached == pipeline.run(methodcaller("stats"))  # the child's own answer, asked afresh
                assert (cached["scans"], cached["imu"], cached["odom"]) == (fed["scan"], fed["imu"], fed["odom"])
            else:
                assert pipeline.stats()[kind] == fed[kind]  # a deferred sample drops the cached stats
    assert fed["scan"] >= 5


def test_the_child_writes_its_checkpoints_while_it_maps(tmp_path):
    """``checkpoint_to``: the child snapshots its pipeline, writes it on its own thread while scans go on,
    reports it with a later scan; the file then holds exactly its clouds (only the new ones are written the
    second time), and a checkpoint cut short between its cloud chunks leaves the last one whole."""
    from service.process import PipelineProcess, checkpoint_to
    from sim.api import simulate_events
    from treeslam.config import load_config

    config = load_config(overrides={"slam": {"mode": "graph"}})
    events = list(simulate_events(site="young", duration=3.0, seed=1))
    scans = [i for i, (kind, _, _) in enumerate(events) if kind == "scan"]
    folder = str(tmp_path / "state")
    with PipelineProcess(config) as pipeline:
        reports = []
        for i, (kind, t, msg) in enumerate(events):
            getattr(pipeline, f"handle_{kind}")(t, msg)
            if i == scans[10]:
                assert pipeline.run(checkpoint_to, folder, t, {"id_offset": 7}) is True  # started, not written yet
                first_stamp = t
            reports += pipeline.take_job_reports()
        assert [(r["kind"], r["value"]["stamp"], r["error"]) for r in reports] == [("checkpoint", first_stamp, None)]
        assert reports[0]["seconds"] > 0
        first = ServiceState(folder).load()
        assert first.meta["checkpoint_stamp"] == first_stamp and first.meta["id_offset"] == 7
        n_first = first.meta["checkpoint_clouds"]
        assert n_first > 0 and len(first.pipeline_state.clouds) == n_first
        assert first.pipeline_state.counters["scans"] == 11
        last = pipeline.run(checkpoint_to, folder, events[-1][1], {"id_offset": 7}, True)  # at stop: written before it returns
        assert last["error"] is None
        state = pipeline.state()
        clouds, slots = state.clouds, state.cloud_slots
    second = ServiceState(folder)
    stored = second.load()
    assert stored.meta["checkpoint_clouds"] == len(clouds) > n_first
    assert [s for s, _ in stored.pipeline_state.clouds] == [s for s, _ in clouds]
    blob_bytes = second._db.execute("SELECT length(state) FROM pipeline").fetchone()[0]
    new_bytes = sum(c.nbytes for _, c in clouds[n_first:]) + sum(s.nbytes for s in slots[n_first:])
    assert stored.meta["checkpoint_bytes"] == blob_bytes + new_bytes  # only the new clouds and their hit slots
    assert all(np.array_equal(a, b) for a, b in zip(stored.pipeline_state.cloud_slots, slots))
    # a checkpoint cut short after its cloud chunks (a kill -9): the stored one still loads as it was
    second._write_clouds(clouds + [(1e9, clouds[0][1])], chunk_bytes=1)
    second.close()
    again = ServiceState(folder).load()
    assert again.meta["checkpoint_clouds"] == len(clouds) and len(again.pipeline_state.clouds) == len(clouds)


def test_pipelined_scans_come_back_in_order_with_the_results_of_one_call_at_a_time():
    """``submit_scan``/``collect_scan`` with the next scan sent before the last result is taken, and other
    requests in between: the same results, in the same order, as an in-process pipeline fed one call at a time."""
    import numpy as np
    import pytest

    from service.process import PipelineProcess
    from sim.api import simulate_events
    from slam.pipeline import Pipeline
    from treeslam.config import load_config
    from treeslam.errors import ServiceError

    # the graph in the pipeline's own process: a scan's pose is then the graph's, not corrected as of a few frames back
    config = load_config(overrides={"slam": {"mode": "graph", "graph": {"own_process": False}}})
    events = list(simulate_events(site="young", duration=2.0, seed=1))
    reference = Pipeline(config)
    expected = [r for r in (reference.handle(kind, t, msg) for kind, t, msg in events) if r is not None]
    got, submitted, asked = [], 0, []
    with PipelineProcess(config) as pipeline:
        with pytest.raises(ServiceError):
            pipeline.collect_scan()  # nothing submitted
        for kind, t, msg in events:
            if kind != "scan":
                getattr(pipeline, f"handle_{kind}")(t, msg)
                continue
            pipeline.submit_scan(t, msg)
            submitted += 1
            if pipeline.scans_pending == 2:  # the next scan is in flight before the last result is taken
                got.append(pipeline.collect_scan())
            if submitted in (4, 9):  # a request behind a scan in flight: its reply is kept for collect_scan
                asked.append((submitted, pipeline.stats()["scans"]))
        while pipeline.scans_pending:
            got.append(pipeline.collect_scan())
    assert len(expected) == submitted >= 15
    assert asked == [(4, 4), (9, 9)]
    assert [r.stamp for r in got] == [r.stamp for r in expected]
    assert [r.status for r in got] == [r.status for r in expected]
    assert [sorted(t.tree_id for t in r.trees_changed) for r in got] == [sorted(t.tree_id for t in r.trees_changed) for r in expected]
    np.testing.assert_allclose([r.T_world_base for r in got], [r.T_world_base for r in expected], atol=1e-9)


def test_live_trees_run_in_the_background_on_the_map_as_it_was_when_asked():
    """icp mode: ``live_trees_start`` returns at once; the trees come back with a later scan, the same as
    ``live_trees`` finds on that map (the scans mapped meanwhile do not change them)."""
    import numpy as np

    from service.process import PipelineProcess, job_reports, live_trees, live_trees_start
    from sim.api import simulate_events
    from treeslam.config import load_config

    config = load_config(overrides={"slam": {"mode": "icp"}})
    events = list(simulate_events(site="young", duration=4.0, seed=1))
    half = len(events) // 2
    with PipelineProcess(config) as pipeline:
        for kind, t, msg in events[:half]:
            getattr(pipeline, f"handle_{kind}")(t, msg)
        expected, n_points = pipeline.run(live_trees, config, [])
        assert pipeline.run(live_trees_start, config, []) is True
        reports = []
        for kind, t, msg in events[half:]:
            getattr(pipeline, f"handle_{kind}")(t, msg)
            reports += pipeline.take_job_reports()
        assert pipeline.stats()["scans"] >= 35  # mapping went on meanwhile
        reports += pipeline.run(job_reports, "live_trees")  # the job may still run after the last scan
    assert len(expected) >= 3 and n_points > 0
    assert [(r["kind"], r["error"]) for r in reports] == [("live_trees", None)]
    found, points = reports[0]["value"]
    assert points == n_points
    np.testing.assert_array_equal([(t.tree_id, t.x, t.y, t.dbh_m) for t in found], [(t.tree_id, t.x, t.y, t.dbh_m) for t in expected])  # NaN == NaN
