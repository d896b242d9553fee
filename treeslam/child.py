"""Child interpreters that serve one object over a socket pair (the service's pipeline, the graph back end).

A child is a fresh interpreter started with ``subprocess`` (fork+exec, as ``multiprocessing``'s spawn does:
never a bare fork of a process with a Zenoh session or threads open) that runs ``entry(fd, parent_pid)``,
and unlike spawn it does not re-import the caller's ``__main__``, so scripts need no ``__main__`` guard.
It sees EOF on its socket when the parent closes its end or dies.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

from treeslam.blas import child_environment

_CHILD_CODE = ("import sys, json, importlib; sys.path[:0] = json.loads(sys.argv[1]); "
               "module, name = sys.argv[2].split(':'); getattr(importlib.import_module(module), name)(int(sys.argv[3]), int(sys.argv[4]))")
"""What the child interpreter runs (``sys.argv``: the parent's ``sys.path``, ``module:function``, the socket fd, the parent pid)."""


def spawn_child(entry: str, send_buffer_bytes: int | None = None) -> tuple[subprocess.Popen, Connection]:
    """Start a child running ``entry`` (``"package.module:function"``, called with the socket fd and our pid);
    returns it and our end of the socket (``send_buffer_bytes``: its send buffer, capped by ``net.core.wmem_max``)."""
    ours, theirs = socket.socketpair()  # both non-inheritable: only ``theirs`` is passed, by number
    if send_buffer_bytes:
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer_bytes)
    try:
        process = subprocess.Popen(
            [sys.executable, "-c", _CHILD_CODE, json.dumps(sys.path), entry, str(theirs.fileno()), str(os.getpid())],
            pass_fds=[theirs.fileno()],
            env=child_environment(),  # one BLAS thread unless the user chose (treeslam.blas)
        )
    finally:
        theirs.close()  # only the child holds its end: it sees EOF when we close ours or die
    return process, Connection(ours.detach())


def run_child(fd: int, parent_pid: int, serve) -> None:
    """A child's whole life: ``serve(conn)`` on its end of the socket, then exit at once (``os._exit``: tearing
    down a map of many GB is wasted time, and a child has nothing to save). SIGINT is ignored: the parent decides
    when the child stops, by closing the socket."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        die_with_parent(parent_pid)
        serve(Connection(fd))
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def die_with_parent(parent_pid: int) -> None:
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


def reap(process: subprocess.Popen, timeout: float) -> int:
    """Wait up to ``timeout`` s for a child whose socket we closed, kill it if it is still there; its exit code."""
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait(timeout)


def exit_description(returncode: int) -> str:
    """``killed by signal N`` or ``exit code N``, for the messages about a dead child."""
    return f"killed by signal {-returncode}" if returncode < 0 else f"exit code {returncode}"
