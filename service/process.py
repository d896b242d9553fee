"""The pipeline in its own process, so the service's Zenoh callbacks never wait on it.

small_gicp's Python binding and the deskew hold the GIL for tens of ms per
call, which stalls every query callback of the process
(``bench/service_gil.py``). ``PipelineProcess`` runs the ``Pipeline`` in a
child interpreter started with ``subprocess`` (fork+exec, as
``multiprocessing``'s spawn does: never a bare fork of a process with a Zenoh
session open) and offers its methods (``handle_*``, ``trees``, ``stats``,
``state``, ``restore``, ``map_points``, ``finish``) as a proxy: each call is
one request over a socket pair, and waiting for the reply releases the GIL.

Heavy results stay in the child where they can: ``run(fn, ...)`` calls a
module-level ``fn(pipeline, ...)`` there (the icp live-tree DBH runs on the
child's map, only the trees come back), and ``checkpoint_to`` makes the child
write its own checkpoints into the state file, on a thread of its own
(``BackgroundJobs``): the map clouds never cross the socket.

The child exits when its socket closes (the parent died or closed it), or
within a second of its parent's death while busy (it polls ``os.getppid()``).
A child that dies makes every call raise ``PipelineDied``; ``respawn()``
starts a fresh one.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import threading
import time
from collections import Counter, deque
from multiprocessing.connection import Connection

from treeslam.child import exit_description, reap, run_child, spawn_child
from treeslam.errors import ServiceError

log = logging.getLogger(__name__)

_OK, _ERR, _PROGRESS = "ok", "err", "progress"
DEFER_MAX = 512
"""Deferred IMU/odometry calls sent on their own once this many wait (no scan came for a while)."""
SOCKET_BUFFER_BYTES = 4 << 20
"""Send buffer of the service's end of the socket: a scan (about 1.4 MB pickled) is queued at once while the
child still maps the one before it (``submit_scan``), instead of waiting for the child to read it."""


class PipelineDied(ServiceError):
    """The pipeline's child process is gone (killed, crashed); its map since the last checkpoint is lost."""


def child_main(fd: int, parent_pid: int) -> None:
    """The child: build the pipeline from the first message, answer requests until EOF, then exit at once."""
    run_child(fd, parent_pid, _serve)


def _serve(conn: Connection) -> None:
    """Answer (deferred inertial calls, method, args, kwargs, progress) requests until EOF (the parent drains on
    SIGINT/SIGTERM, then closes the socket)."""
    from slam.pipeline import Pipeline  # the heavy imports, while the parent goes on until its first request

    try:
        config, extrinsics, anchor = conn.recv()
    except (EOFError, OSError):
        return
    pipeline = Pipeline(config, extrinsics, anchor=anchor)
    while True:
        try:
            batch, method, args, kwargs, progress = conn.recv()
        except (EOFError, OSError):
            return
        except Exception as exc:  # a request that does not unpickle here (e.g. a function of the caller's __main__)
            conn.send((_ERR, ServiceError(f"the pipeline process cannot read the request: {exc}"), []))
            continue
        errors = []
        for name, t, msg in batch:  # deferred handle_imu / handle_odom calls, in order
            try:
                getattr(pipeline, name)(t, msg)
            except Exception as exc:
                errors.append((name[len("handle_"):], float(t), str(exc)[:200]))
        try:
            if progress:
                kwargs = {**kwargs, "on_progress": lambda i, n: conn.send((_PROGRESS, (i, n), []))}
            if method is None:
                result = None
            elif method == "run":
                fn, *args = args
                result = fn(pipeline, *args, **kwargs)
            else:
                result = getattr(pipeline, method)(*args, **kwargs)
            reply = (_OK, result)
        except Exception as exc:
            reply = (_ERR, exc)
        try:
            conn.send((*reply, errors))
        except (EOFError, OSError):
            return
        except Exception as exc:  # an unpicklable result or exception
            conn.send((_ERR, ServiceError(f"pipeline.{method}: the reply cannot cross the process boundary: {exc}"), errors))


