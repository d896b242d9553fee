"""Offline replay of a bag through the live service's own queues, worker and handlers.

``replay_bag`` reads the bag with ``slam.bag.read_events`` and pushes each
typed message into ``ServiceCore.queues`` exactly where a Zenoh callback would
push it; the same worker feeds the same pipeline, the same ``_on_scan``
updates the tree store (and publishes, with ``serve=True``). The lidar ring
blocks the reader instead of dropping scans, so a replay maps every scan.
At the end the pipeline's ``finish()`` gives the ``MapResult`` (its trees are
published as the final updates) and ``slam.mapper`` writes the same outputs
as ``treeslam map``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from service.core import ServiceCore
from service.ingest import Envelope
from treeslam.progress import ProgressCallback

log = logging.getLogger(__name__)

_KIND = {"scan": "lidar", "imu": "imu", "odom": "odom"}


@dataclass
class ReplayResult:
    """What a replay produced: the pipeline's ``MapResult``, the service status at the end, bag skips."""

    map_result: object
    status: dict
    bag_stats: dict = field(default_factory=dict)
    out_dir: Path | None = None
    wall_s: float = 0.0


def make_pipeline(config, bag_info=None):
    """A ``Pipeline`` with the bag's /tf_static extrinsics when it has them, else the config's."""
    from slam.frame import Extrinsics
    from slam.pipeline import Pipeline

    extrinsics = Extrinsics.from_sensors(config.sensors)
    if bag_info is not None and config.sensors.use_tf_static:
        extrinsics = Extrinsics(
            bag_info.T_base_lidar if bag_info.T_base_lidar is not None else extrinsics.T_base_lidar,
            bag_info.T_base_imu if bag_info.T_base_imu is not None else extrinsics.T_base_imu,
        )
    return Pipeline(config, extrinsics)


def feed_bag(core: ServiceCore, bag_path: str | Path, config, rate: float | None = None, on_progress: ProgressCallback | None = None, total_scans: int = 0):
    """Push a bag's events into ``core.queues`` (blocking on the lidar ring); ``rate`` paces by bag time.

    Returns the bag reader's skip counters. ``rate=None`` is as fast as the worker goes.
    """
    from slam.bag import BagStats, read_events

    stats = BagStats()
    wall0 = bag0 = None
    scans = 0
    for kind, t, msg in read_events(bag_path, config.sensors, stats):
        if rate is not None:
            if wall0 is None:
                wall0, bag0 = time.monotonic(), t
            delay = wall0 + (t - bag0) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if not core.queues.push(Envelope(_KIND[kind], time.monotonic(), message=msg), block=True):
            break
        if kind == "scan":
            scans += 1
            if on_progress:
                on_progress(scans, total_scans)
    return stats.as_dict()


def replay_bag(
    bag_path: str | Path,
    config,
    out_dir: str | Path | None = None,
    rate: float | None = None,
    serve: bool = False,
    force: bool = False,
    on_progress: ProgressCallback | None = None,
    on_finish_progress: ProgressCallback | None = None,
    listeners: list | None = None,
) -> ReplayResult:
    """Replay ``bag_path`` through the service handlers; write outputs to ``out_dir`` when given.

    ``rate`` 1.0 is real time, None as fast as possible; ``serve`` publishes
    tree and pose updates and answers queries over Zenoh while it runs
    (``config.service.session``); ``listeners`` get every update in process
    (``on_trees(payloads)``, ``on_pose(payload)``). This is the function the
    ``demo`` command calls.
    """
    from slam.bag import bag_info

    if rate is not None and rate <= 0:
        from treeslam.errors import ConfigError

        raise ConfigError(f"--rate must be > 0, got {rate}")
    out = None
    if out_dir is not None:
        from treeslam.outputs import prepare_output_dir

        out = prepare_output_dir(out_dir, force=force)
    start = time.monotonic()
    info = bag_info(bag_path, config.sensors)
    pipeline = make_pipeline(config, info)
    core = ServiceCore(config, pipeline)
    core.listeners.extend(listeners or [])
    node = None
    if serve:
        from service.node import ZenohNode

        node = ZenohNode(core, subscribe_inputs=False).open()
    try:
        core.start()
        try:
            bag_stats = feed_bag(core, bag_path, config, rate, on_progress, info.counts.get("scan", 0))
        finally:
            core.stop(timeout=None)
        map_result = pipeline.finish(on_finish_progress)
        core.publish_final_trees(list(map_result.trees))
        status = core.status()
    finally:
        if node is not None:
            node.close()
    result = ReplayResult(map_result, status, bag_stats, out, time.monotonic() - start)
    if out is not None:
        write_replay_outputs(result, config, out)
    return result


def write_replay_outputs(result: ReplayResult, config, out: Path) -> None:
    """The same files as ``treeslam map`` (through ``slam.mapper``), plus the service status."""
    import json

    from slam.mapper import write_outputs

    write_outputs(result.map_result, out, config, extra={"service": result.status, "bag": result.bag_stats, "wall_s": round(result.wall_s, 3)})
    (out / "service_status.json").write_text(json.dumps(result.status, indent=2) + "\n")
