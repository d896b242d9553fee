"""Cost of answering one tree query inside the service (no Zenoh): parse, select, serialise;
and of one copy-on-write snapshot update (what the worker pays per scan).

The peer, measured in the same run, is the obvious pure-Python answer: loop
over the tree dicts, filter, sort by distance and ``json.dumps`` the result.

    nice -n 10 .venv/bin/python bench/service_query.py
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _naive(payloads: list[dict], x: float, y: float, radius: float, min_dbh: float) -> bytes:
    hits = []
    for p in payloads:
        d = math.hypot(p["x"] - x, p["y"] - y)
        if d <= radius and p["dbh_m"] is not None and p["dbh_m"] >= min_dbh:
            hits.append((d, p))
    hits.sort(key=lambda h: h[0])
    return json.dumps({"trees": [p for _, p in hits]}).encode()


def main() -> int:
    from service.trees import TreeStore, parse_tree_query
    from slam.types import TreeRecord

    rng = np.random.default_rng(4)
    print("per query: parse + select + serialise, radius 15 m, min_dbh 0.2 m, trees spread over 100 m x 100 m")
    for n in (200, 2000, 20000):
        store = TreeStore()
        xy = rng.uniform(-50, 50, (n, 2))
        store.apply([TreeRecord(i, float(x), float(y), 0.0, float(d), 0.01, "ok", 1, 0.0) for i, ((x, y), d) in enumerate(zip(xy, rng.uniform(0.1, 0.6, n)))])
        snapshot = store.snapshot()
        payloads = list(snapshot.payloads.values())
        centres = np.round(rng.uniform(-50, 50, (200, 2)), 2)
        ours, naive = [], []
        for cx, cy in centres:
            t0 = time.perf_counter()
            query = parse_tree_query({"near": f"{cx:.2f},{cy:.2f}", "radius": "15", "min_dbh": "0.2"})
            reply = snapshot.list_json(snapshot.select(query, 10000)).encode()
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            peer = _naive(payloads, cx, cy, 15.0, 0.2)
            naive.append(time.perf_counter() - t0)
            assert len(json.loads(reply)["trees"]) == len(json.loads(peer)["trees"])
        ours_us, naive_us = np.array(ours) * 1e6, np.array(naive) * 1e6
        print(
            f"  {n:6d} trees: service median {np.median(ours_us):8.1f} us p99 {np.percentile(ours_us, 99):8.1f} us | "
            f"naive loop median {np.median(naive_us):8.1f} us p99 {np.percentile(naive_us, 99):8.1f} us | "
            f"ratio {np.median(naive_us) / np.median(ours_us):.1f}x"
        )
        apply_s = []
        for _ in range(50):  # what the worker pays per scan: a new snapshot with 10 changed trees
            changed = [TreeRecord(int(i), float(rng.uniform(-50, 50)), 0.0, 0.0, 0.3, 0.01, "ok", 2, 1.0) for i in rng.integers(0, n, 10)]
            t0 = time.perf_counter()
            store.apply(changed)
            apply_s.append(time.perf_counter() - t0)
        apply_ms = np.array(apply_s) * 1e3
        print(f"  {n:6d} trees: update 10 changed trees (copy-on-write snapshot) median {np.median(apply_ms):.2f} ms p99 {np.percentile(apply_ms, 99):.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
