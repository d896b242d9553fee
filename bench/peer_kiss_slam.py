"""kiss-slam (KISS-ICP with loop closure) beside treeslam on the same simulated bag: APE and per-scan time.

    nice -n 10 .venv/bin/python bench/peer_kiss_slam.py RUN_DIR [--ours DIR ...] [--peer-venv .peers/kiss-slam]

``RUN_DIR`` is a ``treeslam simulate`` output (``sim.bag`` and ``truth/trajectory.tum``); each ``--ours DIR``
is a ``treeslam map`` output on that bag (its ``trajectory.tum`` is scored the same way).

kiss-slam 0.0.2 and its ``map_closures`` pin numpy < 2.3, pydantic < 2.14 and typer < 0.26, which would
downgrade treeslam's own environment. So it lives in a venv of its own (created on first use with
``pip install kiss-slam pillow matplotlib rosbags``) and runs as its CLI, ``kiss_slam_pipeline BAG
--dataloader rosbag``; this script reads the TUM poses it writes. kiss-slam estimates the lidar frame; the
poses are moved to the base frame with the bag's own lidar extrinsic before the APE (evo, SE(3)-aligned).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def ensure_peer_venv(venv: Path) -> Path:
    """The ``kiss_slam_pipeline`` executable of the isolated venv, created on first use."""
    exe = venv / "bin" / "kiss_slam_pipeline"
    if not exe.exists():
        print(f"# creating the peer venv {venv} (kiss-slam, pillow, matplotlib, rosbags)", flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "kiss-slam", "pillow", "matplotlib", "rosbags"], check=True)
    return exe


def run_kiss_slam(exe: Path, bag: Path, topic: str) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """Run kiss-slam on ``bag``; returns stamps (N,), lidar poses (N,4,4), wall seconds and its own metrics."""
    from treeslam.tum import read_tum

    with tempfile.TemporaryDirectory(prefix="kiss-slam-") as work:
        t0 = time.perf_counter()
        proc = subprocess.run([str(exe), str(bag.resolve()), "--dataloader", "rosbag", "--topic", topic],
                              cwd=work, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"kiss_slam_pipeline failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
        found = sorted(Path(work).glob("slam_output/*/*_poses_tum.txt"))
        if not found:
            raise RuntimeError(f"kiss_slam_pipeline wrote no *_poses_tum.txt under {work}/slam_output")
        stamps, poses = read_tum(found[-1])
        metrics = {}
        log = found[-1].parent / "result_metrics.log"
        if log.exists():
            for name, key in (("Average Runtime", "runtime_ms"), ("Number of closures found", "closures"), ("Average Frequency", "hz")):
                m = re.search(rf"{name}\s*\|\s*([0-9.]+)", log.read_text())
                if m:
                    metrics[key] = float(m.group(1))
    return stamps, poses, wall, metrics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a `treeslam simulate` output folder")
    parser.add_argument("--ours", type=Path, action="append", default=[], help="a `treeslam map` output folder on the same bag")
    parser.add_argument("--peer-venv", type=Path, default=ROOT / ".peers" / "kiss-slam")
    args = parser.parse_args()

    from slam.bag import bag_extrinsics, bag_info
    from slam.evaluation import trajectory_errors
    from treeslam.config import load_config
    from treeslam.geometry import invert_se3
    from treeslam.tum import read_tum

    bag = args.run / "sim.bag"
    truth_stamps, truth_poses = read_tum(args.run / "truth" / "trajectory.tum")
    sensors = load_config().sensors
    T_base_lidar = bag_extrinsics(bag_info(bag, sensors), sensors).T_base_lidar
    stamps, lidar_poses, wall, metrics = run_kiss_slam(ensure_peer_venv(args.peer_venv), bag, sensors.topics.lidar)
    base_poses = T_base_lidar @ lidar_poses @ invert_se3(T_base_lidar)
    rows = [("kiss-slam 0.0.2", trajectory_errors(stamps, base_poses, truth_stamps, truth_poses),
             f"{metrics.get('runtime_ms', float('nan')):.0f} ms/scan (its log), {wall:.0f} s wall, "
             f"{metrics.get('closures', float('nan')):.0f} closures")]
    for ours in args.ours:
        s, p = read_tum(ours / "trajectory.tum")
        rows.append((f"treeslam {ours.name}", trajectory_errors(s, p, truth_stamps, truth_poses), ""))
    print(f"# {bag}: {len(truth_stamps)} truth poses")
    print("| run | APE RMSE (cm) | APE max (cm) | RPE per m (cm) | poses | time |")
    print("|---|---|---|---|---|---|")
    for name, err, note in rows:
        print(f"| {name} | {100 * err['ape_rmse']:.2f} | {100 * err['ape_max']:.2f} | {100 * err['rpe_rmse']:.2f} | {err['matched']} | {note} |")


if __name__ == "__main__":
    main()
