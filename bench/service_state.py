"""How long the service's crash-safe writes take (SQLite WAL, synchronous=FULL).

* ``commit_scan``: the trees one scan changed, committed before they are published;
* ``checkpoint``: a pipeline state blob of a given size.

The peer, measured in the same run on the same disk, is write-then-rename of
the whole tree list as one JSON file with fsync (the other crash-safe option).

    nice -n 10 .venv/bin/python bench/service_state.py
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


def main() -> int:
    from service.state import ServiceState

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
