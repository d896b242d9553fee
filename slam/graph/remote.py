"""The graph back end and the map stage in a process of their own, so the front end never waits on either.

A keyframe costs the ``GraphBackend`` about 60 ms (trunk detection, association, loop search, ISAM2), and
graph mode's map stage (the scan's 2 cm voxels into the coverage map, ``slam.localmap.cover_scan``) about
8 ms a scan (``bench/pipeline_perf.py``); the front end needs neither: its poses, local map and motion prior
are its own. ``RemoteBackend`` has the back end's methods and runs a ``GraphBackend`` and the coverage map
(``VoxelSet``) in a child interpreter (``treeslam.child``): ``add_imu`` / ``add_odom`` go with the next
frame; ``add_frame`` sends the frame (with ``map_cloud_base``, the scan's points within ``map_max_range``)
and returns at once; the child maps the cloud as ``Pipeline`` would in one process, gives the back end the
detection cloud, and sends the scan's new voxels back, which reach ``on_cloud`` in frame order. Every other
method waits for the frames in flight, then answers from the child; ``coverage`` (``RemoteCoverage``) is the
proxy of the coverage map. The child is given the very same calls in the very same order, so every result
that does not come from ``add_frame`` (``trajectory``, ``trees``, ``state``, ``smooth``, the clouds, their hit
counts, the final map and its DBH) is the one the back end and map stage give in one process, bit for bit.

What ``add_frame`` returns cannot wait for the child: its pose is the front end's, corrected by the latest
correction the child reported (its pose for the last frame it placed times that frame's front-end pose,
inverted; the first frame waits for its reply, which sets the graph's gravity-levelled frame), and its
``trees_changed`` are the trees the child changed in the frames it placed since. ``stats_so_far()`` answers
from the last reply too (the counters as of the last frame placed). Never more than ``MAX_FRAMES_IN_FLIGHT``
frames wait: past that ``add_frame`` waits for the oldest one.

The child's log records are re-logged here, under their own logger names.
A child that dies (a crash, the OOM killer) is logged once, and from then on the front end's poses are the
trajectory (what ``--mode icp`` gives) and ``Pipeline`` maps the next scans itself: the graph's trees, the
frames in flight and the hit counts are lost, but no cloud already sent back is, and ``finish()`` still
rebuilds the map and measures its trees. Only ``state`` / ``restore`` then raise ``BackendDied``.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import weakref
from collections import deque
from multiprocessing.reduction import ForkingPickler

import numpy as np

from slam.frame import Frame, FrameResult
from treeslam.child import exit_description, reap, run_child, spawn_child
from treeslam.errors import TreeslamError

log = logging.getLogger(__name__)

MAX_FRAMES_IN_FLIGHT = 30
"""Frames sent and not placed by the child yet, at most (3 s of scans at 10 Hz): bounds the memory the queue
holds and how far the returned poses' correction lags behind."""
DEFER_MAX = 512
"""IMU / odometry samples sent on their own once this many wait (no frame came for a while)."""
SEND_BUFFER_BYTES = 4 << 20
"""Our end's send buffer, asked for (the kernel caps it at ``net.core.wmem_max``, often 208 kB)."""

_FRAME, _CALL, _FEED = "frame", "call", "feed"
_ATTRIBUTE = "attribute"  # a call that reads an attribute of the back end
_LOST = object()  # what a call gives once the child is gone
_LET_GO = object()  # tells the sender thread to close the socket and end (the back end was collected)
_COVERAGE = "coverage."  # a call on the child's coverage map (``VoxelSet``)
_LOAD_COVERAGE = "load coverage"  # replace it with ``VoxelSet.from_state(state)`` and its clouds' slots
_CLOUD_HITS = "cloud hits"  # the hit counts of every cloud's points, in order (the slots never cross back)


class BackendDied(TreeslamError):
    """The graph back end's process is gone (killed, crashed): the graph is lost, the front end's map is not."""


