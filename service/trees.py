"""The service's tree list: JSON payloads, a copy-on-write snapshot store, and selector queries.

Every update gets the next per-service ``seq`` (monotonic across restarts when
state is kept), so a subscriber that sees a gap knows it missed one. Readers
take the current immutable snapshot without a lock: a query never sees a
half-applied update, and one query returns the full list from one snapshot.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from slam.types import TreeRecord
from treeslam.errors import ServiceError

TREE_SCHEMA = "treeslam.tree/1"
TREE_LIST_SCHEMA = "treeslam.trees/1"
TREE_STATUSES = ("ok", "too_few_points", "fit_failed", "outside_map", "tentative")
QUERY_PARAMETERS = ("near", "radius", "min_dbh", "max_dbh", "status", "limit")


class QueryError(ServiceError):
    """A selector parameter is unknown or its value is invalid."""


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def tree_payload(record: TreeRecord, seq: int) -> dict:
    """The JSON object published on ``<prefix>/trees/<id>`` (see ``docs/schema/tree.json``)."""
    return {
        "schema": TREE_SCHEMA,
        "id": int(record.tree_id),
        "x": float(record.x),
        "y": float(record.y),
        "z_ground": _finite_or_none(record.z_ground),
        "dbh_m": _finite_or_none(record.dbh_m),
        "dbh_sigma_m": _finite_or_none(record.dbh_sigma_m),
        "status": str(record.status),
        "n_observations": int(record.n_observations),
        "updated_at": float(record.updated_at),
        "seq": int(seq),
    }


@dataclass(frozen=True)
class TreeQuery:
    """Parsed selector parameters; lengths in metres."""

    near: tuple[float, float] | None = None
    radius: float | None = None
    min_dbh: float | None = None
    max_dbh: float | None = None
    status: frozenset[str] | None = None
    limit: int | None = None


def _parse_float(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise QueryError(f"parameter {name}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise QueryError(f"parameter {name}={text!r} must be finite")
    return value


def parse_tree_query(params: Mapping[str, str]) -> TreeQuery:
    """Validate selector parameters (``near=x,y;radius=15;min_dbh=0.3``) into a ``TreeQuery``.

    Unknown names, non-numbers, negative radius/DBH, ``radius`` without
    ``near``, ``min_dbh > max_dbh``, unknown statuses and a non-positive
    ``limit`` raise ``QueryError`` (the queryable answers with ``reply_err``).
    """
    unknown = sorted(set(params) - set(QUERY_PARAMETERS))
    if unknown:
        raise QueryError(f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(QUERY_PARAMETERS)}")
    near = None
    if "near" in params:
        parts = str(params["near"]).split(",")
        if len(parts) != 2:
            raise QueryError(f"parameter near={params['near']!r} must be two numbers x,y (metres)")
        near = (_parse_float("near", parts[0]), _parse_float("near", parts[1]))
    radius = None
    if "radius" in params:
        radius = _parse_float("radius", params["radius"])
        if radius < 0:
            raise QueryError(f"parameter radius={params['radius']} must be >= 0 (metres)")
        if near is None:
            raise QueryError("parameter radius needs near=x,y")
    bounds = {}
    for name in ("min_dbh", "max_dbh"):
        if name in params:
            bounds[name] = _parse_float(name, params[name])
            if bounds[name] < 0:
                raise QueryError(f"parameter {name}={params[name]} must be >= 0 (metres)")
    if "min_dbh" in bounds and "max_dbh" in bounds and bounds["min_dbh"] > bounds["max_dbh"]:
        raise QueryError("min_dbh is larger than max_dbh")
    status = None
    if "status" in params:
        status = frozenset(s for s in str(params["status"]).split(",") if s)
        bad = sorted(status - set(TREE_STATUSES))
        if bad or not status:
            raise QueryError(f"parameter status={params['status']!r}: known statuses are {', '.join(TREE_STATUSES)}")
    limit = None
    if "limit" in params:
        try:
            limit = int(params["limit"])
        except ValueError:
            raise QueryError(f"parameter limit={params['limit']!r} is not an integer") from None
        if limit < 1:
            raise QueryError(f"parameter limit={limit} must be >= 1")
    return TreeQuery(near, radius, bounds.get("min_dbh"), bounds.get("max_dbh"), status, limit)


def _compact(payload: dict) -> str:
    return json.dumps(payload, separators=(",", ":"))


def _columns(payloads: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy (n,2), dbh (n,) with NaN for null, status (n,) object) of tree payloads."""
    xy = np.array([[p["x"], p["y"]] for p in payloads], float).reshape(-1, 2)
    dbh = np.array([np.nan if p["dbh_m"] is None else p["dbh_m"] for p in payloads], float)
    status = np.array([p["status"] for p in payloads], dtype=object).reshape(-1)
    return xy, dbh, status


