"""Crash-safe service state: one SQLite file in WAL mode, one transaction per write.

Two kinds of write:
  * ``commit_scan``: the trees a scan changed, the pose and the tree ``seq``,
    committed *before* they are published, so a tree a subscriber has seen is
    always on disk (a ``kill -9`` can lose no published tree);
  * ``checkpoint``: the pipeline's resumable state (``Pipeline.state()``,
    pickled) every ``checkpoint_interval_s``; a crash costs at most the scans
    since the last checkpoint, which a restart re-maps from then on. Its
    per-scan clouds (``PipelineState.clouds``, graph mode, append-only) go to
    their own table, each written once, so a checkpoint's cost follows what is
    new since the last one rather than the length of the drive.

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


@dataclass
class StoredState:
    """What a restart finds on disk."""

    trees: list[dict] = field(default_factory=list)
    """Published tree payloads (the latest of each id)."""
    pipeline_state: object | None = None
    """The last ``Pipeline.state()`` checkpoint, or None."""
    meta: dict = field(default_factory=dict)
    """``seq``, ``id_offset``, ``last_stamp``, ``checkpoint_stamp``, ``scans``..."""


@dataclass
class CloudTail:
    """A pipeline's per-scan clouds of which only those from index ``start`` on are carried
    (``service.process.state_since``: the earlier ones are already in the state file)."""

    stamps: list[float]
    """The stamps of all the pipeline's clouds (s)."""
    start: int
    clouds: list
    """``(stamp, (N,3) array)`` pairs from ``start`` on."""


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
                CREATE TABLE IF NOT EXISTS clouds (idx INTEGER PRIMARY KEY, stamp REAL NOT NULL, dtype TEXT NOT NULL, data BLOB NOT NULL);
                """
            )
            self._cloud_stamps = [row[0] for row in self._db.execute("SELECT stamp FROM clouds ORDER BY idx")]
        except (OSError, sqlite3.Error) as exc:
            raise ServiceError(f"cannot open the state file in {folder}: {exc}") from None
        self._lock = threading.Lock()
        self.last_checkpoint_s: float | None = None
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
        """Stamps of the per-scan clouds stored so far (s)."""
        return list(self._cloud_stamps)

    def _cloud_statements(self, clouds: list | CloudTail) -> tuple[list[tuple[str, tuple | list]], int, list[float]]:
        """SQL that brings the clouds table to ``clouds`` ((stamp, (N,3) array) pairs, or a ``CloudTail``): only the
        new ones when the stored ones are its prefix (the pipeline appends), else all of them; the bytes that writes,
        and the stamps of every cloud the table then holds."""
        tail = clouds if isinstance(clouds, CloudTail) else CloudTail([float(stamp) for stamp, _ in clouds], 0, clouds)
        stamps = [float(s) for s in tail.stamps]
        n = len(self._cloud_stamps)
        statements: list[tuple[str, tuple | list]] = []
        if n > len(stamps) or stamps[:n] != self._cloud_stamps:  # another pipeline (a fresh map): start over
            statements.append(("DELETE FROM clouds", ()))
            n = 0
        if n < tail.start:
            raise ServiceError(f"state file {self.path}: the checkpoint leaves out clouds {n}-{tail.start - 1}, which are not stored")
        rows = [(i, stamps[i], np.asarray(cloud).dtype.str, np.ascontiguousarray(cloud).tobytes())
                for i, (_, cloud) in enumerate(tail.clouds[n - tail.start:], n)]
        statements.append(("INSERT INTO clouds (idx, stamp, dtype, data) VALUES (?, ?, ?, ?)", rows))
        return statements, sum(len(row[3]) for row in rows), stamps

    def checkpoint(self, pipeline_state: object, stamp: float, meta: dict) -> float:
        """Store the pipeline's resumable state (pickled, its clouds incrementally) and counters in one transaction; returns seconds."""
        start = time.perf_counter()
        statements: list[tuple[str, tuple | list]] = []
        clouds = getattr(pipeline_state, "clouds", None) if dataclasses.is_dataclass(pipeline_state) else None
        cloud_bytes = 0
        stamps = None
        if isinstance(clouds, (list, CloudTail)):
            statements, cloud_bytes, stamps = self._cloud_statements(clouds)
            pipeline_state = dataclasses.replace(pipeline_state, clouds=[])
        blob = pickle.dumps(pipeline_state, protocol=pickle.HIGHEST_PROTOCOL)
        meta = {**meta, "checkpoint_stamp": stamp, "checkpoint_bytes": len(blob) + cloud_bytes,
                "checkpoint_clouds": None if stamps is None else len(stamps)}
        statements += [
            ("INSERT OR REPLACE INTO pipeline (slot, stamp, state) VALUES (0, ?, ?)", (stamp, blob)),
            ("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()]),
        ]
        self._transaction(statements)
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
            cloud_rows = [] if n_clouds is None else self._db.execute("SELECT stamp, dtype, data FROM clouds WHERE idx < ? ORDER BY idx", (n_clouds,)).fetchall()
        pipeline_state = None
        if row is not None:
            try:
                pipeline_state = pickle.loads(row[0])
                if n_clouds is not None:
                    if len(cloud_rows) != n_clouds:
                        raise ValueError(f"{len(cloud_rows)} of {n_clouds} clouds stored")
                    clouds = [(stamp, np.frombuffer(data, np.dtype(dtype)).reshape(-1, 3).copy()) for stamp, dtype, data in cloud_rows]
                    pipeline_state = dataclasses.replace(pipeline_state, clouds=clouds)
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
