"""From Zenoh callbacks (or a bag) to the pipeline: bounded hand-over queues and the one worker.

Callbacks only check the payload size and push an ``Envelope``; CDR decoding
runs on the worker thread. Lidar goes into a ring that drops the oldest scan
when full (live) or blocks the producer (bag replay), so a slow pipeline
costs whole scans, never a half-read one. IMU and odometry are never dropped:
their queue is unbounded but monitored (depth, high-water mark, a warning
above ``inertial_warn_depth``). Blocking a Zenoh callback would stall every
subscription of the session, and one hour of 200 Hz IMU plus 50 Hz odometry
is under 100 MB, so an unbounded queue is the safer choice; the worker only
falls behind on inertial data if it cannot keep up with the lidar anyway, and
then the ring drops scans first.

The worker feeds the pipeline in time order: before a scan it feeds every
IMU/odometry sample up to the scan's last point time (waiting up to
``sync_timeout_s`` for it while the inertial streams are live). Samples whose
stamp goes backwards or repeats are counted and skipped, as are undecodable,
wrong-type, oversized and empty messages; nothing raises out of the worker.
"""

from __future__ import annotations

import heapq
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from service.config import QueueConfig
from service.process import PipelineDied

log = logging.getLogger(__name__)

LATENCY_WINDOW = 2000
"""Scans kept for the per-stage latency figures in ``status`` (``scan_latency_ms``)."""

ROS_TYPES = {"lidar": "sensor_msgs/msg/PointCloud2", "imu": "sensor_msgs/msg/Imu", "odom": "nav_msgs/msg/Odometry"}
"""ROS 2 message type expected on each input."""
INERTIAL_LIVE_S = 1.0
"""A scan waits for IMU/odometry only if some arrived within this many seconds (wall clock)."""


@dataclass(frozen=True, slots=True)
class Envelope:
    """One input message as handed over: raw CDR bytes (live) or an already decoded object (replay)."""

    kind: str
    """``lidar``, ``imu`` or ``odom``."""
    received: float
    """Wall-clock arrival time (s, ``time.monotonic``)."""
    payload: bytes | None = None
    message: Any = None


class LatencyLog:
    """Recent per-scan stage durations (ms) with their median / p99 / max (``status`` ``scan_latency_ms``)."""

    def __init__(self, window: int = LATENCY_WINDOW):
        self._window = window
        self._lock = threading.Lock()
        self._stages: dict[str, deque[float]] = {}

    def add(self, stage: str, seconds: float) -> None:
        with self._lock:
            self._stages.setdefault(stage, deque(maxlen=self._window)).append(1e3 * float(seconds))

    def summary(self) -> dict[str, dict]:
        """``{stage: {n, median, p99, max}}`` in ms over the last ``window`` samples of each stage."""
        with self._lock:
            stages = {k: np.fromiter(v, float) for k, v in self._stages.items()}
        return {k: {"n": int(len(v)), "median": round(float(np.median(v)), 2), "p99": round(float(np.percentile(v, 99)), 2),
                    "max": round(float(v.max()), 2)} for k, v in stages.items() if len(v)}


