"""Where ``treeslam replay --fast`` spends its wall time: up to the first scan, the scans (up to
``finish()``), ``finish()`` (map rebuild and DBH in the pipeline's process, the map back), the outputs.

    nice -n 10 .venv/bin/python bench/service_replay.py BAG OUT [--mode graph]
    nice -n 10 .venv/bin/treeslam map BAG --out OUT2 --mode graph -q      # the peer, timed with /usr/bin/time
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bag")
    parser.add_argument("out", help="output folder (overwritten)")
    parser.add_argument("--mode", choices=["graph", "icp"], default="graph")
    args = parser.parse_args()

    import service.replay as replay
    from service.process import PipelineProcess
    from treeslam.config import load_config

    marks: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            marks[f"{name}0"] = time.monotonic()
            try:
                return fn(*a, **k)
            finally:
                marks[f"{name}1"] = time.monotonic()
        return wrapper

    PipelineProcess.finish = timed("finish", PipelineProcess.finish)
    replay.write_replay_outputs = timed("write", replay.write_replay_outputs)

    def on_progress(done: int, total: int) -> None:
        marks.setdefault("first", time.monotonic())

    config = load_config(overrides={"slam": {"mode": args.mode}})
    t0 = time.monotonic()
    result = replay.replay_bag(args.bag, config, args.out, rate=None, force=True, on_progress=on_progress)
    t1 = time.monotonic()
    print(f"{result.status['handled']['lidar']} scans, {len(result.map_result.trees)} trees: total {t1 - t0:.1f} s; "
          f"to the first scan {marks['first'] - t0:.1f} s, scans {marks['finish0'] - marks['first']:.1f} s, "
          f"finish {marks['finish1'] - marks['finish0']:.1f} s, outputs {marks['write1'] - marks['write0']:.1f} s; "
          f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
