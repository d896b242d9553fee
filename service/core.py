"""The transport-free service core: queues, the worker, the tree store, state and status.

Live data (``service.node``) and bag replay (``service.replay``) both push
``Envelope``s into ``ServiceCore.queues``; the same worker runs the same
pipeline handlers, and the same ``_on_scan`` commits and hands tree and pose
updates to listeners (the Zenoh publisher when serving).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace
from typing import Callable, Protocol

import numpy as np

from service.ingest import IngestQueues, Worker
from service.process import PipelineDied, checkpoint_to, live_trees, live_trees_start, run_on
from service.state import ServiceState
from service.trees import TreeStore
from slam.types import TreeRecord
from treeslam import __version__
from treeslam.geometry import quat_from_se3

log = logging.getLogger(__name__)

POSE_SCHEMA = "treeslam.pose/1"
STATUS_SCHEMA = "treeslam.status/1"
RESUME_GAP_WARN_S = 3.0
"""A resumed pipeline whose first scan comes more than this many seconds after its checkpoint logs a warning: the
front end bridges the lost inputs by the wheel odometry's pose change (``MotionPrior.scan_motion``), which is as good
as the odometry over that gap (``docs/service.md``, "Crash-safe state")."""


def _pipeline_summary(stats: dict) -> dict:
    """The headline counters of ``Pipeline.stats()`` (None where the mode has no such thing)."""
    skipped = [int(v) for k, v in stats.items() if k.startswith("skipped_factor")]
    landmarks = stats.get("landmarks_confirmed", stats.get("landmarks"))
    return {
        "landmarks": None if landmarks is None else int(landmarks),
        "loop_closures": None if "loop_closures" not in stats else int(stats["loop_closures"]),
        "skipped_factors": sum(skipped) if skipped else (0 if "keyframes" in stats and "frames" in stats else None),
        "keyframes": None if "keyframes" not in stats else int(stats["keyframes"]),
        "fallbacks": None if "fallbacks" not in stats else int(stats["fallbacks"]),
    }


class Listener(Protocol):
    """Receives every committed update (the Zenoh node publishes them)."""

    def on_trees(self, payloads: list[dict]) -> None: ...
    def on_pose(self, payload: dict) -> None: ...


def pose_payload(stamp: float, T_world_base: np.ndarray, status: str, reason: str, seq: int) -> dict:
    """The JSON object published on ``<prefix>/pose`` (``docs/schema/pose.json``)."""
    T = np.asarray(T_world_base, float)
    qx, qy, qz, qw = (float(v) for v in quat_from_se3(T))
    return {
        "schema": POSE_SCHEMA,
        "stamp": float(stamp),
        "x": float(T[0, 3]),
        "y": float(T[1, 3]),
        "z": float(T[2, 3]),
        "qx": qx,
        "qy": qy,
        "qz": qz,
        "qw": qw,
        "status": str(status),
        "reason": str(reason),
        "seq": int(seq),
    }


def _record(payload: dict, id_shift: int = 0) -> TreeRecord:
    """A tree payload back into a ``TreeRecord`` (null numbers become NaN)."""
    nan = float("nan")
    return TreeRecord(
        tree_id=int(payload["id"]) + id_shift,
        x=float(payload["x"]),
        y=float(payload["y"]),
        z_ground=nan if payload["z_ground"] is None else float(payload["z_ground"]),
        dbh_m=nan if payload["dbh_m"] is None else float(payload["dbh_m"]),
        dbh_sigma_m=nan if payload["dbh_sigma_m"] is None else float(payload["dbh_sigma_m"]),
        status=str(payload["status"]),
        n_observations=int(payload["n_observations"]),
        updated_at=float(payload["updated_at"]),
    )


def _changed(old: dict | None, new: TreeRecord, tol_m: float = 1e-3) -> bool:
    """True if ``new`` differs from the published payload by more than ``tol_m`` or in status."""
    if old is None or old["status"] != new.status:
        return True
    pairs = [(old["x"], new.x), (old["y"], new.y), (old["dbh_m"], new.dbh_m)]
    for a, b in pairs:
        if (a is None) != (not np.isfinite(b)) or (a is not None and abs(a - b) > tol_m):
            return True
    return False


class ServiceCore:
    """Everything the service does except Zenoh. ``start()``, push envelopes, ``stop()``.

    With ``state_dir`` (``treeslam serve`` passes ``service.state.dir``) the tree list is restored at start (queries answer it
    at once), each scan's tree updates are committed before listeners see
    them, and the pipeline is checkpointed every ``checkpoint_interval_s``
    when it offers ``state()``/``restore()``.
    """

    def __init__(self, config, pipeline, state_dir: str | None = None):
        self.config = config
        self.service = config.service
        self.pipeline = pipeline
        self.queues = IngestQueues(self.service.queues)
        self.store = TreeStore()
        self.listeners: list[Listener] = []
        self.started_at = time.monotonic()
        self.pose_seq = 0
        self.last_pose: dict | None = None
        self.pipeline_stats: dict = {}
        self.id_offset = 0
        self.resumed = False
        self._last_checkpoint = time.monotonic()
        self._last_live_trees = time.monotonic()
        self._scans_since_live_trees = 0
        self._live_trees_cost = 0.0
        self._can_checkpoint = True
        self._last_stamp = 0.0
        self._scans_since_checkpoint = 0
        self._lock = threading.Lock()
        self._resumed_at: float | None = None  # the checkpoint stamp (s) until the first scan after a restore
        self._background_jobs = hasattr(pipeline, "take_job_reports")  # a pipeline process: checkpoints and live trees run beside the scans
        self._checkpoint_pending = False
        self._live_trees_pending = False
        self.checkpoint_errors = 0
        self.state = ServiceState(state_dir) if state_dir else None
        if self.state is not None:
            self._restore()
        self.worker = Worker(pipeline, self.queues, on_scan=self._on_scan, on_idle=self._maybe_checkpoint,
                             on_pipeline_died=self._pipeline_died)
        if self.resumed:
            self.worker.resume_after(self._last_stamp)  # scans the checkpoint already holds are duplicates

    # --- restart ----------------------------------------------------------
    def _restore(self) -> None:
        stored = self.state.load()
        self.store.load(stored.trees)
        self._restore_pipeline(stored)
        self.pose_seq = int(stored.meta.get("pose_seq", 0))
        log.info("state: %d stored trees, pipeline %s, id offset %d", len(stored.trees), "resumed" if self.resumed else "fresh", self.id_offset)

    def _restore_pipeline(self, stored) -> None:
        """Resume the pipeline from the stored checkpoint, or shift a fresh one's tree ids past every published one."""
        max_id = max(self.store.snapshot().payloads, default=-1)
        restored = False
        if stored.pipeline_state is not None and hasattr(self.pipeline, "restore"):
            try:
                self.pipeline.restore(stored.pipeline_state)
                restored = True
            except Exception as exc:
                log.warning("could not restore the pipeline checkpoint (%s); mapping starts afresh", exc)
        if restored:
            self.id_offset = int(stored.meta.get("id_offset", 0))
            self._last_stamp = float(stored.meta.get("checkpoint_stamp", 0.0))
            self._resumed_at = self._last_stamp
        else:
            # a fresh pipeline numbers trees from 0 again: shift its ids past every stored one
            self.id_offset = max_id + 1
        self.resumed = restored

    def _pipeline_died(self) -> None:
        """The worker's pipeline process died: start a new one from the last checkpoint (published trees stay served)."""
        respawn = getattr(self.pipeline, "respawn", None)
        if respawn is None:
            return
        respawn()
        self._checkpoint_pending = self._live_trees_pending = False  # the dead child's jobs died with it (a checkpoint is rolled back)
        if self.state is not None:
            self._restore_pipeline(self.state.load())
        else:
            self.id_offset = max(self.store.snapshot().payloads, default=-1) + 1
            self.resumed = False
        log.warning("pipeline process restarted (%s, tree id offset %d)", "from the last checkpoint" if self.resumed else "fresh map", self.id_offset)

    # --- worker hooks -----------------------------------------------------
    def _records(self, records: list[TreeRecord]) -> list[TreeRecord]:
        if not self.id_offset:
            return list(records)
        return [replace(r, tree_id=r.tree_id + self.id_offset) for r in records]

    def publish_trees(self, records: list[TreeRecord]) -> list[dict]:
        """Apply tree records to the store, commit them, then hand them to listeners."""
        payloads = self.store.apply(self._records(records))
        if self.state is not None:
            self.state.commit_scan(payloads, self._meta())
        for listener in self.listeners:
            listener.on_trees(payloads)
        return payloads

    def _meta(self) -> dict:
        return {"seq": self.store.seq, "id_offset": self.id_offset, "last_stamp": self._last_stamp, "pose_seq": self.pose_seq}

    def _on_scan(self, scan, result) -> None:
        if self._resumed_at is not None:  # the first scan mapped after a restore: how much input the crash lost
            gap = float(result.stamp) - self._resumed_at
            log.log(logging.WARNING if gap > RESUME_GAP_WARN_S else logging.INFO,
                    "first scan after the restore: %.1f s after the checkpoint (pose %s)", gap, result.status)
            self._resumed_at = None
        self._last_stamp = float(result.stamp)
        self._scans_since_checkpoint += 1
        self.pose_seq += 1
        pose = pose_payload(result.stamp, result.T_world_base, result.status, result.reason, self.pose_seq)
        self.last_pose = pose
        scan_stats = getattr(self.pipeline, "scan_stats", None)  # as of this scan, even with the next one in flight
        self.pipeline_stats = dict(scan_stats() if scan_stats is not None else self.pipeline.stats(wait=False))
        self._scans_since_live_trees += 1
        self._take_job_reports()
        changed = list(result.trees_changed)
        if changed:
            self.publish_trees(changed)
        elif self._live_trees_due():
            self.refresh_trees_from_map()
        for listener in self.listeners:
            listener.on_pose(pose)

    def _live_trees_due(self) -> bool:
        """icp mode with someone listening: the interval has passed since the last refresh ended.

        The wait is at least 4x the last refresh's duration, so tree estimation never takes more
        than a fifth of the worker's time however large the map grows.
        """
        interval = self.service.live_trees_interval_s
        if not interval or not self.listeners or self.config.slam.mode == "graph" or not self._scans_since_live_trees or self._live_trees_pending:
            return False
        return time.monotonic() - self._last_live_trees >= max(interval, 4.0 * self._live_trees_cost)

    def refresh_trees_from_map(self) -> list[dict]:
        """icp mode: DBH on the map so far; publish new or changed trees (ids kept by nearest stem).

        A pipeline in its own process runs it as a background job on a copy of its map (``live_trees_start``:
        seconds of DBH on a large map would stall the scans); the trees are published when its report
        comes back with a later scan, and this returns []. An in-process pipeline: here and now.
        """
        current = self._published_records()
        self._scans_since_live_trees = 0
        if self._background_jobs:
            self._live_trees_pending = bool(run_on(self.pipeline, live_trees_start, self.config, current))
            return []
        start = time.monotonic()
        found = run_on(self.pipeline, live_trees, self.config, current)
        return self._live_trees_done(found, time.monotonic() - start)

    def _published_records(self) -> list[TreeRecord]:
        """The published trees as ``TreeRecord`` with the pipeline's own ids (the id offset taken off)."""
        return [_record(p, -self.id_offset) for p in self.store.snapshot().payloads.values()]

    def _changed_records(self, trees: list[TreeRecord]) -> list[TreeRecord]:
        """The trees (pipeline ids) that are new or differ from what was published (``_changed``)."""
        published = self.store.snapshot().payloads
        return [t for t in trees if _changed(published.get(t.tree_id + self.id_offset), t)]

    def _take_job_reports(self) -> None:
        """Act on the pipeline process's background jobs that finished (checkpoints, live trees)."""
        for report in self.pipeline.take_job_reports() if self._background_jobs else []:
            if report["kind"] == "checkpoint":
                self._checkpoint_done(report)
            elif report["error"] is not None:
                self._live_trees_pending = False
                log.warning("live trees failed: %s", report["error"])
            else:
                self._live_trees_done(report["value"], report["seconds"])

    def _live_trees_done(self, found_and_points, seconds: float) -> list[dict]:
        """Publish the trees a live-tree run found that are new or changed; the next waits 4x ``seconds``."""
        self._live_trees_pending = False
        self._last_live_trees = time.monotonic()
        self._live_trees_cost = seconds
        found, n_points = found_and_points
        if not n_points:
            return []
        found = [replace(t, updated_at=self._last_stamp) for t in found]
        changed = self._changed_records(found)
        log.info("live trees: %d on the map (%d points), %d changed", len(found), n_points, len(changed))
        return self.publish_trees(changed)

    def publish_final_trees(self, trees: list[TreeRecord]) -> list[TreeRecord]:
        """The ``MapResult`` trees of a finished run: ids matched to the published ones by nearest stem
        (graph mode already keeps landmark ids), published where they changed; returns them with the
        ids the service published (what ``trees.csv`` must show too)."""
        from slam.trees import keep_landmark_ids

        current = self._published_records()
        trees = list(trees)
        if self.config.slam.mode != "graph" and current and trees:
            trees = keep_landmark_ids(trees, current)
        self.publish_trees(self._changed_records(trees))
        return self._records(trees)

    def _maybe_checkpoint(self, force: bool = False) -> None:
        """Every ``checkpoint_interval_s`` (and at ``stop``): checkpoint the pipeline into the state file.

        A pipeline in its own process writes the checkpoint itself, on a thread of its own
        (``service.process.checkpoint_to``): the worker only sends the request, the map clouds never
        cross the socket, and the scans go on while it is written; its report comes back with a later
        scan. An in-process pipeline (and the last checkpoint at ``stop``) writes before returning.
        """
        if self.state is None:
            return
        self._take_job_reports()
        # at least 10x the last checkpoint's duration apart: checkpoints never take over 10% of the time
        interval = max(self.service.state.checkpoint_interval_s, 10.0 * (self.state.last_checkpoint_s or 0.0))
        due = time.monotonic() - self._last_checkpoint >= interval and not self._checkpoint_pending
        if not (force or (due and self._scans_since_checkpoint)):
            return
        self.worker.drain()  # the checkpoint holds every scan sent: their results (and _last_stamp) come first
        self._last_checkpoint = time.monotonic()
        self._scans_since_checkpoint = 0
        self.state.commit_scan([], self._meta())  # the counters that go with this checkpoint
        if not (self._can_checkpoint and hasattr(self.pipeline, "state")):
            return
        wait = force or not self._background_jobs  # else written by the pipeline's process beside the scans
        try:
            report = run_on(self.pipeline, checkpoint_to, str(self.state.folder), self._last_stamp, {"id_offset": self.id_offset}, wait)
        except PipelineDied:
            raise
        except Exception as exc:  # e.g. a back end without state(): keep the trees, say so once
            self._can_checkpoint = False
            log.warning("the pipeline cannot checkpoint (%s): a restart will map afresh (published trees are kept)", exc)
            return
        if wait:
            self._checkpoint_done(report)
        else:
            self._checkpoint_pending = bool(report)

    def _checkpoint_done(self, report: dict) -> None:
        """A checkpoint written (a ``BackgroundJobs`` report): its duration in ``status``, or its error logged and counted."""
        self._checkpoint_pending = False
        if report["error"] is not None:
            self.checkpoint_errors += 1
            log.warning("a checkpoint failed: %s (the last checkpoint stays whole)", report["error"])
            return
        if self.state is not None:
            self.state.last_checkpoint_s = report["seconds"]
            self.state.last_checkpoint_stamp = report["value"]["stamp"]
        log.info("checkpoint at %.3f took %.1f ms", report["value"]["stamp"], report["seconds"] * 1e3)

    # --- lifecycle --------------------------------------------------------
    def start(self) -> None:
        """Start the worker thread."""
        self.started_at = time.monotonic()
        self.worker.start()

    def stop(self, timeout: float = 30.0) -> bool:
        """Refuse new input, drain the queues, checkpoint and close the state; True if drained in time."""
        self.queues.close()
        drained = self.worker.join(timeout)
        if self.state is not None:
            try:
                if drained:
                    try:
                        self._maybe_checkpoint(force=True)
                    except PipelineDied as exc:  # the trees are committed; the map since the last checkpoint is lost
                        self.worker.pipeline_died(exc)
            finally:
                self.state.close()
                self.state = None
        return drained

    # --- status -----------------------------------------------------------
    def _process_status(self) -> dict | None:
        """The pipeline's child process (None when the pipeline runs in this process)."""
        if not hasattr(self.pipeline, "respawn"):
            return None
        return {"pid": self.pipeline.pid, "alive": self.pipeline.alive, "deaths": self.pipeline.deaths, "last_exitcode": self.pipeline.last_exitcode}

    def status(self) -> dict:
        """The ``<prefix>/status`` payload (``docs/schema/status.json``)."""
        if not self.worker.running:  # else the worker merges them after each step (its counters are its own)
            self.worker.merge_deferred_errors()
        counters = dict(self.queues.counters)
        counters.update(self.worker.counters)
        stats = dict(self.pipeline_stats)
        rejected = {k[len("rejected_"):]: int(v) for k, v in counters.items() if k.startswith("rejected_")}
        state = None
        if self.state is not None:
            state = {
                "path": str(self.state.path),
                "last_checkpoint_ms": None if self.state.last_checkpoint_s is None else round(self.state.last_checkpoint_s * 1e3, 3),
                "last_checkpoint_stamp": self.state.last_checkpoint_stamp,
                "checkpoint_errors": self.checkpoint_errors,
                "last_commit_ms": None if self.state.last_commit_s is None else round(self.state.last_commit_s * 1e3, 3),
                "resumed": self.resumed,
            }
        return {
            "schema": STATUS_SCHEMA,
            "version": __version__,
            "prefix": self.service.key_prefix,
            "uptime_s": round(time.monotonic() - self.started_at, 3),
            "rates_hz": self.queues.rates(),
            "queues": self.queues.depths(),
            "received": {k: int(counters.get(f"received_{k}", 0)) for k in ("lidar", "imu", "odom")},
            "handled": {k: int(counters.get(f"handled_{k}", 0)) for k in ("lidar", "imu", "odom")},
            "dropped_scans": int(counters.get("dropped_scans", 0)),
            "rejected": rejected,
            "errors": {k: int(v) for k, v in counters.items() if k.startswith(("pipeline_errors_", "callback_errors", "worker_errors"))},
            "scans_without_full_inertial": int(counters.get("scans_without_full_inertial", 0)),
            "nan_points_dropped": int(counters.get("nan_points_dropped", 0)),
            "trees": len(self.store.snapshot()),
            "tree_seq": self.store.seq,
            "worker_busy_s": round(self.worker.busy_s, 3),
            "scan_latency_ms": self.worker.latency.summary(),
            **_pipeline_summary(stats),
            "pipeline": {k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))},
            "state": state,
            "pipeline_process": self._process_status(),
            "last_pose": self.last_pose,
        }