class PipelineProcess:
    """A ``Pipeline`` in a child process, with the same methods (each a blocking request).

    The child is a fresh interpreter (``subprocess``, fork+exec: nothing of the parent's Zenoh session or
    threads is inherited), and unlike ``multiprocessing``'s spawn it does not re-import the caller's
    ``__main__``, so scripts need no ``if __name__ == "__main__"`` guard. Requests and replies are pickled
    over a socket pair (``multiprocessing.connection.Connection``).
    """

    def __init__(self, config, extrinsics=None, anchor=None):
        self._spec = (config, extrinsics, anchor)
        self.config = config
        self.deaths = 0
        """How many children died (killed or crashed) while in use."""
        self.last_exitcode: int | None = None
        self._lock = threading.Lock()
        self._process: subprocess.Popen | None = None
        self._deferred: list[tuple[str, float, object]] = []  # handle_imu/odom calls not sent yet
        self._stats: dict | None = None  # the child's stats() as of its last reply, while nothing changed since
        self._errors_lock = threading.Lock()
        self._deferred_errors: Counter = Counter()
        self._job_reports: list[dict] = []
        self._in_flight = 0  # scans sent (submit_scan) whose replies were not read yet
        self._ready: deque = deque()  # scan replies read (by a call that had to wait behind them), not collected yet
        self._scan_stats: dict = {}
        self.last_scan_seconds: float | None = None
        """How long the child took on the scan ``collect_scan`` returned last (s)."""
        self._conn = None
        self._start()

    # --- lifecycle --------------------------------------------------------
    def _start(self) -> None:
        self._process, self._conn = spawn_child("service.process:child_main", SOCKET_BUFFER_BYTES)
        self._conn.send(self._spec)
        log.info("pipeline process %d started", self._process.pid)

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.poll() is None

    def respawn(self) -> None:
        """Replace a dead child with a fresh pipeline (the caller restores a checkpoint into it)."""
        with self._lock:
            self._shutdown(timeout=1.0)
            self._stats = None
            self._start()

    def close(self, timeout: float = 10.0) -> None:
        """Close the socket (the child exits on EOF) and reap the child."""
        with self._lock:
            self._shutdown(timeout)

    def _shutdown(self, timeout: float) -> None:
        self._in_flight = 0
        self._ready.clear()
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._process is not None:
            reap(self._process, timeout)
            self._process = None

    def __enter__(self) -> "PipelineProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- requests ---------------------------------------------------------
    def _send(self, method: str | None, args, kwargs, progress: bool) -> None:
        """Send the deferred inertial calls and one request (under ``_lock``)."""
        if self._conn is None:
            self._deferred.clear()
            raise PipelineDied("the pipeline process is closed")
        batch, self._deferred = self._deferred, []
        self._stats = None  # any request may change what stats() says
        try:
            self._conn.send((batch, method, args, kwargs, progress))
        except (EOFError, OSError) as exc:
            self._died(method or "handle_imu/odom", exc)

    def _recv(self, method: str | None, on_progress=None):
        """The next reply (under ``_lock``), progress reports on the way."""
        try:
            while True:
                tag, value, errors = self._conn.recv()
                if tag != _PROGRESS:
                    return tag, value, errors
                on_progress(*value)
        except (EOFError, OSError) as exc:
            self._died(method or "handle_imu/odom", exc)

    def _call(self, method: str | None, *args, on_progress=None, **kwargs):
        """Send the deferred inertial calls and one request; wait for its reply (progress reports on the way).

        The replies of scans still in flight (``submit_scan``) come first: they are kept, in order, for
        ``collect_scan``."""
        with self._lock:
            while self._in_flight:
                self._ready.append(self._recv("handle_scan"))
                self._in_flight -= 1
            self._send(method, args, kwargs, on_progress is not None)
            tag, value, errors = self._recv(method, on_progress)
        return self._reply(tag, value, errors)

    def _reply(self, tag, value, errors):
        """Count the deferred samples the child rejected; the value, or raise the child's exception."""
        if errors:
            with self._errors_lock:
                for kind, t, message in errors:
                    self._deferred_errors[kind] += 1
                    log.warning("pipeline rejected a %s sample at %.3f: %s", kind, t, message)
        if tag == _ERR:
            raise value
        return value

    def _defer(self, name: str, t: float, msg) -> None:
        """IMU/odometry go with the next request (one round trip per scan, not per sample)."""
        with self._lock:
            self._deferred.append((name, t, msg))
            self._stats = None
            full = len(self._deferred) >= DEFER_MAX
        if full:
            self._call(None)

    def take_deferred_errors(self) -> Counter:
        """Deferred ``handle_imu``/``handle_odom`` calls that raised in the child since the last call, by input."""
        with self._errors_lock:
            out, self._deferred_errors = self._deferred_errors, Counter()
        return out

    def _died(self, method: str, exc: BaseException) -> None:
        process = self._process
        self._in_flight = 0  # the scans it was mapping are lost with it
        self._ready.clear()
        reap(process, 2.0)  # alive but its socket broke: it cannot be used any more
        self.last_exitcode = process.returncode
        self.deaths += 1
        self._conn.close()
        self._conn = None
        how = exit_description(process.returncode)
        log.error("the pipeline process %d died during %s (%s): its map since the last checkpoint is lost", process.pid, method, how)
        raise PipelineDied(f"the pipeline process {process.pid} died during {method} ({how})") from exc

    def run(self, fn, *args, **kwargs):
        """``fn(pipeline, *args, **kwargs)`` in the child (``fn`` a module-level function); its result."""
        return self._call("run", fn, *args, **kwargs)

    def handle(self, kind, t, msg):
        return self._call("handle", kind, t, msg)

    def handle_imu(self, t, msg) -> None:
        """Deferred: sent with the next request; an error is counted in ``take_deferred_errors``."""
        self._defer("handle_imu", t, msg)

    def handle_odom(self, t, msg) -> None:
        """Deferred, as ``handle_imu``."""
        self._defer("handle_odom", t, msg)

    def handle_scan(self, t, msg):
        """One round trip: the scan goes over, its ``ScanResult`` and the pipeline's ``stats()`` after it come back."""
        self.submit_scan(t, msg)
        return self.collect_scan()

    def submit_scan(self, t, msg) -> None:
        """Send a scan without waiting: the caller prepares the next one while the child maps this one, and
        takes the results in order with ``collect_scan``. Any other call first reads the replies in flight."""
        with self._lock:
            self._send("run", (scan_and_stats, t, msg), {}, False)
            self._in_flight += 1

    @property
    def scans_pending(self) -> int:
        """Scans submitted whose results ``collect_scan`` has not returned yet."""
        return self._in_flight + len(self._ready)

    def collect_scan(self):
        """The ``ScanResult`` of the oldest scan submitted and not collected (waits for it); the pipeline's
        ``stats()`` after that scan is then ``scan_stats()``. A scan the pipeline failed on raises its error."""
        with self._lock:
            if self._ready:
                tag, value, errors = self._ready.popleft()
            elif self._in_flight:
                tag, value, errors = self._recv("handle_scan")
                self._in_flight -= 1
            else:
                raise ServiceError("collect_scan: no scan was submitted")
        value = self._reply(tag, value, errors)
        result, stats, reports, self.last_scan_seconds = value
        with self._lock:
            self._scan_stats = stats
            if not self._deferred and not self.scans_pending:
                self._stats = stats
            self._job_reports.extend(reports)
        return result

    def scan_stats(self) -> dict:
        """The pipeline's ``stats()`` as it was right after the scan ``collect_scan`` returned last (no round trip)."""
        with self._lock:
            return dict(self._scan_stats)

    def take_job_reports(self) -> list[dict]:
        """The child's background jobs (``checkpoint_to``, ``live_trees_start``) reported done with the scans since the last call."""
        with self._lock:
            out, self._job_reports = self._job_reports, []
        return out

    def trees(self):
        return self._call("trees")

    def stats(self) -> dict:
        """The child's counters; those that came back with the last scan when nothing was sent since (no round trip)."""
        with self._lock:
            cached = self._stats
        return dict(cached) if cached is not None else self._call("stats")

    def state(self):
        """The whole ``PipelineState`` (every cloud crosses the socket: the service uses ``checkpoint_to``)."""
        return self._call("state")

    def restore(self, state) -> None:
        return self._call("restore", state)

    def map_points(self, *args, **kwargs):
        return self._call("map_points", *args, **kwargs)

    def finish(self, on_progress=None, **kwargs):
        """``Pipeline.finish`` in the child; the map points (about 12 bytes a point: 95 MB for a 60 s mature
        drive) come back through a temporary ``.npy`` file, memory-mapped here, instead of the socket."""
        import shutil
        import tempfile

        import numpy as np

        folder = tempfile.mkdtemp(prefix="treeslam-map-")
        try:
            path = os.path.join(folder, "map_points.npy")
            result = self._call("run", finish_to_file, path, on_progress=on_progress, **kwargs)
            return dataclasses.replace(result, map_points=np.load(path, mmap_mode="r"))  # stays mapped once unlinked
        finally:
            shutil.rmtree(folder, ignore_errors=True)


