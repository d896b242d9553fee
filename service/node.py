"""The Zenoh face of the service: input subscribers, tree/pose publishers, queryables, liveliness.

Keys under ``<prefix>`` (default ``treeslam/<vehicle>``):

* ``<prefix>/trees/<id>``  put, one JSON tree update (``docs/schema/tree.json``);
* ``<prefix>/pose``        put, the pose of every scan (``docs/schema/pose.json``);
* ``<prefix>/alive``       liveliness token while the service runs;
* ``<prefix>/trees/**``    queryable: one reply on ``<prefix>/trees`` with the
  list (``docs/schema/trees.json``), filtered by ``near=x,y;radius=;min_dbh=;max_dbh=;status=;limit=``;
* ``<prefix>/trees/<id>``  queryable: the one tree;
* ``<prefix>/status``      queryable: counters and rates (``docs/schema/status.json``).

With ``key_style: rmw_zenoh`` the node also declares rmw_zenoh's ``@ros2_lv``
liveliness tokens for itself and its three subscriptions (``service.rmw_zenoh``).

Query handlers only read the current in-memory snapshot: they never touch the
file system and never run anything. Bad selectors get ``reply_err`` with a
JSON ``{"error": ...}`` message.
"""

from __future__ import annotations

import json
import logging
import re
import time

from service.core import ServiceCore
from service.ingest import Envelope
from service.session import open_session
from service.trees import QueryError, parse_tree_query

log = logging.getLogger(__name__)

_TREE_ID = re.compile(r"^trees/(\d+)$")


def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


class ZenohNode:
    """Binds a ``ServiceCore`` to a Zenoh session. ``open()``/``close()``, or use as a context manager."""

    def __init__(self, core: ServiceCore, subscribe_inputs: bool = True):
        self.core = core
        self.service = core.service
        self.prefix = self.service.key_prefix
        self.subscribe_inputs = subscribe_inputs
        self.session = None
        self._entities: list = []
        self.queries = 0
        self.query_errors = 0

    # --- lifecycle --------------------------------------------------------
    def open(self) -> "ZenohNode":
        import zenoh

        self.session = open_session(self.service.session)
        try:
            session = self.session
            self._json = zenoh.Encoding.APPLICATION_JSON
            self._pose_pub = session.declare_publisher(f"{self.prefix}/pose", encoding=self._json)
            self._entities.append(self._pose_pub)
            self._entities.append(session.declare_queryable(f"{self.prefix}/trees/**", self._on_tree_query))
            self._entities.append(session.declare_queryable(f"{self.prefix}/status", self._on_status_query))
            if self.subscribe_inputs:
                keys = self.service.input.keys(self.core.config.sensors.topics)
                for kind, key in keys.items():
                    self._entities.append(session.declare_subscriber(key, self._input_callback(kind)))
                    log.info("subscribed %s on %s", kind, key)
            if self.subscribe_inputs and self.service.input.key_style == "rmw_zenoh" and self.service.input.ros_liveliness:
                from service.rmw_zenoh import liveliness_keys

                for key in liveliness_keys(str(session.zid()), self.service.input, self.core.config.sensors.topics,
                                           self.service.queues.lidar_ring):
                    self._entities.append(session.liveliness().declare_token(key))
                log.info("rmw_zenoh graph: node %s%s and its 3 subscriptions announced", self.service.input.ros_namespace.rstrip("/") + "/",
                         self.service.input.ros_node_name)
            self._entities.append(session.liveliness().declare_token(f"{self.prefix}/alive"))
        except Exception:
            self.close()
            raise
        self.core.listeners.append(self)
        return self

    def close(self) -> None:
        """Undeclare everything (the liveliness token goes last) and close the session."""
        if self in self.core.listeners:
            self.core.listeners.remove(self)
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception:
                pass
        self._entities.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> "ZenohNode":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- input ------------------------------------------------------------
    def _input_callback(self, kind: str):
        queues = self.core.queues
        limit = self.service.input.max_payload_bytes

        def on_sample(sample) -> None:
            # Zenoh's thread: size check and hand-over only, decoding happens on the worker.
            if len(sample.payload) > limit:
                queues.reject(kind, "oversized")
                return
            queues.push(Envelope(kind, time.monotonic(), payload=sample.payload.to_bytes()))

        return on_sample

    # --- output (Listener) ------------------------------------------------
    def on_trees(self, payloads: list[dict]) -> None:
        for payload in payloads:
            self.session.put(f"{self.prefix}/trees/{payload['id']}", _dumps(payload), encoding=self._json)

    def on_pose(self, payload: dict) -> None:
        self._pose_pub.put(_dumps(payload))

    # --- queries ----------------------------------------------------------
    def _reply_error(self, query, message: str) -> None:
        self.query_errors += 1
        query.reply_err(_dumps({"error": message}), encoding=self._json)

    def _on_tree_query(self, query) -> None:
        self.queries += 1
        try:
            key = str(query.key_expr)
            relative = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else key
            params = dict(query.parameters)
            snapshot = self.core.store.snapshot()
            single = _TREE_ID.match(relative)
            if single:
                if params:
                    raise QueryError(f"{key} takes no parameters; use {self.prefix}/trees/** to filter")
                tree_id = int(single.group(1))
                if tree_id not in snapshot.json:
                    raise QueryError(f"no tree with id {tree_id}")
                query.reply(key, snapshot.json[tree_id].encode(), encoding=self._json)
                return
            if "*" not in relative and relative != "trees":
                raise QueryError(f"{key}: expected {self.prefix}/trees/** or {self.prefix}/trees/<integer id>")
            selection = parse_tree_query(params)
            ids = snapshot.select(selection, self.service.query_limit)
            query.reply(f"{self.prefix}/trees", snapshot.list_json(ids).encode(), encoding=self._json)
        except QueryError as exc:
            self._reply_error(query, str(exc))
        except Exception as exc:  # never leave a querier waiting for its timeout
            log.exception("tree query failed")
            self._reply_error(query, f"internal error: {exc.__class__.__name__}")

    def _on_status_query(self, query) -> None:
        self.queries += 1
        try:
            if dict(query.parameters):
                raise QueryError(f"{self.prefix}/status takes no parameters")
            status = self.core.status()
            status["queries"] = {"answered": self.queries, "errors": self.query_errors}
            query.reply(f"{self.prefix}/status", _dumps(status), encoding=self._json)
        except QueryError as exc:
            self._reply_error(query, str(exc))
        except Exception as exc:
            log.exception("status query failed")
            self._reply_error(query, f"internal error: {exc.__class__.__name__}")