class _ForwardRecords(logging.Handler):
    """The child's log records, kept (logger name, level, message) to go back with the next reply."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list[tuple[str, int, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.name, record.levelno, record.getMessage()))

    def take(self) -> list[tuple[str, int, str]]:
        out, self.records = self.records, []
        return out


def backend_main(fd: int, parent_pid: int) -> None:
    """The child: build the back end from the first message, answer until EOF, then exit at once."""
    run_child(fd, parent_pid, _serve)


def _serve(conn) -> None:
    try:
        config, extrinsics, log_level = conn.recv()
    except (EOFError, OSError):
        return
    records = _ForwardRecords()
    root = logging.getLogger()
    root.handlers[:] = [records]
    root.setLevel(log_level)
    from slam.graph.backend import GraphBackend
    from slam.localmap import VoxelSet, cover_scan

    backend = GraphBackend(config, extrinsics)
    coverage = VoxelSet(config.slam.map_voxel, revisit_s=config.slam.map_revisit_s)  # as ``Pipeline`` makes it
    cloud_slots: list[np.ndarray] = []  # the slots of every cloud sent back (and of a checkpoint's): their hits stay here
    while True:
        try:
            kind, calls, request = conn.recv()
        except (EOFError, OSError):
            return
        for name, sample in calls:  # add_imu / add_odom, in order (the graph back end counts what it rejects)
            try:
                getattr(backend, name)(sample)
            except Exception:  # logged (it comes back with the reply), never the loss of the frame after it
                log.exception("graph back end: %s failed on a sample", name)
        try:  # every request gets a reply, in order
            if kind == _FRAME:  # the map stage first, as ``Pipeline._map_scan`` does in one process
                cloud = slots = None
                if request.map_cloud_base is not None:
                    detection, cloud, slots = cover_scan(coverage, request.stamp, request.T_world_base, request.map_cloud_base)
                    request = dataclasses.replace(request, detection_cloud_base=detection, map_cloud_base=None)
                    if slots is not None:
                        cloud_slots.append(slots)
                value = (backend.add_frame(request), cloud, slots)
            elif kind == _CALL:
                method, args, kwargs = request
                if method == _LOAD_COVERAGE:
                    coverage, value = VoxelSet.from_state(args[0], revisit_s=config.slam.map_revisit_s), None
                    cloud_slots = list(args[1])
                elif method == _CLOUD_HITS:
                    value = coverage.hits(np.concatenate(cloud_slots)) if cloud_slots else np.zeros(0, np.uint8)
                elif method.startswith(_COVERAGE):
                    value = getattr(coverage, method[len(_COVERAGE):])
                    value = value(*args, **kwargs) if callable(value) else value
                else:
                    value = getattr(backend, args[0]) if method == _ATTRIBUTE else getattr(backend, method)(*args, **kwargs)
            else:
                value = None
            reply = ("ok", value)
        except Exception as exc:
            reply = ("err", exc)
        try:
            conn.send((*reply, backend.stats(), records.take()))
        except (EOFError, OSError):
            return
        except Exception as exc:  # an unpicklable value or exception
            conn.send(("err", TreeslamError(f"graph back end {kind}: the reply cannot cross the process boundary: {exc}"),
                       backend.stats(), records.take()))


def _send_pickled(outbox: queue.SimpleQueue, conn) -> None:
    """The sender thread: write each pickled message in order until ``None``, or ``_LET_GO`` (then close the socket
    too); a failed write ends it (the reads then see the child gone). It holds no reference to its
    ``RemoteBackend``, so a back end dropped without ``close()`` is collected, and its child sees EOF and exits."""
    while (message := outbox.get()) is not None:
        if message is _LET_GO:
            conn.close()
            return
        try:
            conn.send_bytes(message)
        except (EOFError, OSError, ValueError):
            return


class RemoteBackend:
    """A ``GraphBackend`` in a child process, with its methods (see the module docstring for what waits)."""

    def __init__(self, config, extrinsics=None) -> None:
        self._lock = threading.RLock()
        self._deferred: list[tuple[str, object]] = []
        self._fronts: deque[tuple[float, np.ndarray]] = deque()  # (stamp, front-end pose) of the frames in flight, oldest first
        self._kinds: deque[str] = deque()  # the kind of each request sent whose reply is not read yet, oldest first
        self._correction = np.eye(4)  # back-end pose x front-end pose^-1 of the last frame the child placed
        self._last_pose = np.eye(4)
        self._placed_any = False  # a frame's reply has set ``_correction``
        self._changed: dict[int, object] = {}  # tree id -> its latest record from frames placed, not handed out yet
        self._stats: dict = {}
        self._dead: str | None = None  # why the child is gone, once it is
        self._closed = False
        self._front_stamps: list[float] = []
        self._front_poses: list[np.ndarray] = []
        self.coverage = RemoteCoverage(self)
        """The child's coverage map (graph mode's ``VoxelSet``): frames that carry ``map_cloud_base`` are mapped there."""
        self.on_cloud = None
        """``on_cloud(stamp, cloud, slots)``: called, in frame order, with each frame's new voxels (base frame, float32)
        and their hit slots, as ``slam.localmap.cover_scan`` gives them (``Pipeline`` keeps them for the rebuild)."""
        self._process, self._conn = spawn_child("slam.graph.remote:backend_main", SEND_BUFFER_BYTES)
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sender = threading.Thread(target=_send_pickled, args=(self._outbox, self._conn), name="treeslam-backend-send", daemon=True)
        self._sender.start()
        # a back end dropped without close(): its sender thread ends and its socket closes, so the child exits
        weakref.finalize(self, self._outbox.put, _LET_GO)
        self._put((config, extrinsics, logging.getLogger().getEffectiveLevel()))
        log.info("graph back end process %d started", self._process.pid)

    def _put(self, message) -> None:
        """Pickle here, write on the sender thread: a socket takes about 200 kB at once (``net.core.wmem_max``),
        less than a frame, and a write that waits for the child to read would make the front end wait on it."""
        self._outbox.put(bytes(ForkingPickler.dumps(message)))


    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    # --- inputs -----------------------------------------------------------------------------------
    def add_imu(self, sample) -> None:
        self._defer("add_imu", sample)

    def add_odom(self, sample) -> None:
        self._defer("add_odom", sample)

    def _defer(self, name: str, sample) -> None:
        with self._lock:
            if self._dead is not None:
                return
            self._deferred.append((name, sample))
            if len(self._deferred) >= DEFER_MAX:
                self._send(_FEED, None)

    def add_frame(self, frame: Frame) -> FrameResult:
        """Send the frame; its pose corrected by the child's latest correction, and the trees changed since."""
        with self._lock:
            T_front = np.asarray(frame.T_world_base, float)
            stamp = float(frame.stamp)
            placed = np.all(np.isfinite(T_front)) and (not self._front_stamps or stamp > self._front_stamps[-1])
            if placed:
                self._front_stamps.append(stamp)  # what the trajectory falls back to if the child dies
                self._front_poses.append(T_front)
            if self._dead is None:
                self._send(_FRAME, frame)
                self._fronts.append((stamp, T_front))
                # the first frame's reply sets the graph's frame (levelled on gravity): wait for it, so that no
                # scan reports a pose in the front end's frame; after it, wait only when too many are in flight
                self._read(wait=len(self._fronts) > MAX_FRAMES_IN_FLIGHT or not self._placed_any)
            if placed:
                self._last_pose = self._correction @ T_front
            changed, self._changed = list(self._changed.values()), {}
            return FrameResult(T_world_base=self._last_pose.copy(), is_keyframe=False, trees_changed=changed)

    def settle(self) -> None:
        """Wait for the replies of every frame sent (their clouds reach ``on_cloud``)."""
        with self._lock:
            self._read(drain=True)

    @property
    def frames_pending(self) -> int:
        """Frames sent that the child has not placed yet (as far as its replies read so far tell)."""
        with self._lock:
            return len(self._fronts)

    @property
    def died(self) -> str | None:
        """Why the child is gone (its exit), or None while it serves."""
        return self._dead

    # --- the wire -------------------------------------------------------------------------------
    def _send(self, kind: str, request) -> None:
        """Queue one request with the deferred samples (under ``_lock``; the child is alive)."""
        calls, self._deferred = self._deferred, []
        self._put((kind, calls, request))
        if kind != _CALL:  # a call's reply is read by ``_call`` itself
            self._kinds.append(kind)

    def _read(self, wait: bool = False, drain: bool = False) -> None:
        """Read the replies that came (``wait``: at least one; ``drain``: all that are due) and raise the first error."""
        while self._kinds and self._dead is None and (drain or wait or self._conn.poll()):
            reply = self._receive()
            if reply is None:
                return
            tag, value = reply
            kind = self._kinds.popleft()
            wait = False
            if kind == _FRAME:
                stamp, T_front = self._fronts.popleft()
                if tag == "ok":
                    result, cloud, slots = value
                    if cloud is not None and self.on_cloud is not None:
                        self.on_cloud(stamp, cloud, slots)
                    if np.all(np.isfinite(T_front)):
                        self._correction = np.asarray(result.T_world_base, float) @ np.linalg.inv(T_front)
                        self._placed_any = True
                    for tree in result.trees_changed:
                        self._changed[tree.tree_id] = tree
            if tag == "err":
                raise value

    def _receive(self):
        """One reply: (tag, value), or None when the child is gone; keeps its stats and re-logs its records."""
        try:
            tag, value, stats, records = self._conn.recv()
        except (EOFError, OSError):
            self._died()
            return None
        self._stats = stats
        for name, level, message in records:
            logging.getLogger(name).log(level, "%s", message)
        return tag, value

    def _call(self, method: str, *args, **kwargs):
        """Wait for every frame in flight, then ``method(*args, **kwargs)`` in the child; its value, or
        ``_LOST`` when the child is gone."""
        with self._lock:
            if self._dead is not None:
                return _LOST
            self._send(_CALL, (method, args, kwargs))
            self._read(drain=True)
            reply = self._receive() if self._dead is None else None
            if reply is None:
                return _LOST
            tag, value = reply
            if tag == "err":
                raise value
            return value

    def _died(self) -> None:
        """The child is gone: from here on the front end's poses are the trajectory (as ``--mode icp``)."""
        code = reap(self._process, 2.0)
        self._dead = f"the graph back end's process {self._process.pid} died ({exit_description(code)})"
        self._outbox.put(None)
        self._conn.close()
        self._fronts.clear()
        self._kinds.clear()
        log.error("%s: its graph and trees are lost; the trajectory is the front end's from here on (as --mode icp), "
                  "and the map and its DBH are still made", self._dead)

    def close(self, timeout: float = 10.0) -> None:
        """Close the socket (the child exits on EOF) and reap the child; answers come from the front end after."""
        with self._lock:
            if self._dead is None:
                self._dead, self._closed = "the graph back end was closed", True
                self._outbox.put(None)
                self._sender.join(timeout)
                self._conn.close()
                reap(self._process, timeout)

    # --- the back end's other methods: each waits for the frames in flight -----------------------------------
    def stats(self) -> dict:
        """The child's counters after every frame sent; ``graph_backend_died`` once it is gone."""
        with self._lock:
            self._read(drain=True)
            return self._stats_read()

    def stats_so_far(self) -> dict:
        """``stats`` as of the last frame the child placed, without waiting for the frames in flight."""
        with self._lock:
            self._read()
            return self._stats_read()

    def _stats_read(self) -> dict:
        out = dict(self._stats)
        if self._dead is not None and not self._closed:
            out["graph_backend_died"] = 1
        return out

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Every frame's stamp (N,) and optimised pose (N,4,4); the front end's poses once the child is gone."""
        out = self._call("trajectory")
        if out is _LOST:
            if not self._front_stamps:
                return np.zeros(0), np.zeros((0, 4, 4))
            return np.asarray(self._front_stamps), np.stack(self._front_poses)
        return out

    def keyframes(self, live: bool = False):
        out = self._call("keyframes", live=live)
        return (np.zeros(0), np.zeros((0, 4, 4))) if out is _LOST else out

    def trees(self):
        out = self._call("trees")
        return [] if out is _LOST else out

    def skipped_factors(self) -> dict:
        out = self._call("skipped_factors")
        return {} if out is _LOST else out

    def icp_scale(self) -> float:
        out = self._call("icp_scale")
        return 1.0 if out is _LOST else out

    def smooth(self) -> bool:
        return self._call("smooth") is True

    def state(self):
        """The child's ``GraphState``; raises ``BackendDied`` once it is gone (a checkpoint cannot hold a lost graph)."""
        out = self._call("state")
        if out is _LOST:
            raise BackendDied(f"{self._dead}: no graph to checkpoint")
        return out

    def restore(self, state) -> None:
        if self._call("restore", state) is _LOST:
            raise BackendDied(f"{self._dead}: cannot restore a checkpoint into it")

    @property
    def update_seconds(self) -> list[float]:
        """Per keyframe: the ISAM2 update(s) and reading the estimate back, seconds (the child's)."""
        out = self._call(_ATTRIBUTE, "update_seconds")
        return [] if out is _LOST else out

    @property
    def keyframe_seconds(self) -> list[float]:
        """Per keyframe: all its work in the child, seconds."""
        out = self._call(_ATTRIBUTE, "keyframe_seconds")
        return [] if out is _LOST else out


