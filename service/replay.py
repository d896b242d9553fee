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

from typing import Callable, Iterable

from service.core import ServiceCore
from service.ingest import Envelope
from service.process import PipelineProcess
from treeslam.errors import ConfigError
from treeslam.outputs import prepare_output_dir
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


def make_pipeline(config, bag_info=None) -> PipelineProcess:
    """A ``Pipeline`` in its own process (``service.process``) with the bag's /tf_static extrinsics when it has
    them, else the config's. ``close()`` it when done."""
    from slam.bag import bag_extrinsics
    from slam.frame import Extrinsics

    if bag_info is not None and config.sensors.use_tf_static:
        return PipelineProcess(config, bag_extrinsics(bag_info, config.sensors))
    return PipelineProcess(config, Extrinsics.from_sensors(config.sensors))


def feed_events(core: ServiceCore, events: Iterable[tuple[str, float, object]], rate: float | None = None, on_progress: ProgressCallback | None = None, total_scans: int = 0) -> int:
    """Push ``(kind, t, msg)`` events into ``core.queues`` as live callbacks would (blocking on the lidar ring).

    ``rate`` 1.0 paces by message time (real time), None goes as fast as the worker. Returns scans pushed.
    """
    wall0 = bag0 = None
    scans = 0
    for kind, t, msg in events:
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
    return scans


def replay_events(
    events: Iterable[tuple[str, float, object]],
    config,
    pipeline=None,
    out_dir: str | Path | None = None,
    rate: float | None = None,
    serve: bool = False,
    force: bool = False,
    on_progress: ProgressCallback | None = None,
    on_finish_progress: ProgressCallback | None = None,
    listeners: list | None = None,
    total_scans: int = 0,
    source_stats: Callable[[], dict] | None = None,
) -> ReplayResult:
    """Run typed ``(kind, t, msg)`` events through the service handlers and finish the map.

    The in-process path of ``treeslam demo``: ``replay_events(sim.api.simulate_events(...), config)``.
    ``rate`` 1.0 is real time, None as fast as possible; ``serve`` publishes
    tree and pose updates and answers queries over Zenoh while it runs
    (``config.service.session``); ``listeners`` get every update in process
    (``on_trees(payloads)``, ``on_pose(payload)``); ``out_dir`` gets the
    same files as ``treeslam map``. ``pipeline`` (default ``make_pipeline(config)``) is closed at the end
    when it is a ``PipelineProcess``.
    """
    if rate is not None and rate <= 0:
        raise ConfigError(f"--rate must be > 0, got {rate}")
    out = prepare_output_dir(out_dir, force=force) if out_dir is not None else None
    start = time.monotonic()
    pipeline = pipeline if pipeline is not None else make_pipeline(config)
    core = ServiceCore(config, pipeline)
    core.listeners.extend(listeners or [])
    node = None
    if serve:
        from service.node import ZenohNode

        node = ZenohNode(core, subscribe_inputs=False).open()
    try:
        core.start()
        try:
            feed_events(core, events, rate, on_progress, total_scans)
        finally:
            core.stop(timeout=None)
        map_result = pipeline.finish(on_finish_progress)
        map_result = _with_tree_ids(map_result, core.publish_final_trees(list(map_result.trees)))
        status = core.status()
    finally:
        if node is not None:
            node.close()
        if isinstance(pipeline, PipelineProcess):
            pipeline.close()
    result = ReplayResult(map_result, status, source_stats() if source_stats else {}, out, time.monotonic() - start)
    if out is not None:
        write_replay_outputs(result, config, out)
    return result


def _with_tree_ids(map_result, trees: list):
    """The ``MapResult`` with the service's tree ids in ``trees`` and in the DBH estimates (``trees.csv``)."""
    from dataclasses import replace

    estimates = list(getattr(map_result, "tree_estimates", []))
    if len(estimates) == len(trees):
        estimates = [replace(e, tree_id=t.tree_id) for e, t in zip(estimates, trees)]
        return replace(map_result, trees=trees, tree_estimates=estimates)
    return replace(map_result, trees=trees)


def replay_bag(bag_path: str | Path, config, out_dir: str | Path | None = None, **kwargs) -> ReplayResult:
    """Replay a ROS1/ROS2 bag through the service handlers (see ``replay_events`` for the options)."""
    from slam.bag import BagStats, bag_info, read_events

    info = bag_info(bag_path, config.sensors)
    stats = BagStats()
    return replay_events(
        read_events(bag_path, config.sensors, stats),
        config,
        pipeline=make_pipeline(config, info),
        out_dir=out_dir,
        total_scans=info.counts.get("scan", 0),
        source_stats=stats.as_dict,
        **kwargs,
    )


def write_replay_outputs(result: ReplayResult, config, out: Path) -> None:
    """The same files as ``treeslam map`` (through ``slam.mapper``), plus the service status."""
    import json

    from slam.mapper import write_outputs

    write_outputs(result.map_result, out, config, extra={"service": result.status, "bag": result.bag_stats, "wall_s": round(result.wall_s, 3)})
    (out / "service_status.json").write_text(json.dumps(result.status, indent=2) + "\n")