class TreeSnapshot:
    """An immutable view of the tree list: payloads plus column arrays for vectorised filtering."""

    def __init__(self, payloads: Mapping[int, dict]):
        self.payloads: dict[int, dict] = dict(payloads)
        self.json: dict[int, str] = {i: _compact(p) for i, p in self.payloads.items()}
        ids = sorted(self.payloads)
        self.ids = np.array(ids, dtype=np.int64)
        self.xy, self.dbh, self.status = _columns([self.payloads[i] for i in ids])
        self.seq = max((p["seq"] for p in self.payloads.values()), default=0)

    def with_updates(self, updates: Mapping[int, dict]) -> "TreeSnapshot":
        """A new snapshot with ``updates`` (id -> payload) applied; O(changes) Python, O(n) only in numpy copies."""
        new = TreeSnapshot.__new__(TreeSnapshot)
        new.payloads = {**self.payloads, **updates}
        new.json = {**self.json, **{i: _compact(p) for i, p in updates.items()}}
        ids = np.fromiter(updates.keys(), np.int64, len(updates))
        rows = np.searchsorted(self.ids, ids)
        exists = (rows < len(self.ids)) & (self.ids[np.minimum(rows, max(len(self.ids) - 1, 0))] == ids) if len(self.ids) else np.zeros(len(ids), bool)
        xy, dbh, status = _columns(list(updates.values()))
        new.ids, new.xy, new.dbh, new.status = self.ids.copy(), self.xy.copy(), self.dbh.copy(), self.status.copy()
        new.xy[rows[exists]], new.dbh[rows[exists]], new.status[rows[exists]] = xy[exists], dbh[exists], status[exists]
        if not exists.all():
            fresh = ~exists
            all_ids = np.concatenate([new.ids, ids[fresh]])
            order = np.argsort(all_ids, kind="stable")
            new.ids = all_ids[order]
            new.xy = np.concatenate([new.xy, xy[fresh]])[order]
            new.dbh = np.concatenate([new.dbh, dbh[fresh]])[order]
            new.status = np.concatenate([new.status, status[fresh]])[order]
        new.seq = max(self.seq, max((p["seq"] for p in updates.values()), default=0))
        return new

    def __len__(self) -> int:
        return len(self.payloads)

    def select(self, query: TreeQuery, max_results: int) -> list[int]:
        """Tree ids matching ``query``: nearest first when ``near`` is given, else by id."""
        keep = np.ones(len(self.ids), bool)
        with np.errstate(invalid="ignore"):
            if query.min_dbh is not None:
                keep &= self.dbh >= query.min_dbh
            if query.max_dbh is not None:
                keep &= self.dbh <= query.max_dbh
        if query.status is not None:
            keep &= np.isin(self.status, list(query.status))
        limit = min(max_results, query.limit or max_results)
        if query.near is None:
            return self.ids[np.flatnonzero(keep)[:limit]].tolist()
        dist = np.hypot(self.xy[:, 0] - query.near[0], self.xy[:, 1] - query.near[1])
        if query.radius is not None:
            keep &= dist <= query.radius
        chosen = np.flatnonzero(keep)  # filter first, then sort only the matches
        chosen = chosen[np.argsort(dist[chosen], kind="stable")]
        return self.ids[chosen[:limit]].tolist()

    def list_json(self, ids: Iterable[int], **extra) -> str:
        """The one reply to a list query: ``{"schema", "seq", "count", "trees": [...]}`` (``docs/schema/trees.json``)."""
        ids = list(ids)
        head = json.dumps({"schema": TREE_LIST_SCHEMA, "seq": self.seq, "count": len(ids), **extra}, separators=(",", ":"))
        return head[:-1] + ',"trees":[' + ",".join(self.json[i] for i in ids) + "]}"


class TreeStore:
    """The current tree list; writers swap in a new snapshot under a lock, readers never block."""

    def __init__(self, first_seq: int = 0):
        self._lock = threading.Lock()
        self._seq = first_seq
        self._snapshot = TreeSnapshot({})

    @property
    def seq(self) -> int:
        """The last sequence number handed out."""
        return self._seq

    def snapshot(self) -> TreeSnapshot:
        """The current immutable snapshot (an atomic reference read)."""
        return self._snapshot

    def apply(self, records: Iterable[TreeRecord]) -> list[dict]:
        """Insert or replace trees; returns their new payloads (each with the next ``seq``) in order."""
        records = list(records)
        if not records:
            return []
        with self._lock:
            updates: dict[int, dict] = {}
            out = []
            for record in records:
                self._seq += 1
                payload = tree_payload(record, self._seq)
                updates[payload["id"]] = payload
                out.append(payload)
            self._snapshot = self._snapshot.with_updates(updates)
        return out

    def load(self, payloads: Iterable[dict]) -> None:
        """Replace the list with stored payloads (restart); ``seq`` continues after the largest stored one."""
        with self._lock:
            table = {int(p["id"]): dict(p) for p in payloads}
            self._snapshot = TreeSnapshot(table)
            self._seq = max(self._seq, self._snapshot.seq)