class IngestQueues:
    """The lidar ring and the inertial queue, with counters; thread-safe, one condition for both."""

    def __init__(self, config: QueueConfig):
        self.config = config
        self._cond = threading.Condition()
        self._lidar: deque[Envelope] = deque()
        self._inertial: deque[Envelope] = deque()
        self._closed = False
        self.counters: Counter = Counter()
        self.inertial_high_water = 0
        self.last_inertial = -float("inf")
        self._arrivals: dict[str, deque[float]] = {k: deque(maxlen=512) for k in ROS_TYPES}

    def push(self, envelope: Envelope, block: bool = False, timeout: float | None = None) -> bool:
        """Queue one message; a full lidar ring drops its oldest scan (``block=False``) or waits (replay).

        Returns False only when the queues are closed (or a blocking put timed out).
        """
        with self._cond:
            if self._closed:
                self.counters[f"rejected_closed_{envelope.kind}"] += 1
                return False
            self.counters[f"received_{envelope.kind}"] += 1
            self._arrivals[envelope.kind].append(envelope.received)
            if envelope.kind == "lidar":
                if len(self._lidar) >= self.config.lidar_ring:
                    if block:
                        ok = self._cond.wait_for(lambda: len(self._lidar) < self.config.lidar_ring or self._closed, timeout)
                        if not ok or self._closed:
                            return False
                    else:
                        self._lidar.popleft()
                        self.counters["dropped_scans"] += 1
                self._lidar.append(envelope)
            else:
                self._inertial.append(envelope)
                self.last_inertial = envelope.received
                depth = len(self._inertial)
                if depth > self.inertial_high_water:
                    self.inertial_high_water = depth
                    if depth == self.config.inertial_warn_depth:
                        log.warning("IMU/odometry backlog reached %d messages: the worker is falling behind", depth)
            self._cond.notify_all()
            return True

    def reject(self, kind: str, reason: str) -> None:
        """Count a message refused before queueing (oversized, unknown key)."""
        with self._cond:
            self.counters[f"received_{kind}"] += 1
            self.counters[f"rejected_{reason}_{kind}"] += 1

    def take(self, timeout: float) -> tuple[list[Envelope], Envelope | None, bool]:
        """Wait up to ``timeout`` s for work: (all queued inertial, the oldest scan or None, closed)."""
        with self._cond:
            self._cond.wait_for(lambda: self._lidar or self._inertial or self._closed, timeout)
            inertial = list(self._inertial)
            self._inertial.clear()
            scan = self._lidar.popleft() if self._lidar else None
            if scan is not None:
                self._cond.notify_all()  # a blocked replay producer may continue
            return inertial, scan, self._closed and not self._lidar and not self._inertial and scan is None

    def lidar_waiting(self) -> bool:
        """True if a scan is queued."""
        with self._cond:
            return bool(self._lidar)

    def wait_inertial(self, timeout: float) -> list[Envelope]:
        """Wait up to ``timeout`` s for IMU/odometry and take what is queued."""
        with self._cond:
            self._cond.wait_for(lambda: self._inertial or self._closed, timeout)
            out = list(self._inertial)
            self._inertial.clear()
            return out

    def inertial_live(self) -> bool:
        """True while IMU/odometry keep arriving (so a scan should wait for its sweep to be covered)."""
        return time.monotonic() - self.last_inertial < INERTIAL_LIVE_S

    def close(self) -> None:
        """Refuse new input; the worker drains what is queued and stops."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def depths(self) -> dict[str, int]:
        """Current queue depths (messages)."""
        with self._cond:
            return {"lidar": len(self._lidar), "inertial": len(self._inertial), "inertial_high_water": self.inertial_high_water}

    def rates(self, window_s: float = 10.0) -> dict[str, float]:
        """Arrival rates (Hz) per input over the last ``window_s`` seconds."""
        now = time.monotonic()
        with self._cond:
            out = {}
            for kind, times in self._arrivals.items():
                recent = [t for t in times if now - t <= window_s]
                span = (recent[-1] - recent[0]) if len(recent) > 1 else 0.0
                out[kind] = round((len(recent) - 1) / span, 3) if span > 0 else 0.0
            return out


class Decoder:
    """CDR bytes -> typed objects through rosbags' ROS 2 typestore and ``slam.decode``."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        from slam.decode import imu_from_ros, odom_from_ros, scan_from_ros

        self.typestore = get_typestore(Stores.ROS2_HUMBLE)
        self._convert = {"lidar": scan_from_ros, "imu": imu_from_ros, "odom": odom_from_ros}

    def decode(self, envelope: Envelope):
        """(typed object, non-finite points dropped) of an envelope; raises on malformed CDR or the wrong type."""
        if envelope.message is not None:
            return envelope.message, 0
        ros = self.typestore.deserialize_cdr(envelope.payload, ROS_TYPES[envelope.kind])
        typed = self._convert[envelope.kind](ros)
        dropped = int(ros.width) * int(ros.height) - len(typed) if envelope.kind == "lidar" else 0
        return typed, dropped


