"""A small Python client of a running treeslam service: tree queries, updates, status.

    from service.client import TreeClient
    with TreeClient(connect=["tcp/127.0.0.1:7447"]) as client:
        big = client.query(near=(12.0, -3.5), radius=15.0, min_dbh=0.30)
        client.subscribe(lambda tree: print(tree["id"], tree["dbh_m"]))

Needs nothing but zenoh. Trees are the JSON dicts of ``docs/schema/tree.json``.
"""

from __future__ import annotations

import json
import threading
from typing import Callable

from service.config import SessionConfig
from service.session import open_session
from treeslam.errors import ServiceError


def _format_number(value: float) -> str:
    return repr(float(value))


class TreeClient:
    """Queries and subscriptions against ``<prefix>`` (default ``treeslam/husky``)."""

    def __init__(
        self,
        prefix: str = "treeslam/husky",
        connect: list[str] | None = None,
        session: SessionConfig | None = None,
        timeout: float = 5.0,
    ):
        self.prefix = prefix.strip("/")
        self.timeout = timeout
        if session is None:
            session = SessionConfig(mode="peer", connect=list(connect or []), multicast_scouting=not connect)
        self.session = open_session(session)
        self._subscribers: list = []
        self.gaps = 0
        self._last_seq: int | None = None
        self._seq_lock = threading.Lock()

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()
        self.session.close()

    def __enter__(self) -> "TreeClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _get_one(self, selector: str) -> dict:
        replies = list(self.session.get(selector, timeout=self.timeout))
        if not replies:
            raise ServiceError(f"no treeslam service answered {selector} within {self.timeout:g} s")
        reply = replies[0]
        if reply.ok is None:
            text = reply.err.payload.to_bytes().decode(errors="replace")
            try:
                text = json.loads(text)["error"]
            except (ValueError, KeyError, TypeError):
                pass
            raise ServiceError(f"the service refused {selector}: {text}")
        return json.loads(reply.ok.payload.to_bytes())

    def query(
        self,
        near: tuple[float, float] | None = None,
        radius: float | None = None,
        min_dbh: float | None = None,
        max_dbh: float | None = None,
        status: str | list[str] | None = None,
        limit: int | None = None,
    ) -> list[dict]:
        """Trees matching the filters (metres), nearest first when ``near`` is given."""
        params = []
        if near is not None:
            params.append(f"near={_format_number(near[0])},{_format_number(near[1])}")
        for name, value in (("radius", radius), ("min_dbh", min_dbh), ("max_dbh", max_dbh)):
            if value is not None:
                params.append(f"{name}={_format_number(value)}")
        if status is not None:
            params.append("status=" + (status if isinstance(status, str) else ",".join(status)))
        if limit is not None:
            params.append(f"limit={int(limit)}")
        selector = f"{self.prefix}/trees/**" + ("?" + ";".join(params) if params else "")
        return self._get_one(selector)["trees"]

    def tree(self, tree_id: int) -> dict:
        """One tree by id (``ServiceError`` if the service has none with that id)."""
        return self._get_one(f"{self.prefix}/trees/{int(tree_id)}")

    def status(self) -> dict:
        """The service's status (``docs/schema/status.json``)."""
        return self._get_one(f"{self.prefix}/status")

    def raw_get(self, selector: str) -> dict:
        """Any selector under the service, for tools; errors raise ``ServiceError``."""
        return self._get_one(selector)

    def subscribe(self, callback: Callable[[dict], None]) -> None:
        """Call ``callback(tree)`` for every tree update; ``self.gaps`` counts missed sequence numbers."""

        def on_sample(sample) -> None:
            tree = json.loads(sample.payload.to_bytes())
            with self._seq_lock:
                if self._last_seq is not None and tree["seq"] > self._last_seq + 1:
                    self.gaps += tree["seq"] - self._last_seq - 1
                self._last_seq = max(tree["seq"], self._last_seq or 0)
            callback(tree)

        self._subscribers.append(self.session.declare_subscriber(f"{self.prefix}/trees/*", on_sample))

    def alive(self) -> bool:
        """True when the service's liveliness token is present."""
        return bool(list(self.session.liveliness().get(f"{self.prefix}/alive", timeout=self.timeout)))
