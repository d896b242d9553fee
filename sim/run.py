"""A simulation run: a forest, the vehicle's trajectory through it, and the three sensor streams.

``Simulation`` is transport-free: ``events()`` yields time-ordered
``("scan" | "imu" | "odom", t, msg)`` tuples with ``slam.types`` messages, so
a pipeline can be fed directly in tests. ``write_run`` writes the same
events into a ROS bag plus the ground truth files.

Times: ``msg.stamp`` is ROS time (``sim.start_stamp_s`` + run seconds). The
event time ``t`` of a scan is the end of its sweep (when a driver would
publish it); ``Scan.stamp`` is the start of the sweep.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from sim.forest import Forest, build_forest
from sim.imu import ImuSeries, simulate_imu
from sim.lidar import Hdl32, ScanHits
from sim.odometry import OdomSeries, simulate_odometry
from sim.trajectory import Path2D, Trajectory, path_polyline
from slam.types import Scan
from treeslam.config import TreeslamConfig, config_from_dict, load_config, merge_overrides
from treeslam.progress import ProgressCallback

log = logging.getLogger(__name__)

BAG_NAMES = {"ros1": "sim.bag", "ros2": "sim", "mcap": "sim"}
"""Where ``write_run`` puts the bag inside the output folder, per format."""

# independent random streams of one seed, so one part never shifts another's numbers
_STREAM_SCAN, _STREAM_IMU, _STREAM_ODOM = 1, 2, 3


def make_config(config_path: str | Path | None = None, **sim_overrides: Any) -> TreeslamConfig:
    """Load a config (defaults when ``config_path`` is None) with ``sim`` keys overridden; None values are ignored.

    Bad values raise ``ConfigError`` with the key path, e.g. ``sim.speed_m_s``.
    """
    base = load_config(config_path)
    overrides = {k: v for k, v in sim_overrides.items() if v is not None}
    if not overrides:
        return base
    data = base.model_dump(mode="json")
    data["sim"] = merge_overrides(data["sim"], overrides)
    return config_from_dict(data, "options" if config_path is None else f"{config_path} with options")


class Simulation:
    """One seeded run: site, trajectory, IMU and odometry series, and scans made on demand."""

    def __init__(self, config: TreeslamConfig | None = None, forest: Forest | None = None):
        self.config = config if config is not None else TreeslamConfig()
        sim, sensors = self.config.sim, self.config.sensors
        self.forest = forest if forest is not None else build_forest(sim.site, sim.seed)
        preset = self.forest.preset
        path = Path2D(path_polyline(sim.trajectory, preset.width_m, preset.length_m))
        self.trajectory = Trajectory(path, self.forest.terrain, sim.speed_m_s, sim.duration_s)
        self.lidar = Hdl32(sim.lidar, sensors.lidar.matrix(), sensors.lidar_frame)
        self.imu: ImuSeries = simulate_imu(self.trajectory, sim.imu, sensors.imu.matrix(), np.random.default_rng([sim.seed, _STREAM_IMU]))
        self.odom: OdomSeries = simulate_odometry(self.trajectory, sim.odom, np.random.default_rng([sim.seed, _STREAM_ODOM]))
        self.start_stamp = sim.start_stamp_s
        self.n_scans = int(np.floor(self.trajectory.duration / self.lidar.period + 1e-9))
        """Number of complete sweeps in the run."""

    @property
    def duration(self) -> float:
        return self.trajectory.duration

    def scan(self, index: int, with_world: bool = True) -> tuple[Scan, ScanHits]:
        """Sweep ``index`` (0-based) and its world-frame detail; the same index always gives the same scan."""
        if not 0 <= index < self.n_scans:
            raise IndexError(f"scan index {index} outside 0..{self.n_scans - 1}")
        t_start = index * self.lidar.period
        rng = np.random.default_rng([self.config.sim.seed, _STREAM_SCAN, index])
        return self.lidar.sweep(self.forest, self.trajectory, t_start, rng, self.start_stamp + t_start, with_world)

    def scan_stamps(self, scan_stride: int = 1) -> np.ndarray:
        """ROS stamps (s) of the sweeps ``0, stride, 2*stride, ...`` (each sweep's start)."""
        return self.start_stamp + np.arange(0, self.n_scans, scan_stride) * self.lidar.period

    def base_poses(self, stamps: np.ndarray) -> np.ndarray:
        """Ground-truth T_world_base (N,4,4) at ROS stamps (s)."""
        return self.trajectory.poses(np.asarray(stamps, float) - self.start_stamp)

    def truth_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth base poses at the IMU rate: ROS stamps (N,) and T_world_base (N,4,4)."""
        return self.start_stamp + self.imu.t, self.trajectory.poses(self.imu.t)

    def events(self, scan_stride: int = 1, on_progress: ProgressCallback | None = None) -> Iterator[tuple[str, float, Any]]:
        """Time-ordered ``(kind, t, msg)``: ``"scan"`` (``Scan``), ``"imu"`` (``ImuSample``), ``"odom"`` (``OdomSample``).

        ``t`` is ROS time (s): a sample's stamp, or the end of a sweep for a scan.
        ``on_progress(done, total)`` counts scans.
        """
        sensors = self.config.sensors
        scan_ids = np.arange(0, self.n_scans, max(int(scan_stride), 1))
        period = self.lidar.period
        times = np.concatenate([(scan_ids + 1) * period, self.imu.t, self.odom.t])
        kinds = np.concatenate([np.zeros(len(scan_ids), int), np.ones(len(self.imu.t), int), np.full(len(self.odom.t), 2)])
        index = np.concatenate([scan_ids, np.arange(len(self.imu.t)), np.arange(len(self.odom.t))])
        # at equal times (to the nanosecond) IMU and odometry go first: a scan comes with the samples covering it
        order = np.lexsort((np.where(kinds == 0, 3, kinds), np.round(times * 1e9).astype(np.int64)))
        done = 0
        for k in order:
            kind, i, t = kinds[k], int(index[k]), float(self.start_stamp + times[k])
            if kind == 0:
                scan, _ = self.scan(i, with_world=False)
                yield "scan", t, scan
                done += 1
                if on_progress is not None:
                    on_progress(done, len(scan_ids))
            elif kind == 1:
                yield "imu", t, self.imu.sample(i, self.start_stamp, sensors.imu_frame)
            else:
                yield "odom", t, self.odom.sample(i, self.start_stamp, "odom", sensors.base_frame)


@dataclass
class RunSummary:
    """What ``write_run`` wrote."""

    out: Path
    bag: Path
    format: str
    n_scans: int
    n_imu: int
    n_odom: int
    n_trees: int
    duration_s: float
    path_length_m: float
    n_points: int

    def lines(self) -> list[str]:
        return [
            f"bag        {self.bag} ({self.format}): {self.n_scans} scans, {self.n_imu} imu, {self.n_odom} odom, {self.n_points} points",
            f"run        {self.duration_s:.1f} s, {self.path_length_m:.1f} m of trajectory",
            f"truth      {self.out / 'truth' / 'trees.csv'} ({self.n_trees} trees), {self.out / 'truth' / 'trajectory.tum'}",
        ]


def write_trees_csv(path: str | Path, trees) -> None:
    """``tree_id,species,x,y,z_ground,dbh_m,lean_deg`` (metres, degrees), one row per tree."""
    from sim.forest import TreeTruth

    lines = [",".join(TreeTruth.CSV_COLUMNS)]
    lines += [f"{t.tree_id},{t.species},{t.x:.4f},{t.y:.4f},{t.z_ground:.4f},{t.dbh_m:.4f},{t.lean_deg:.3f}" for t in trees]
    Path(path).write_text("\n".join(lines) + "\n")


def write_run(
    out: str | Path,
    config: TreeslamConfig | None = None,
    fmt: str = "ros1",
    force: bool = False,
    on_progress: ProgressCallback | None = None,
) -> RunSummary:
    """Simulate and write ``out/<bag>``, ``out/truth/{trees.csv,trajectory.tum}``, ``out/site.yaml``, ``out/config.yaml``.

    The bag is ``out/sim.bag`` for ``ros1`` and the folder ``out/sim/`` for ``ros2`` (sqlite3) and ``mcap``.
    A non-empty ``out`` is refused unless ``force`` (then its previous bag and truth are replaced).
    """
    import shutil

    import yaml

    from sim.bag import BAG_FORMATS, BagWriter
    from treeslam.config import dump_config
    from treeslam.errors import ConfigError
    from treeslam.outputs import prepare_output_dir
    from treeslam.tum import write_tum

    if fmt not in BAG_FORMATS:
        raise ConfigError(f"unknown bag format {fmt!r}; choose one of {', '.join(BAG_FORMATS)}")
    config = config if config is not None else TreeslamConfig()
    out = prepare_output_dir(out, force=force)
    bag_path = out / BAG_NAMES[fmt]
    for old in (out / "sim.bag", out / "sim", out / "truth"):
        if old.is_dir():
            shutil.rmtree(old)
        elif old.exists():
            old.unlink()
    sim = Simulation(config)
    counts = {"scan": 0, "imu": 0, "odom": 0}
    n_points = 0
    imu = config.sim.imu
    with BagWriter(bag_path, fmt, config.sensors, gyro_variance=imu.gyro_noise_density**2 * imu.rate_hz,
                   accel_variance=imu.accel_noise_density**2 * imu.rate_hz) as writer:
        for kind, t, msg in sim.events(on_progress=on_progress):
            writer.write(kind, t, msg)
            counts[kind] += 1
            if kind == "scan":
                n_points += len(msg)
    (out / "truth").mkdir()
    write_trees_csv(out / "truth" / "trees.csv", sim.forest.trees)
    write_tum(out / "truth" / "trajectory.tum", *sim.truth_trajectory())
    site = {
        "site": sim.forest.summary(),
        "trajectory": {
            "kind": config.sim.trajectory,
            "speed_m_s": config.sim.speed_m_s,
            "duration_s": sim.duration,
            "path_length_m": sim.trajectory.path.length,
            "start_stamp_s": sim.start_stamp,
        },
        "bag": {"path": bag_path.name, "format": fmt, "topics": config.sensors.topics.model_dump()},
        "config": config.model_dump(mode="json"),
    }
    (out / "site.yaml").write_text(yaml.safe_dump(site, sort_keys=False))
    dump_config(config, out)
    log.info("wrote %s", bag_path)
    driven = float(sim.trajectory.distance(np.array([sim.duration]))[0])
    return RunSummary(out, bag_path, fmt, counts["scan"], counts["imu"], counts["odom"], len(sim.forest.trees), sim.duration, driven, n_points)
