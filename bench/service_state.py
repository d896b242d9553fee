"""How long the service's crash-safe writes take (SQLite WAL, synchronous=FULL).

* ``commit_scan``: the trees one scan changed, committed before they are published;
* ``checkpoint``: a pipeline state blob of a given size;
* ``--graph S``: a real graph-mode pipeline on a simulated drive of S seconds,
  checkpointed every 5 s of driving: ``state()``, the checkpoint (clouds
  written incrementally) against its peer in the same run (the whole state
  pickled into one blob), the bytes, and the restore (load + replay) at the end.

The peer, measured in the same run on the same disk, is write-then-rename of
the whole tree list as one JSON file with fsync (the other crash-safe option).

    nice -n 10 .venv/bin/python bench/service_state.py [--graph 40 [--in-process]]
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _trees(n: int, seq0: int = 0) -> list[dict]:
    rng = np.random.default_rng(n)
    return [
        {"schema": "treeslam.tree/1", "id": i, "x": float(x), "y": float(y), "z_ground": 0.0, "dbh_m": float(d), "dbh_sigma_m": 0.01,
         "status": "ok", "n_observations": 3, "updated_at": 1.0, "seq": seq0 + i + 1}
        for i, (x, y, d) in enumerate(zip(rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(0.1, 0.6, n)))
    ]


def _stats(seconds: list[float]) -> str:
    ms = np.array(seconds) * 1e3
    return f"median {np.median(ms):7.2f} ms  p99 {np.percentile(ms, 99):7.2f} ms  (n={len(ms)})"


def _write_then_rename(path: Path, trees: list[dict]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as f:
        json.dump(trees, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def graph_checkpoints(seconds: float, every_s: float = 5.0, own_process: bool = True) -> None:
    """Checkpoint a real graph-mode pipeline every ``every_s`` of a simulated drive; restore the last one
    (``own_process``: the back end and the map stage in their own process, ``slam.graph.own_process``)."""
    import pickle

    from service.state import ServiceState
    from sim.run import Simulation, make_config
    from slam.pipeline import Pipeline

    config = make_config(site="mature", trajectory="loop", speed_m_s=1.0, duration_s=seconds)
    graph = config.slam.graph.model_copy(update={"own_process": own_process})
    config = config.model_copy(update={"slam": config.slam.model_copy(update={"mode": "graph", "graph": graph})})
    simulation = Simulation(config)
    anchor = simulation.truth_trajectory()
    pipeline = Pipeline(config, anchor=anchor)
    where = "in a process of their own" if own_process else "in this process (--in-process)"
    print(f"graph mode, mature loop, {seconds:.0f} s at 1 m/s, a checkpoint every {every_s:.0f} s of driving; back end and map stage {where}")
    print("  drive_s  state_ms  checkpoint_ms  written_MB  peer_full_pickle_ms  peer_MB  state_total_MB  clouds")
    with tempfile.TemporaryDirectory() as tmp:
        state = ServiceState(Path(tmp) / "state")
        peer = ServiceState(Path(tmp) / "peer")
        next_at = None
        last_t = 0.0
        for kind, t, msg in simulation.events():
            pipeline.handle(kind, t, msg)
            next_at = t + every_s if next_at is None else next_at
            last_t = t
            if kind == "scan" and t >= next_at:
                next_at += every_s
                t0 = time.perf_counter()
                snapshot = pipeline.state()
                t1 = time.perf_counter()
                seconds_cp = state.checkpoint(snapshot, stamp=t, meta={"seq": 0})
                written = state.load().meta["checkpoint_bytes"]
                seconds_peer = peer.checkpoint({"state": snapshot}, stamp=t, meta={"seq": 0})
                peer_bytes = peer.load().meta["checkpoint_bytes"]
                total = len(pickle.dumps(snapshot, protocol=pickle.HIGHEST_PROTOCOL))
                print(f"  {t - anchor[0][0]:7.1f}  {1e3 * (t1 - t0):8.1f}  {1e3 * seconds_cp:13.1f}  {written / 1e6:10.2f}  "
                      f"{1e3 * seconds_peer:19.1f}  {peer_bytes / 1e6:7.2f}  {total / 1e6:14.2f}  {len(snapshot.clouds):6d}")
        t0 = time.perf_counter()
        stored = state.load()
        t1 = time.perf_counter()
        resumed = Pipeline(config, anchor=anchor)
        resumed.restore(stored.pipeline_state)
        t2 = time.perf_counter()
        n_kf = resumed.stats().get("keyframes", 0)
        print(f"  restore of the last checkpoint: load {1e3 * (t1 - t0):.1f} ms, Pipeline.restore (graph replay of {n_kf} keyframes) "
              f"{1e3 * (t2 - t1):.1f} ms; the run's own ISAM2 updates summed {1e3 * sum(pipeline.backend.update_seconds):.1f} ms; "
              f"drive ended at {last_t - anchor[0][0]:.1f} s")
        state.close()
        peer.close()


def main() -> int:
    from service.state import ServiceState

    if "--graph" in sys.argv:
        graph_checkpoints(float(sys.argv[sys.argv.index("--graph") + 1]), own_process="--in-process" not in sys.argv)
        return 0

    repeats = 100
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        state = ServiceState(tmp / "state")
        state.commit_scan(_trees(1000), {"seq": 1000})  # a site's worth of trees already stored
        print(f"state file on {tmp}, 1000 trees stored")
        for batch in (1, 10, 100):
            times = []
            for r in range(repeats):
                trees = _trees(batch, seq0=1000 + r * batch)
                t0 = time.perf_counter()
                state.commit_scan(trees, {"seq": trees[-1]["seq"]})
                times.append(time.perf_counter() - t0)
            print(f"  commit_scan {batch:4d} changed trees: {_stats(times)}")
        for megabytes in (1, 10):
            blob = np.random.default_rng(0).bytes(megabytes * 2**20)
            times = []
            for _ in range(10):
                t0 = time.perf_counter()
                state.checkpoint(blob, stamp=1.0, meta={"seq": 1})
                times.append(time.perf_counter() - t0)
            print(f"  checkpoint {megabytes:3d} MB pipeline state:   {_stats(times)}")
        state.close()

        peer = tmp / "trees.json"
        all_trees = _trees(1000)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            _write_then_rename(peer, all_trees)
            times.append(time.perf_counter() - t0)
        print(f"  peer: write-then-rename 1000-tree JSON + fsync: {_stats(times)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
