"""Crash-safe service state: one SQLite file in WAL mode, one transaction per write.

Two kinds of write:
  * ``commit_scan``: the trees a scan changed, the pose and the tree ``seq``,
    committed *before* they are published, so a tree a subscriber has seen is
    always on disk (a ``kill -9`` can lose no published tree);
  * ``checkpoint``: the pipeline's resumable state (``Pipeline.state()``,
    pickled) every ``checkpoint_interval_s``; a crash costs at most the scans
    since the last checkpoint, which a restart re-maps from then on. Its
    per-scan clouds (``PipelineState.clouds``, graph mode, append-only) go to
    their own table, each written once (in transactions of ``CLOUD_CHUNK_BYTES``) with its points' hit slots
    (``PipelineState.cloud_slots``) beside it,
    so a checkpoint's cost follows what is new since the last one rather than
    the length of the drive. The pipeline's own process writes the checkpoints
    (``service.process.checkpoint_to``) through its own connection; the
    service writes the tree commits.

SQLite with ``synchronous=FULL`` makes each commit atomic and durable: a
process killed mid-transaction leaves the previous commit intact.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from treeslam.errors import ServiceError

STATE_FILE = "state.sqlite"
SCHEMA_VERSION = 1
CLOUD_CHUNK_BYTES = 4 << 20
"""A checkpoint writes its new map clouds in transactions of about this many bytes, so a tree commit
(``commit_scan``, on the scan path) never waits for a whole checkpoint's write, only for one chunk."""


@dataclass
class StoredState:
    """What a restart finds on disk."""

    trees: list[dict] = field(default_factory=list)
    """Published tree payloads (the latest of each id)."""
    pipeline_state: object | None = None
    """The last ``Pipeline.state()`` checkpoint, or None."""
    meta: dict = field(default_factory=dict)
    """``seq``, ``id_offset``, ``last_stamp``, ``checkpoint_stamp``, ``scans``..."""


@dataclass(frozen=True)
class PickledState:
    """A pipeline state pickled without its per-scan clouds, which a checkpoint stores in their own table."""

    blob: bytes
    clouds: list | None
    """``(stamp, (N,3) array)`` pairs, or None when the state has no ``clouds`` list."""
    slots: list | None = None
    """Per cloud its points' hit slots ((N,) array, ``PipelineState.cloud_slots``), or None when the state has none."""


def pickle_state(pipeline_state: object) -> PickledState:
    """Pickle a pipeline state; its per-scan clouds (``PipelineState.clouds``, a list) and their hit slots
    (``cloud_slots``, when it has one per cloud) are left out and kept apart."""
    clouds = getattr(pipeline_state, "clouds", None) if dataclasses.is_dataclass(pipeline_state) else None
    slots = getattr(pipeline_state, "cloud_slots", None) if isinstance(clouds, list) else None
    if not isinstance(slots, list) or len(slots) != len(clouds):
        slots = None
    if isinstance(clouds, list):
        pipeline_state = dataclasses.replace(pipeline_state, clouds=[], **({} if slots is None else {"cloud_slots": []}))
    else:
        clouds = None
    return PickledState(pickle.dumps(pipeline_state, protocol=pickle.HIGHEST_PROTOCOL), clouds, slots)