class Worker:
    """The one thread that runs the pipeline: decode, order, validate, ``handle_*``, then ``on_scan``.

    ``on_scan(scan, result)`` is called after each handled scan (the service
    publishes and checkpoints there); ``on_idle()`` every loop turn (periodic
    checkpoints). Exceptions from either or from the pipeline are logged and
    counted, never raised. When the pipeline's process dies (``PipelineDied``)
    the step is abandoned, ``pipeline_errors_process_died`` counted and
    ``on_pipeline_died()`` called (the service starts a new one there).
    """

    def __init__(
        self,
        pipeline,
        queues: IngestQueues,
        on_scan: Callable[[Any, Any], None] | None = None,
        on_idle: Callable[[], None] | None = None,
        on_pipeline_died: Callable[[], None] | None = None,
    ):
        self.pipeline = pipeline
        self.queues = queues
        self.on_scan = on_scan
        self.on_idle = on_idle
        self.on_pipeline_died = on_pipeline_died
        self.decoder = Decoder()
        self.counters: Counter = Counter()
        self._pending: list[tuple[float, int, str, Any]] = []  # (stamp, n, kind, msg) inertial not yet fed
        self._n = 0
        self._last_fed: dict[str, float] = {}
        self._pending_last: dict[str, float] = {}
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.busy_s = 0.0
        self.latency = LatencyLog()
        """Per-scan stage durations: ``ring`` (queued), ``decode``, ``inertial_wait``, ``pipeline`` (sent to result
        back, the wait behind the scan before it included), ``child`` (the pipeline process's own time on it),
        ``on_scan`` (commit + publish), ``age`` (arrival to published)."""
        self._pipelined = hasattr(pipeline, "submit_scan")
        self._in_flight: deque = deque()  # (envelope, scan, stamp, t_sent) sent to the pipeline, not handed to on_scan yet

    def resume_after(self, stamp: float) -> None:
        """After a restore: scans stamped at or before ``stamp`` are already mapped (counted as duplicates)."""
        self._last_fed["lidar"] = float(stamp)

    # --- thread control -------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="treeslam-worker", daemon=True)
        self._thread.start()

    @property
    def running(self) -> bool:
        """True while the worker thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the worker to drain and stop (after ``queues.close()``); True if it stopped."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def run(self) -> None:
        """Loop until the queues are closed and drained.

        With a pipeline in its own process the worker prepares (decodes, orders, sends) the next scan while
        the child maps the one before; one scan stays in flight only while another waits in the ring, so a
        worker that keeps up publishes each result as soon as the child has it.
        """
        while True:
            inertial, scan_env, finished = self.queues.take(timeout=0.0 if self._in_flight else 0.1)
            start = time.perf_counter()
            try:
                self._accept_inertial(inertial)
                if scan_env is not None:
                    self._process_scan(scan_env)
                self._collect(keep=1 if self._pipelined and not finished and self.queues.lidar_waiting() else 0)
                if finished:
                    self._feed_inertial_until(float("inf"))
            except PipelineDied as exc:
                self.pipeline_died(exc)
            except Exception as exc:  # a bug of ours: keep the service alive, count and log it
                self.error = exc
                self.counters["worker_errors"] += 1
                log.exception("worker step failed")
            self.merge_deferred_errors()
            self.busy_s += time.perf_counter() - start
            if finished:
                break
            self._call(self.on_idle)

    # --- steps ----------------------------------------------------------
    def _call(self, fn, *args) -> None:
        if fn is None:
            return
        try:
            fn(*args)
        except PipelineDied as exc:
            self.pipeline_died(exc)
        except Exception:
            self.counters["callback_errors"] += 1
            log.exception("service callback failed")

    def merge_deferred_errors(self) -> None:
        """Count the IMU/odometry samples a pipeline process rejected after ``handle_*`` returned (deferred calls)."""
        take = getattr(self.pipeline, "take_deferred_errors", None)
        for kind, n in (take() if take is not None else {}).items():
            self.counters[f"pipeline_errors_{kind}"] += n
            self.counters[f"handled_{kind}"] -= n

    def pipeline_died(self, exc: PipelineDied) -> None:
        """Count a dead pipeline process and let the service start another (the scans in flight are lost)."""
        self._in_flight.clear()
        self.counters["pipeline_errors_process_died"] += 1
        log.error("%s; counted in status errors.pipeline_errors_process_died", exc)
        if self.on_pipeline_died is not None:
            try:
                self.on_pipeline_died()
            except Exception:
                self.counters["callback_errors"] += 1
                log.exception("restarting the pipeline failed")

    def _decode(self, envelope: Envelope):
        try:
            msg, nonfinite = self.decoder.decode(envelope)
        except Exception as exc:
            reason = "decode_error"
            self.counters[f"rejected_{reason}_{envelope.kind}"] += 1
            if self.counters[f"rejected_{reason}_{envelope.kind}"] <= 5:
                log.warning("rejected a %s message (malformed CDR or wrong type?): %s", envelope.kind, str(exc)[:200])
            return None
        if nonfinite:
            self.counters["scans_with_nan"] += 1
            self.counters["nan_points_dropped"] += nonfinite
        return msg

    def _accept_inertial(self, envelopes: list[Envelope]) -> None:
        for env in envelopes:
            msg = self._decode(env)
            if msg is None:
                continue
            stamp = float(msg.stamp)
            last = max(self._last_fed.get(env.kind, -float("inf")), self._pending_last.get(env.kind, -float("inf")))
            if stamp == last:
                self.counters[f"rejected_duplicate_{env.kind}"] += 1
                continue
            if stamp < self._last_fed.get(env.kind, -float("inf")):
                self.counters[f"rejected_backwards_{env.kind}"] += 1
                continue
            self._pending_last[env.kind] = max(stamp, self._pending_last.get(env.kind, -float("inf")))
            heapq.heappush(self._pending, (stamp, self._n, env.kind, msg))
            self._n += 1

    def _feed_inertial_until(self, t_end: float) -> None:
        handlers = {"imu": self.pipeline.handle_imu, "odom": self.pipeline.handle_odom}
        while self._pending and self._pending[0][0] <= t_end:
            stamp, _, kind, msg = heapq.heappop(self._pending)
            if stamp <= self._last_fed.get(kind, -float("inf")):
                self.counters[f"rejected_duplicate_{kind}" if stamp == self._last_fed[kind] else f"rejected_backwards_{kind}"] += 1
                continue
            self._last_fed[kind] = stamp
            try:
                handlers[kind](stamp, msg)
                self.counters[f"handled_{kind}"] += 1
            except PipelineDied:
                raise
            except Exception as exc:
                self.counters[f"pipeline_errors_{kind}"] += 1
                log.warning("pipeline rejected a %s sample at %.3f: %s", kind, stamp, exc)

    def _covered(self, t_end: float) -> bool:
        """True when every inertial stream seen so far has a sample at or after ``t_end``."""
        kinds = (set(self._pending_last) | set(self._last_fed)) & {"imu", "odom"}
        return all(max(self._pending_last.get(k, -1e300), self._last_fed.get(k, -1e300)) >= t_end for k in kinds)

    def _process_scan(self, envelope: Envelope) -> None:
        t_taken = time.monotonic()
        self.latency.add("ring", t_taken - envelope.received)
        scan = self._decode(envelope)
        t_decoded = time.monotonic()
        self.latency.add("decode", t_decoded - t_taken)
        if scan is None:
            return
        stamp = float(scan.stamp)
        last = self._last_fed.get("lidar", -float("inf"))
        if stamp <= last:
            self.counters["rejected_duplicate_lidar" if stamp == last else "rejected_backwards_lidar"] += 1
            return
        if len(scan) == 0:
            self.counters["rejected_empty_lidar"] += 1
            return
        t_end = scan.t_end
        deadline = time.monotonic() + self.queues.config.sync_timeout_s
        while not self._covered(t_end) and self.queues.inertial_live() and not self.queues.closed:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.counters["scans_without_full_inertial"] += 1
                break
            self._accept_inertial(self.queues.wait_inertial(remaining))
        self._feed_inertial_until(t_end)
        self._last_fed["lidar"] = stamp
        t_sent = time.monotonic()
        self.latency.add("inertial_wait", t_sent - t_decoded)
        if self._pipelined:  # sent now; its result is taken by _collect, while the worker prepares the next scan
            try:
                self.pipeline.submit_scan(stamp, scan)
            except PipelineDied:
                raise
            except Exception as exc:
                self._scan_failed(stamp, exc)
                return
        self._in_flight.append((envelope, scan, stamp, t_sent))

    def _scan_failed(self, stamp: float, exc: Exception) -> None:
        self.counters["pipeline_errors_lidar"] += 1
        log.warning("pipeline failed on the scan at %.3f: %s", stamp, exc)

    def _collect(self, keep: int = 0) -> None:
        """Hand the scans in flight to ``on_scan``, oldest first (waiting for their results), until ``keep`` are left."""
        while len(self._in_flight) > keep:
            envelope, scan, stamp, t_sent = self._in_flight.popleft()
            try:
                result = self.pipeline.collect_scan() if self._pipelined else self.pipeline.handle_scan(stamp, scan)
            except PipelineDied:
                raise
            except Exception as exc:
                self._scan_failed(stamp, exc)
                continue
            self._scan_done(envelope, scan, result, t_sent)

    def drain(self) -> None:
        """Take every result in flight (on the worker thread, before a call that must follow them: a checkpoint)."""
        self._collect(keep=0)

    def _scan_done(self, envelope: Envelope, scan, result, t_sent: float) -> None:
        t_result = time.monotonic()
        self.latency.add("pipeline", t_result - t_sent)
        child_s = getattr(self.pipeline, "last_scan_seconds", None)
        if child_s is not None:
            self.latency.add("child", child_s)
        # counted after the service has taken the result, so a status that shows the scan handled also shows its pose and stats
        self._call(self.on_scan, scan, result)
        self.counters["handled_lidar"] += 1
        t_done = time.monotonic()
        self.latency.add("on_scan", t_done - t_result)
        self.latency.add("age", t_done - envelope.received)
