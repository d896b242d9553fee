"""Run the pipeline over an event stream and write a ``MapResult`` to an output folder.

``write_outputs`` is the one writer of ``trajectory.tum``, ``map.ply``,
``trees.csv``, ``config.yaml`` and ``summary.json``, used by ``treeslam map``
and ``treeslam replay`` alike. ``map_bag`` maps a bag; a run that stops early
(an exception or Ctrl-C) still writes what it has, marked
``"complete": false`` in ``summary.json``, and the exception goes on.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from dbh.io import write_map_ply
from slam.pipeline import MapResult, Pipeline
from treeslam.config import dump_config
from treeslam.progress import ProgressCallback
from treeslam.tum import write_tum

log = logging.getLogger(__name__)


def read_ply_points(path: str | Path) -> np.ndarray:
    """Points (N,3) float32 of a ``map.ply`` (or any map ``dbh.io.read_map`` reads)."""
    from dbh.io import read_map

    return np.asarray(read_map(path).points, np.float32)


def write_trees_csv(path: str | Path, result: MapResult) -> None:
    """``trees.csv`` in the DBH library's format (``dbh.io``), with the pipeline's tree ids and observation counts."""
    from dbh.io import write_trees_csv as write_dbh_trees

    write_dbh_trees(path, list(result.tree_estimates), extra_columns=["n_observations"])


def write_outputs(result: MapResult, out: str | Path, config, extra: dict | None = None) -> None:
    """Write trajectory.tum, map.ply, trees.csv, config.yaml and summary.json into ``out`` (which exists), and
    map_trajectory.tum when the map was built from other poses than the trajectory (graph mode's stem alignment)."""
    out = Path(out)
    write_tum(out / "trajectory.tum", result.stamps, result.poses)
    if result.map_poses is not None:
        write_tum(out / "map_trajectory.tum", result.stamps, result.map_poses)
    write_map_ply(out / "map.ply", result.map_points, result.map_hits)
    write_trees_csv(out / "trees.csv", result)
    dump_config(config, out)
    summary = {"complete": bool(result.complete), "mode": config.slam.mode, **{k: v for k, v in result.stats.items()}}
    if extra:
        summary.update(extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")


def run_events(pipeline: Pipeline, events: Iterable[tuple[str, float, object]], total_scans: int = 0, on_progress: ProgressCallback | None = None) -> dict:
    """Feed ``(kind, t, msg)`` events to the pipeline; returns timing figures (s) of the scan handling."""
    scan_times: list[float] = []
    done = 0
    for kind, t, msg in events:
        t0 = time.perf_counter()
        pipeline.handle(kind, t, msg)
        if kind == "scan":
            scan_times.append(time.perf_counter() - t0)
            done += 1
            if on_progress is not None:
                on_progress(done, total_scans)
    arr = np.asarray(scan_times) if scan_times else np.zeros(1)
    return {"scan_time_median_s": float(np.median(arr)), "scan_time_p99_s": float(np.percentile(arr, 99)), "scan_time_total_s": float(arr.sum())}


def map_bag(bag_path: str | Path, out: str | Path, config, on_progress: ProgressCallback | None = None, estimate_trees: bool = True,
            anchor: tuple[np.ndarray, np.ndarray] | None = None) -> MapResult:
    """Map a bag into ``out`` (an existing, prepared folder); partial runs still write, marked incomplete.

    ``anchor`` (stamps, poses) places the first scan (see ``Pipeline``)."""
    from slam.bag import BagStats, bag_extrinsics, bag_info, read_events

    info = bag_info(bag_path, config.sensors)
    pipeline = Pipeline(config, bag_extrinsics(info, config.sensors), anchor=anchor)
    bag_stats = BagStats()
    timing: dict = {}
    complete = False
    started = time.perf_counter()
    try:
        timing = run_events(pipeline, read_events(bag_path, config.sensors, bag_stats), info.counts.get("scan", 0), on_progress)
        complete = True
    finally:
        wall = time.perf_counter() - started
        extra = {"bag": str(bag_path), "wall_time_s": wall, **bag_stats.as_dict(), **timing}
        scans = pipeline.stats().get("scans", 0)
        extra["rate_hz"] = scans / wall if wall > 0 else 0.0
        if not complete:
            log.warning("mapping stopped early after %d scans: writing a partial result", scans)
        try:
            result = pipeline.finish(complete=complete, estimate_trees=estimate_trees)
        finally:
            pipeline.close()
        write_outputs(result, out, config, extra)
    result.stats.update(extra)
    return result
