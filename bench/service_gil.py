"""How long the service's worker keeps other threads (the Zenoh query callbacks) from the GIL.

A probe thread sleeps 1 ms in a loop and records how late it wakes: waking
needs the GIL, so the lateness is what a query callback waits behind the
worker. The pipeline runs a simulated drive in the main thread, as the
service's worker does. The peer, in the same run, is the probe with the
process idle (the machine's own scheduling noise). Waits over 15 ms are
attributed to the innermost pipeline stage running at that moment (stages
wrapped by name: these are the calls that hold the GIL).

With ``--process`` the pipeline runs in its child process
(``service.process.PipelineProcess``, as ``treeslam serve`` runs it) and the
main thread only forwards the events and waits for the replies, as the
worker does: the probe then measures what is left of the wait in the
service's process (stages run in the child, so no attribution).

    nice -n 10 .venv/bin/python bench/service_gil.py [--mode graph|icp] [--duration 10] [--process]
"""

from __future__ import annotations

import argparse
import functools
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = {  # module attribute -> label
    ("slam.pipeline", "deskew_scan"): "deskew",
    ("slam.pipeline", "preprocess"): "preprocess (small_gicp downsample + covariances)",
    ("slam.pipeline", "register_scan"): "register (small_gicp)",
    ("slam.pipeline", "voxel_downsample"): "map voxel downsample",
    ("slam.localmap", "LocalMap.insert"): "local map insert",
    ("slam.graph.backend", "GraphBackend._detect"): "trunk detection",
    ("slam.graph.backend", "GraphBackend._add_keyframe"): "keyframe (GTSAM)",
}


def _wrap(spans: list, module: str, path: str, label: str) -> None:
    import importlib

    owner = importlib.import_module(module)
    *parents, name = path.split(".")
    for part in parents:
        owner = getattr(owner, part)
    original = getattr(owner, name)

    @functools.wraps(original)
    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            spans.append((start, time.perf_counter(), label))

    setattr(owner, name, timed)


def _probe(seconds: float | None, work=None) -> tuple[list[tuple[float, float]], float]:
    """(wake time, lateness s) of a 1 ms sleeper while ``work()`` runs (or for ``seconds``)."""
    out: list[tuple[float, float]] = []
    stop = threading.Event()

    def loop() -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            time.sleep(0.001)
            out.append((t0, time.perf_counter() - t0 - 0.001))

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    start = time.perf_counter()
    work() if work else time.sleep(seconds)
    elapsed = time.perf_counter() - start
    stop.set()
    thread.join()
    return out, elapsed


def _line(name: str, waits: list[tuple[float, float]], elapsed: float) -> np.ndarray:
    ms = np.array([w for _, w in waits]) * 1e3
    print(f"  {name:>22}: {elapsed:5.1f} s, {len(ms)} wakes, late median {np.median(ms):6.2f} ms, "
          f"p99 {np.percentile(ms, 99):6.2f} ms, max {ms.max():6.1f} ms")
    return ms


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mode", choices=["graph", "icp"], default="graph")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of simulated drive")
    parser.add_argument("--process", action="store_true", help="the pipeline in its own process, as treeslam serve runs it")
    args = parser.parse_args()
    if not 0 < args.duration <= 60:
        parser.error("bounded benchmark: --duration in (0, 60]")

    from sim.run import Simulation, make_config
    from slam.pipeline import Pipeline

    sys.setswitchinterval(0.001)  # what treeslam serve sets
    config = make_config(site="young", trajectory="loop", speed_m_s=1.0, duration_s=args.duration)
    config = config.model_copy(update={"slam": config.slam.model_copy(update={"mode": args.mode})})
    simulation = Simulation(config)
    events = list(simulation.events())
    spans: list[tuple[float, float, str]] = []
    if args.process:
        from service.process import PipelineProcess

        pipeline = PipelineProcess(config, anchor=simulation.truth_trajectory())
        pipeline.stats()  # the child is up
    else:
        for (module, path), label in STAGES.items():
            _wrap(spans, module, path, label)
        pipeline = Pipeline(config, anchor=simulation.truth_trajectory())

    def drive() -> None:
        for kind, t, msg in events:
            pipeline.handle(kind, t, msg)

    where = "in its own process" if args.process else "in this process"
    print(f"GIL wait of a 1 ms sleeper thread, slam.mode {args.mode}, {args.duration:g} s drive, pipeline {where}, switch interval 1 ms")
    idle, idle_s = _probe(3.0)
    busy, busy_s = _probe(None, drive)
    _line("process idle (peer)", idle, idle_s)
    _line("pipeline running", busy, busy_s)
    if args.process:
        pipeline.close()
    blame: Counter = Counter()
    long_waits = [(t, w) for t, w in busy if w > 0.015]
    for t, w in long_waits:
        overlapping = sorted((end - start, label) for start, end, label in spans if start <= t + w and end >= t)
        blame[overlapping[0][1] if overlapping else "outside the wrapped stages"] += 1
    print(f"  waits over 15 ms: {len(long_waits)}; innermost stage running at the time:")
    for label, n in blame.most_common():
        print(f"    {n:5d}  {label}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
