"""The long-running service: open Zenoh, run the worker until asked to stop, drain, save, close."""

from __future__ import annotations

import logging
import sys
import threading
from typing import Callable

log = logging.getLogger(__name__)

GIL_SWITCH_INTERVAL_S = 0.001
"""Python's thread switch interval in the serve process, seconds."""


def run_service(config, stop: threading.Event, on_ready: Callable[[dict], None] | None = None, drain_timeout_s: float = 30.0) -> dict:
    """Serve until ``stop`` is set (the CLI sets it on SIGINT/SIGTERM); returns the final status.

    Shutdown order: refuse new input, let the worker drain both queues (its
    tree updates are still committed and published), take a last checkpoint,
    then undeclare the liveliness token and close the session.
    """
    from service.core import ServiceCore
    from service.node import ZenohNode
    from service.replay import make_pipeline
    from treeslam.blas import limit_blas_threads

    # Query callbacks run on Zenoh's threads: a 1 ms GIL switch interval (default 5 ms) bounds how
    # long one waits behind the worker's Python code. The serve process owns its interpreter.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    limit_blas_threads()  # and no idle BLAS thread spinning on a core they need (treeslam.blas)
    pipeline = make_pipeline(config)
    core = ServiceCore(config, pipeline, state_dir=config.service.state.dir)
    try:
        node = ZenohNode(core).open()
    except BaseException:
        if core.state is not None:
            core.state.close()
        pipeline.close()
        raise
    try:
        core.start()
        ready = {
            "prefix": core.service.key_prefix,
            "inputs": core.service.input.keys(config.sensors.topics),
            "stored_trees": len(core.store.snapshot()),
            "resumed": core.resumed,
        }
        log.info("serving on %s (inputs %s)", ready["prefix"], ready["inputs"])
        if on_ready:
            on_ready(ready)
        while not stop.wait(0.5):
            pass
        log.info("stopping: draining %s", core.queues.depths())
        drained = core.stop(timeout=drain_timeout_s)
        if not drained:
            log.warning("the worker did not drain within %.0f s", drain_timeout_s)
        return core.status()
    finally:
        node.close()
        pipeline.close()
