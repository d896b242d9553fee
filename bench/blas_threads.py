"""CPU that idle BLAS threads burn: the pipeline with one BLAS thread (the default) beside one per core.

    nice -n 10 .venv/bin/python bench/blas_threads.py                       # young, 20 s, graph mode, 3 rounds
    nice -n 10 .venv/bin/python bench/blas_threads.py --site mature --duration 30 --mode icp

Each run is a fresh interpreter (``--child``) that maps the same simulated drive the way ``treeslam map`` does
(``Pipeline.handle`` every event, the graph back end in its own process). The peer run sets
``OPENBLAS_NUM_THREADS`` to the core count, which is OpenBLAS's own default and what the pipeline had before
``treeslam.blas``; the user's setting always wins over ours. The two alternate, ``--rounds`` times each, so that
both see the same machine. Prints per run the wall time, the CPU of the pipeline's process and of its back end
(both summed over all their threads), and a hash of the trajectory; then the medians and the ratios.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from frontend_perf import process_cpu_s  # noqa: E402

from treeslam.blas import environment_with_threads  # noqa: E402


def run_child(site: str, duration: float, mode: str) -> dict:
    """Map one simulated drive in this process; wall and CPU seconds of the mapping, and a trajectory hash."""
    import sim  # noqa: F401  (import order of the sim package)
    from sim.api import simulate_events
    from slam.pipeline import Pipeline
    from treeslam.config import load_config

    events = list(simulate_events(site=site, duration=duration, seed=2))
    pipeline = Pipeline(load_config(None, overrides={"slam": {"mode": mode}}), None)
    backend_pid = getattr(pipeline.backend, "pid", None)
    backend_cpu0 = process_cpu_s(backend_pid) if backend_pid else 0.0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for kind, t, msg in events:
        pipeline.handle(kind, t, msg)
    stats = pipeline.stats()  # waits for the frames the back end still has in flight
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    backend_cpu = process_cpu_s(backend_pid) - backend_cpu0 if backend_pid else 0.0
    _, poses = pipeline.backend.trajectory()
    pipeline.close()
    return {"wall_s": wall, "cpu_s": cpu, "backend_cpu_s": backend_cpu, "scans": stats.get("scans", 0),
            "trajectory_md5": hashlib.md5(np.ascontiguousarray(poses, dtype=float).tobytes()).hexdigest()}


def spawn(args, blas_threads: int | None) -> dict:
    """Run one ``--child`` in a fresh interpreter with ``blas_threads`` (None: treeslam's default); its result."""
    cmd = [sys.executable, __file__, "--child", "--site", args.site, "--duration", str(args.duration), "--mode", args.mode]
    out = subprocess.run(cmd, env=environment_with_threads(blas_threads), check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--site", default="young")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of simulated drive")
    parser.add_argument("--mode", choices=["graph", "icp"], default="graph")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if not (0 < args.duration <= 300 and 1 <= args.rounds <= 10):
        parser.error("bounded benchmark: duration 0-300 s, 1-10 rounds")
    if args.child:
        print(json.dumps(run_child(args.site, args.duration, args.mode)))
        return 0
    cores = os.cpu_count() or 1
    names = {"one BLAS thread (default)": None, f"OPENBLAS_NUM_THREADS={cores} (peer)": cores}
    runs: dict[str, list[dict]] = {name: [] for name in names}
    for r in range(args.rounds):
        for name, threads in names.items():
            res = spawn(args, threads)
            runs[name].append(res)
            print(f"round {r + 1} {name:>30}: wall {res['wall_s']:6.2f} s, pipeline CPU {res['cpu_s']:6.2f} s, "
                  f"back end CPU {res['backend_cpu_s']:6.2f} s, {res['scans']} scans, trajectory {res['trajectory_md5'][:10]}",
                  flush=True)
    med = {name: {k: float(np.median([r[k] for r in rs])) for k in ("wall_s", "cpu_s", "backend_cpu_s")} for name, rs in runs.items()}
    (ours, o), (peer, p) = med.items()
    scans = max(runs[ours][0]["scans"], 1)
    for name, m in med.items():
        cpu_ms = 1e3 * (m["cpu_s"] + m["backend_cpu_s"]) / scans
        print(f"median {name:>30}: wall {m['wall_s']:6.2f} s, CPU {m['cpu_s'] + m['backend_cpu_s']:6.2f} s ({cpu_ms:.0f} ms per scan)")
    print(f"ratio default / peer: wall {o['wall_s'] / p['wall_s']:.2f}, "
          f"CPU {(o['cpu_s'] + o['backend_cpu_s']) / (p['cpu_s'] + p['backend_cpu_s']):.2f}")
    same = {r["trajectory_md5"] for rs in runs.values() for r in rs}
    print("trajectories identical in every run" if len(same) == 1 else f"trajectories differ: {sorted(same)}")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
