"""Build and open the Zenoh session from our config section.

``zenoh_config`` entries are merged last with ``Config.insert_json5`` so TLS,
access control and any other Zenoh setting pass straight through.
"""

from __future__ import annotations

import json
import logging
from typing import TYPE_CHECKING

from service.config import SessionConfig
from treeslam.errors import ServiceError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)


def zenoh_config(session: SessionConfig) -> "zenoh.Config":
    """A ``zenoh.Config`` for ``session``; a raw key Zenoh rejects raises ``ServiceError``."""
    import zenoh

    config = zenoh.Config()
    entries: list[tuple[str, object]] = [
        ("mode", session.mode),
        ("scouting/multicast/enabled", session.multicast_scouting),
    ]
    if session.listen:
        entries.append(("listen/endpoints", list(session.listen)))
    if session.connect:
        entries.append(("connect/endpoints", list(session.connect)))
    entries.extend(session.zenoh_config.items())
    for key, value in entries:
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as exc:  # zenoh raises ZError with the reason
            raise ServiceError(f"zenoh config {key}={value!r} rejected: {str(exc).split(' at /')[0]}") from None
    return config


def open_session(session: SessionConfig) -> "zenoh.Session":
    """Open a Zenoh session; a port in use or an unreachable endpoint raises ``ServiceError``."""
    import zenoh

    config = zenoh_config(session)
    try:
        return zenoh.open(config)
    except Exception as exc:
        text = str(exc)
        if "Address already in use" in text:
            raise ServiceError(
                f"cannot listen on {', '.join(session.listen)}: address already in use "
                "(another service running? change service.session.listen)"
            ) from None
        first = text.split(" at /")[0]
        raise ServiceError(f"cannot open the Zenoh session ({session.mode} mode): {first}") from None


def loopback_session(port: int | None = None, connect: list[int] | None = None) -> SessionConfig:
    """A peer-mode session on 127.0.0.1 only, multicast off: what tests and benchmarks use."""
    return SessionConfig(
        mode="peer",
        listen=[f"tcp/127.0.0.1:{port}"] if port else [],
        connect=[f"tcp/127.0.0.1:{p}" for p in (connect or [])],
        multicast_scouting=False,
    )


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for tests and benchmarks)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])
