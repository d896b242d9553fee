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
        # mapping went on in the new child: at most the scan in flight and those queued were lost
        handled = status["handled"]["lidar"]
        assert handled >= n_scans - 1 - config.service.queues.lidar_ring - 1 and handled > handled_before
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
    from service.process import PipelineProcess, state_since
    from slam.types import ImuSample
    from treeslam.config import load_config

    import numpy as np

    with PipelineProcess(load_config()) as pipeline:
        pipeline.handle_imu(1.0, None)  # not an ImuSample: raises in the child, after this call returned
        pipeline.handle_imu(1.01, ImuSample(1.01, np.zeros(3), np.array([0.0, 0.0, 9.81])))
        stats = pipeline.stats()  # sends both first
        assert pipeline.take_deferred_errors() == {"imu": 1}
        assert stats["imu"] >= 1 and pipeline.take_deferred_errors() == {}  # the good sample reached the pipeline
        # a checkpoint carries only the clouds that are not stored yet (none here: an empty map)
        assert pipeline.run(state_since, []).clouds.stamps == []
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

    config = load_config(overrides={"slam": {"mode": "graph"}})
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
