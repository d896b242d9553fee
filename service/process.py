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
child's map, only the trees come back), and ``state_since`` returns only the
per-scan map clouds the state file does not hold yet (``CloudTail``).

The child exits when its socket closes (the parent died or closed it), or
within a second of its parent's death while busy (it polls ``os.getppid()``).
A child that dies makes every call raise ``PipelineDied``; ``respawn()``
starts a fresh one.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
from collections import Counter
from multiprocessing.connection import Connection

from treeslam.errors import ServiceError

log = logging.getLogger(__name__)

_OK, _ERR, _PROGRESS = "ok", "err", "progress"
DEFER_MAX = 512
"""Deferred IMU/odometry calls sent on their own once this many wait (no scan came for a while)."""


class PipelineDied(ServiceError):
    """The pipeline's child process is gone (killed, crashed); its map since the last checkpoint is lost."""


def _die_with_parent(parent_pid: int) -> None:
    """Exit when the parent is gone, even in the middle of a call (a thread polls the parent pid every second).

    Not ``PR_SET_PDEATHSIG``: it fires when the *thread* that started the child ends, and the service
    restarts a dead child from its worker thread.
    """
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            threading.Event().wait(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="treeslam-parent-watch", daemon=True).start()


_CHILD_CODE = "import sys, json; sys.path[:0] = json.loads(sys.argv[1]); from service.process import child_main; child_main(int(sys.argv[2]), int(sys.argv[3]))"
"""What the child interpreter runs (``sys.argv``: the parent's ``sys.path``, the socket fd, the parent pid)."""


def child_main(fd: int, parent_pid: int) -> None:
    """The child: build the pipeline from the first message, answer requests until EOF, then exit at once
    (``os._exit``: tearing down a map of many GB is wasted time; the child has nothing to save)."""
    try:
        _serve(fd, parent_pid)
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def _serve(fd: int, parent_pid: int) -> None:
    """Answer (deferred inertial calls, method, args, kwargs, progress) requests until EOF."""
    from multiprocessing.connection import Connection

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent drains on SIGINT/SIGTERM, then closes the socket
    _die_with_parent(parent_pid)
    conn = Connection(fd)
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
        self._conn = None
        self._start()

    # --- lifecycle --------------------------------------------------------
    def _start(self) -> None:
        ours, theirs = socket.socketpair()  # both non-inheritable: only ``theirs`` is passed, by number
        try:
            process = subprocess.Popen(
                [sys.executable, "-c", _CHILD_CODE, json.dumps(sys.path), str(theirs.fileno()), str(os.getpid())],
                pass_fds=[theirs.fileno()],
            )
        finally:
            theirs.close()  # only the child holds its end: it sees EOF when we close ours or die
        self._process, self._conn = process, Connection(ours.detach())
        self._conn.send(self._spec)
        log.info("pipeline process %d started", process.pid)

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
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._process is not None:
            try:
                self._process.wait(timeout)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(timeout)
            self._process = None

    def __enter__(self) -> "PipelineProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- requests ---------------------------------------------------------
    def _call(self, method: str | None, *args, on_progress=None, **kwargs):
        """Send the deferred inertial calls and one request; wait for its reply (progress reports on the way)."""
        with self._lock:
            if self._conn is None:
                self._deferred.clear()
                raise PipelineDied("the pipeline process is closed")
            batch, self._deferred = self._deferred, []
            self._stats = None  # any request may change what stats() says
            try:
                self._conn.send((batch, method, args, kwargs, on_progress is not None))
                while True:
                    tag, value, errors = self._conn.recv()
                    if tag != _PROGRESS:
                        break
                    on_progress(*value)
            except (EOFError, OSError) as exc:
                self._died(method or "handle_imu/odom", exc)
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
        try:
            process.wait(2.0)
        except subprocess.TimeoutExpired:  # alive but its socket broke: it cannot be used any more
            process.kill()
            process.wait(2.0)
        self.last_exitcode = process.returncode
        self.deaths += 1
        self._conn.close()
        self._conn = None
        how = f"killed by signal {-process.returncode}" if process.returncode < 0 else f"exit code {process.returncode}"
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
        result, stats = self._call("run", scan_and_stats, t, msg)
        with self._lock:
            if not self._deferred:
                self._stats = stats
        return result

    def trees(self):
        return self._call("trees")

    def stats(self) -> dict:
        """The child's counters; those that came back with the last scan when nothing was sent since (no round trip)."""
        with self._lock:
            cached = self._stats
        return dict(cached) if cached is not None else self._call("stats")

    def state(self):
        """The whole ``PipelineState`` (every cloud crosses the socket: the service uses ``state_since``)."""
        return self._call("state")

    def restore(self, state) -> None:
        return self._call("restore", state)

    def map_points(self, *args, **kwargs):
        return self._call("map_points", *args, **kwargs)

    def finish(self, on_progress=None, **kwargs):
        return self._call("finish", on_progress=on_progress, **kwargs)


def scan_and_stats(pipeline, t, msg):
    """``pipeline.handle_scan(t, msg)`` and ``pipeline.stats()`` after it (what the service needs per scan)."""
    return pipeline.handle_scan(t, msg), pipeline.stats()


def state_since(pipeline, stored_stamps: list[float]):
    """``pipeline.state()`` with its per-scan clouds as a ``CloudTail`` that leaves out those already stored.

    ``stored_stamps`` are the stamps of the clouds the state file holds; when they are a prefix of the
    pipeline's, only the rest is carried (what crosses the socket and is written follows what is new).
    """
    import dataclasses

    from service.state import CloudTail

    state = pipeline.state()
    clouds = getattr(state, "clouds", None)
    if not isinstance(clouds, list):
        return state
    stamps = [float(s) for s, _ in clouds]
    start = len(stored_stamps) if stamps[: len(stored_stamps)] == list(stored_stamps) else 0
    return dataclasses.replace(state, clouds=CloudTail(stamps, start, clouds[start:]))


def live_trees(pipeline, config, landmarks):
    """icp mode: the DBH library's trees on the pipeline's map so far, and the map's size (points)."""
    from slam.trees import trees_on_map

    points = pipeline.map_points()
    if not len(points):
        return [], 0
    found = trees_on_map(points, config, landmarks=landmarks)
    if isinstance(found, tuple):  # (TreeRecords, the DBH library's estimates)
        found = found[0]
    return list(found), len(points)


def run_on(pipeline, fn, *args):
    """``fn(pipeline, *args)`` where the pipeline lives: in its child process, or here for an in-process one."""
    run = getattr(pipeline, "run", None)
    return run(fn, *args) if run is not None else fn(pipeline, *args)