def finish_to_file(pipeline, path: str, **kwargs):
    """``pipeline.finish(**kwargs)`` with its map points saved to ``path`` (``.npy``) and left out of the result."""
    import numpy as np

    result = pipeline.finish(**kwargs)
    np.save(path, np.ascontiguousarray(result.map_points, np.float32))
    return dataclasses.replace(result, map_points=np.zeros((0, 3), np.float32))


def scan_and_stats(pipeline, t, msg):
    """``pipeline.handle_scan(t, msg)``, ``pipeline.stats()`` after it, the background jobs finished since the
    last scan, and the seconds this took (what the service needs per scan)."""
    start = time.perf_counter()
    result = pipeline.handle_scan(t, msg)
    return result, pipeline.stats(wait=False), _JOBS.reports(), time.perf_counter() - start


class BackgroundJobs:
    """Work of the pipeline's process that runs on threads of its own while the scans go on being mapped
    (a checkpoint write, icp mode's live-tree DBH), one of each kind at a time; the reports
    (``{kind, value, seconds, error}``) go back to the service with the next scans (``scan_and_stats``).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._threads: dict[str, threading.Thread] = {}
        self._reports: list[dict] = []

    def busy(self, kind: str) -> bool:
        thread = self._threads.get(kind)
        return thread is not None and thread.is_alive()

    def join(self, kind: str) -> None:
        """Wait for the job of that kind in progress, if any."""
        thread = self._threads.get(kind)
        if thread is not None:
            thread.join()

    @staticmethod
    def run_now(kind: str, fn, *args) -> dict:
        """``fn(*args)`` in this thread; its report (an exception is reported, not raised)."""
        start = time.perf_counter()
        try:
            value, error = fn(*args), None
        except Exception as exc:
            value, error = None, f"{type(exc).__name__}: {exc}"[:300]
        return {"kind": kind, "value": value, "seconds": time.perf_counter() - start, "error": error}

    def start(self, kind: str, fn, *args) -> bool:
        """Run ``fn(*args)`` on a thread; False (and nothing started) while one of that kind still runs."""
        if self.busy(kind):
            return False

        def run() -> None:
            report = self.run_now(kind, fn, *args)
            with self._lock:
                self._reports.append(report)

        self._threads[kind] = threading.Thread(target=run, name=f"treeslam-{kind}", daemon=True)
        self._threads[kind].start()
        return True

    def reports(self) -> list[dict]:
        """The jobs finished since the last call."""
        with self._lock:
            out, self._reports = self._reports, []
        return out


_JOBS = BackgroundJobs()
"""The background jobs of this process (the pipeline's child, or the service for an in-process pipeline)."""
_STATE_FILES: dict = {}
"""folder -> ``ServiceState``: this process's own connection to a state file, for its checkpoints."""


def _write_checkpoint(folder: str, pickled, stamp: float, meta: dict) -> dict:
    """Write a ``PickledState`` through this process's connection to the state file; the report's value."""
    from service.state import ServiceState

    if folder not in _STATE_FILES:
        _STATE_FILES[folder] = ServiceState(folder)
    _STATE_FILES[folder].checkpoint(pickled, stamp, meta)
    return {"stamp": stamp}


def checkpoint_to(pipeline, folder: str, stamp: float, meta: dict, wait: bool = False):
    """Checkpoint ``pipeline`` into the state file in ``folder``, written by this process.

    ``Pipeline.state()`` is taken and pickled now, between two scans (about 15 ms for a 6 s young-site
    drive, its map clouds left out: they are never changed once made); the SQLite writes, most of the
    cost, run on a background job while the next scans are mapped, so the clouds never cross the socket.
    Returns True once started (the report comes back with a later scan), False while the last one is
    still being written; ``wait``: written here, after any write in progress, and its report returned.
    """
    from service.state import pickle_state

    if wait:
        _JOBS.join("checkpoint")
    elif _JOBS.busy("checkpoint"):
        return False
    pickled = pickle_state(pipeline.state())
    if wait:
        return _JOBS.run_now("checkpoint", _write_checkpoint, folder, pickled, stamp, meta)
    return _JOBS.start("checkpoint", _write_checkpoint, folder, pickled, stamp, meta)


def job_reports(pipeline, wait_for: str | None = None) -> list[dict]:
    """The background jobs finished and not reported yet (after the job ``wait_for``, if one runs, is done):
    what a caller that sends no more scans asks for."""
    if wait_for is not None:
        _JOBS.join(wait_for)
    return _JOBS.reports()


def _trees_on_points(points, config, landmarks):
    from slam.trees import trees_on_map

    if not len(points):
        return [], 0
    found = trees_on_map(points, config, landmarks=landmarks)
    if isinstance(found, tuple):  # (TreeRecords, the DBH library's estimates)
        found = found[0]
    return list(found), len(points)


def live_trees(pipeline, config, landmarks):
    """icp mode: the DBH library's trees on the pipeline's map so far, and the map's size (points)."""
    return _trees_on_points(pipeline.map_points(), config, landmarks)


def live_trees_start(pipeline, config, landmarks) -> bool:
    """``live_trees`` as a background job on a copy of the map taken now (its report, kind ``live_trees``,
    comes back with a later scan); False while the last one still runs."""
    if _JOBS.busy("live_trees"):
        return False
    return _JOBS.start("live_trees", _trees_on_points, pipeline.map_points(), config, landmarks)


def run_on(pipeline, fn, *args):
    """``fn(pipeline, *args)`` where the pipeline lives: in its child process, or here for an in-process one."""
    run = getattr(pipeline, "run", None)
    return run(fn, *args) if run is not None else fn(pipeline, *args)
