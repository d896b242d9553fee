"""How long a finished map takes from the pipeline's child to the service: pickled through the socket
(what ``PipelineProcess.finish`` did) against a memory-mapped ``.npy`` file (what it does now,
``service.process.finish_to_file``).

    nice -n 10 .venv/bin/python bench/service_finish.py               # 7.9 M points (the 60 s mature bag's map), 3 runs
    nice -n 10 .venv/bin/python bench/service_finish.py --points 1000000 --runs 5
"""

from __future__ import annotations

import argparse
import importlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

_MAP: dict = {}


def make(pipeline, n: int) -> None:
    """In the child: a map of ``n`` float32 points."""
    _MAP["points"] = np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)


def get(pipeline) -> np.ndarray:
    """In the child: the map, returned through the socket."""
    return _MAP["points"]


def save(pipeline, path: str) -> None:
    """In the child: the map saved to ``path`` for the service to memory-map."""
    np.save(path, _MAP["points"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=7_933_756)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    if not (1 <= args.points <= 50_000_000 and 1 <= args.runs <= 20):
        parser.error("bounded benchmark: 1-50 M points, 1-20 runs")

    from service.process import PipelineProcess
    from treeslam.config import load_config

    fns = importlib.import_module("service_finish")  # by module name, so the child can unpickle the functions
    with PipelineProcess(load_config()) as pipeline:
        pipeline.run(fns.make, args.points)
        for _ in range(args.runs):
            t0 = time.perf_counter()
            through_socket = pipeline.run(fns.get)
            t1 = time.perf_counter()
            folder = tempfile.mkdtemp(prefix="treeslam-bench-")
            try:
                path = os.path.join(folder, "map.npy")
                t2 = time.perf_counter()
                pipeline.run(fns.save, path)
                through_file = np.load(path, mmap_mode="r")
                through_file.max()  # touches every page of the file, as writing map.ply does
                t3 = time.perf_counter()
                same = np.array_equal(through_socket, through_file)
            finally:
                shutil.rmtree(folder)
            print(f"{args.points} points ({through_socket.nbytes / 1e6:.0f} MB): socket {t1 - t0:.3f} s, "
                  f"file + mmap + one read of every page {t3 - t2:.3f} s, same points: {same}; load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