class ServiceState:
    """The state file of one service (thread-safe: the worker writes, status reads)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self.path = self.folder / STATE_FILE
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(
                """
                CREATE TABLE IF NOT EXISTS trees (id INTEGER PRIMARY KEY, seq INTEGER NOT NULL, payload TEXT NOT NULL);
                CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
                CREATE TABLE IF NOT EXISTS pipeline (slot INTEGER PRIMARY KEY CHECK (slot = 0), stamp REAL, state BLOB NOT NULL);
                CREATE TABLE IF NOT EXISTS clouds (idx INTEGER PRIMARY KEY, stamp REAL NOT NULL, dtype TEXT NOT NULL, data BLOB NOT NULL,
                                                   slots_dtype TEXT, slots BLOB);
                """
            )
            if "slots" not in [r[1] for r in self._db.execute("PRAGMA table_info(clouds)")]:  # a file from before the hit slots
                self._db.executescript("ALTER TABLE clouds ADD COLUMN slots_dtype TEXT; ALTER TABLE clouds ADD COLUMN slots BLOB;")
            row = self._db.execute("SELECT value FROM meta WHERE key = 'checkpoint_clouds'").fetchone()
            n_clouds = json.loads(row[0]) if row is not None else None
            # only the clouds of the last checkpoint: rows past it are left over from a checkpoint cut short
            self._cloud_stamps = [] if not n_clouds else [
                r[0] for r in self._db.execute("SELECT stamp FROM clouds WHERE idx < ? ORDER BY idx", (n_clouds,))]
        except (OSError, sqlite3.Error) as exc:
            raise ServiceError(f"cannot open the state file in {folder}: {exc}") from None
        self._lock = threading.Lock()
        self.last_checkpoint_s: float | None = None
        self.last_checkpoint_stamp: float | None = None
        """Duration (s) and scan stamp of the last checkpoint written (by this process or the pipeline's)."""
        self.last_commit_s: float | None = None

    def _transaction(self, statements: list[tuple[str, tuple | list]]) -> float:
        start = time.perf_counter()
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                for sql, args in statements:
                    if isinstance(args, list):
                        self._db.executemany(sql, args)
                    else:
                        self._db.execute(sql, args)
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                self._db.execute("ROLLBACK")
                raise ServiceError(f"state file {self.path}: write failed: {exc}") from None
        return time.perf_counter() - start

    def commit_scan(self, tree_payloads: list[dict], meta: dict) -> float:
        """Store changed trees and counters in one transaction; returns its duration (s)."""
        statements: list[tuple[str, tuple | list]] = []
        if tree_payloads:
            rows = [(p["id"], p["seq"], json.dumps(p, separators=(",", ":"))) for p in tree_payloads]
            statements.append(("INSERT OR REPLACE INTO trees (id, seq, payload) VALUES (?, ?, ?)", rows))
        statements.append(("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()]))
        self.last_commit_s = self._transaction(statements)
        return self.last_commit_s

    @property
    def cloud_stamps(self) -> list[float]:
        """Stamps of the per-scan clouds of the last checkpoint this connection wrote or found (s)."""
        return list(self._cloud_stamps)

    def _cloud_rows(self, clouds: list, slots: list | None = None) -> tuple[list[tuple], list[float], bool]:
        """The rows that bring the clouds table to ``clouds`` ((stamp, (N,3) array) pairs, with ``slots`` their hit slots
        or None): only the new ones when the stored ones are its prefix (the pipeline appends), else all of them
        (``reset``: the table must be cleared first); and the stamps of every cloud the table then holds."""
        stamps = [float(stamp) for stamp, _ in clouds]
        n = len(self._cloud_stamps)
        reset = n > len(stamps) or stamps[:n] != self._cloud_stamps  # another pipeline (a fresh map): start over
        if reset:
            n = 0
        rows = [(i, stamps[i], np.asarray(cloud).dtype.str, cloud, None if slots is None else np.asarray(slots[i]))
                for i, (_, cloud) in enumerate(clouds[n:], n)]
        return rows, stamps, reset

    def _write_clouds(self, clouds: list, chunk_bytes: int, slots: list | None = None) -> tuple[int, list[float]]:
        """Append the new clouds in transactions of about ``chunk_bytes`` each (rows past the stored checkpoint's
        ``checkpoint_clouds`` are ignored by ``load``, so a write cut short leaves the last checkpoint whole).
        Returns the bytes written and the stamps of all clouds."""
        rows, stamps, reset = self._cloud_rows(clouds, slots)
        if reset:  # the stored checkpoint belongs to another map: drop it with its clouds, in one transaction
            self._transaction([("DELETE FROM clouds", ()), ("DELETE FROM pipeline", ()),
                               ("DELETE FROM meta WHERE key IN ('checkpoint_clouds', 'checkpoint_stamp')", ())])
            self._cloud_stamps = []
        written, chunk, size = 0, [], 0
        for i, (idx, stamp, dtype, cloud, cloud_slots) in enumerate(rows):
            data = np.ascontiguousarray(cloud).tobytes()
            slot_data = None if cloud_slots is None else np.ascontiguousarray(cloud_slots).tobytes()
            chunk.append((idx, stamp, dtype, data, None if cloud_slots is None else cloud_slots.dtype.str, slot_data))
            size += len(data) + len(slot_data or b"")
            if size >= chunk_bytes or i == len(rows) - 1:
                self._transaction([("INSERT OR REPLACE INTO clouds (idx, stamp, dtype, data, slots_dtype, slots) VALUES (?, ?, ?, ?, ?, ?)", chunk)])
                written += size
                chunk, size = [], 0
        return written, stamps

    def checkpoint(self, pipeline_state: object, stamp: float, meta: dict, chunk_bytes: int = CLOUD_CHUNK_BYTES) -> float:
        """Store the pipeline's resumable state (pickled, its clouds incrementally) and ``meta``; returns seconds.

        The new clouds go first, in transactions of about ``chunk_bytes``; then the pickled state and the
        counters in one last transaction, which is what makes the checkpoint (``checkpoint_clouds`` says how
        many clouds it holds). ``pipeline_state`` may come pickled already (a ``PickledState``: the pipeline's
        process pickles it between scans and hands the writing to a thread, ``service.process.checkpoint_to``).
        """
        start = time.perf_counter()
        pickled = pipeline_state if isinstance(pipeline_state, PickledState) else pickle_state(pipeline_state)
        blob, clouds = pickled.blob, pickled.clouds
        cloud_bytes, stamps = self._write_clouds(clouds, chunk_bytes, pickled.slots) if clouds is not None else (0, None)
        meta = {**meta, "checkpoint_stamp": stamp, "checkpoint_bytes": len(blob) + cloud_bytes,
                "checkpoint_clouds": None if stamps is None else len(stamps)}
        self._transaction([
            ("INSERT OR REPLACE INTO pipeline (slot, stamp, state) VALUES (0, ?, ?)", (stamp, blob)),
            ("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()]),
        ])
        if stamps is not None:
            self._cloud_stamps = stamps
        self.last_checkpoint_s = time.perf_counter() - start
        return self.last_checkpoint_s

    def load(self) -> StoredState:
        """Everything stored; a pipeline blob that no longer unpickles is ignored (the trees still load)."""
        with self._lock:
            trees = [json.loads(row[0]) for row in self._db.execute("SELECT payload FROM trees ORDER BY id")]
            meta = {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM meta")}
            row = self._db.execute("SELECT state FROM pipeline WHERE slot = 0").fetchone()
            n_clouds = meta.get("checkpoint_clouds")
            cloud_rows = [] if n_clouds is None else self._db.execute(
                "SELECT stamp, dtype, data, slots_dtype, slots FROM clouds WHERE idx < ? ORDER BY idx", (n_clouds,)).fetchall()
        pipeline_state = None
        if row is not None:
            try:
                pipeline_state = pickle.loads(row[0])
                if n_clouds is not None:
                    if len(cloud_rows) != n_clouds:
                        raise ValueError(f"{len(cloud_rows)} of {n_clouds} clouds stored")
                    clouds = [(stamp, np.frombuffer(data, np.dtype(dtype)).reshape(-1, 3).copy()) for stamp, dtype, data, _, _ in cloud_rows]
                    pipeline_state = dataclasses.replace(pipeline_state, clouds=clouds)
                    if getattr(pipeline_state, "cloud_slots", None) is not None:  # the slots are beside the clouds, or unknown
                        known = all(row[4] is not None for row in cloud_rows)
                        slots = [np.frombuffer(row[4], np.dtype(row[3])).copy() for row in cloud_rows] if known else None
                        pipeline_state = dataclasses.replace(pipeline_state, cloud_slots=slots)
            except Exception:
                pipeline_state = None
                meta["pipeline_state_unreadable"] = True
        return StoredState(trees, pipeline_state, meta)

    def close(self) -> None:
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            finally:
                self._db.close()