class RemoteCoverage:
    """The coverage map in the back end's process: the ``VoxelSet`` calls ``Pipeline`` makes, each a round trip
    after the frames in flight. Once the child is gone they raise ``BackendDied`` (``Pipeline`` then maps here)."""

    def __init__(self, backend: RemoteBackend) -> None:
        self._backend = backend

    def _call(self, method: str, *args):
        out = self._backend._call(method, *args)
        if out is _LOST:
            raise BackendDied(f"{self._backend.died}: its coverage map is lost")
        return out

    def hits(self, slots: np.ndarray) -> np.ndarray:
        return self._call(_COVERAGE + "hits", slots)

    def set_hits(self, slots: np.ndarray, hits: np.ndarray) -> None:
        self._call(_COVERAGE + "set_hits", slots, hits)

    def state(self) -> dict:
        return self._call(_COVERAGE + "state")

    def load_state(self, state: dict, cloud_slots: list[np.ndarray] | None = None) -> None:
        """Replace the child's coverage map with ``VoxelSet.from_state(state)`` (a checkpoint's) and the slots of the
        clouds it holds (``cloud_hits`` answers for them, then for every cloud the child sends back after)."""
        self._call(_LOAD_COVERAGE, state, list(cloud_slots or []))

    def cloud_hits(self) -> np.ndarray:
        """The hit counts (uint8) of every cloud's points, the clouds in order: ``hits`` of their slots joined,
        without the slots (4 bytes a point) crossing to the child."""
        return self._call(_CLOUD_HITS)

    def __len__(self) -> int:
        return self._call(_COVERAGE + "__len__")

    @property
    def nbytes(self) -> int:
        return self._call(_COVERAGE + "nbytes")
