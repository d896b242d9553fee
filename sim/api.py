"""Library entry points other packages use: a perfectly localised truth map, and the event stream.

``truth_map`` places every simulated scan with the exact per-point ground-truth
sensor pose (a perfectly localised, perfectly deskewed map, no downsampling)
and returns it with the trees' truth, so DBH estimation can be developed and
measured without SLAM errors. ``simulate_events`` yields the same run's sensor
messages in time order, without writing a bag.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from sim.forest import TreeTruth
from sim.run import Simulation
from treeslam.config import config_from_dict
from treeslam.errors import ConfigError
from treeslam.progress import ProgressCallback

TREE_DTYPE = np.dtype([("tree_id", "i4"), ("species", "U16"), ("x", "f8"), ("y", "f8"), ("z_ground", "f8"),
                       ("dbh_m", "f8"), ("lean_deg", "f8"), ("x_bh", "f8"), ("y_bh", "f8"), ("height_m", "f8")])


@dataclass
class TruthMap:
    """A perfectly localised map of a simulated run, with the trees' truth."""

    points: np.ndarray
    """(N,3) float32, world frame, metres: the measured returns (with range noise) of every used scan."""
    trees: list[TreeTruth]
    """Ground truth per tree (``tree_id, species, x, y, z_ground, dbh_m, lean_deg`` and ``x_bh, y_bh, height_m``)."""
    stamps: np.ndarray
    """(M,) ROS stamps of the used scans (each sweep's start), seconds."""
    poses: np.ndarray
    """(M,4,4) T_world_base at ``stamps``."""
    classes: np.ndarray
    """(N,) uint8: what each point hit, index into ``sim.forest.CLASS_NAMES`` (ground, stem, branch, foliage, shrub, log)."""
    tree_index: np.ndarray
    """(N,) int32: index into ``trees`` of the stem each point hit, -1 for anything else."""
    site: dict
    """The site's parameters and counts (what ``site.yaml`` holds under ``site``)."""

    def breast_height_slices(self, half_band_m: float = 0.1, min_points: int = 1) -> dict[int, np.ndarray]:
        """Stem points of each tree within ``half_band_m`` of 1.3 m above its ground: tree index -> (n,3) float32.

        Uses the simulator's own labels (``tree_index``), so it is the ideal segmentation.
        """
        stem = np.flatnonzero(self.tree_index >= 0)
        owner = self.tree_index[stem]
        z_ground = np.array([t.z_ground for t in self.trees])
        keep = np.abs(self.points[stem, 2] - z_ground[owner] - 1.3) <= half_band_m
        stem, owner = stem[keep], owner[keep]
        order = np.argsort(owner, kind="stable")
        stem, owner = stem[order], owner[order]
        trees, starts, counts = np.unique(owner, return_index=True, return_counts=True)
        return {int(t): self.points[stem[a : a + c]] for t, a, c in zip(trees, starts, counts) if c >= min_points}

    def trees_array(self) -> np.ndarray:
        """The trees' truth as a structured array (``TREE_DTYPE``)."""
        return np.array([(t.tree_id, t.species, t.x, t.y, t.z_ground, t.dbh_m, t.lean_deg, t.x_bh, t.y_bh, t.height_m)
                         for t in self.trees], TREE_DTYPE)


def _simulation(site: str, trajectory: str, speed: float, seed: int, duration: float | None, config=None) -> Simulation:
    """A ``Simulation`` of ``config`` (defaults if None) with the given ``sim`` keys (None keeps the config's)."""
    overrides = {"site": site, "trajectory": trajectory, "speed_m_s": speed, "seed": seed, "duration_s": duration}
    base = config.model_dump(mode="json") if config is not None else {}
    data = {**base, "sim": {**base.get("sim", {}), **{k: v for k, v in overrides.items() if v is not None}}}
    return Simulation(config_from_dict(data, "simulation arguments"))


def truth_map(
    site: str,
    trajectory: str = "loop",
    speed: float = 0.5,
    seed: int = 1,
    duration: float | None = None,
    scan_stride: int = 1,
    on_progress: ProgressCallback | None = None,
) -> TruthMap:
    """Simulate ``site`` and place every ``scan_stride``-th scan with its exact per-point pose.

    ``duration`` None drives the whole trajectory once. Bad values raise ``ConfigError``.
    The scans are the very ones ``treeslam simulate`` writes for the same arguments.
    """
    if int(scan_stride) < 1:
        raise ConfigError(f"scan_stride must be >= 1, got {scan_stride}")
    sim = _simulation(site, trajectory, speed, seed, duration)
    ids = np.arange(0, sim.n_scans, int(scan_stride))
    # upper-bound buffers: untouched pages are never committed, so memory is what the points really take
    capacity = len(ids) * sim.lidar.n_rays
    points = np.empty((capacity, 3), np.float32)
    classes = np.empty(capacity, np.uint8)
    tree_index = np.empty(capacity, np.int32)
    n = 0
    for done, k in enumerate(ids, 1):
        _, hits = sim.scan(int(k))
        m = len(hits.classes)
        points[n : n + m] = hits.world_points
        classes[n : n + m] = hits.classes
        tree_index[n : n + m] = hits.tree_index
        n += m
        if on_progress is not None:
            on_progress(done, len(ids))
    stamps = sim.scan_stamps(int(scan_stride))
    return TruthMap(
        points=points[:n],
        trees=sim.forest.trees,
        stamps=stamps,
        poses=sim.base_poses(stamps),
        classes=classes[:n],
        tree_index=tree_index[:n],
        site=sim.forest.summary(),
    )


def simulate_events(
    site: str | None = None,
    trajectory: str | None = None,
    speed: float | None = None,
    seed: int | None = None,
    duration: float | None = None,
    scan_stride: int = 1,
    config=None,
) -> Iterator[tuple[str, float, Any]]:
    """Time-ordered ``("scan" | "imu" | "odom", t, msg)`` of a run, without writing a bag.

    ``config`` (a ``TreeslamConfig``, defaults if None) sets sensors and noise
    models; the other arguments, when given, override its ``sim`` section
    (defaults: mature, loop, 0.5 m/s, seed 1, one lap). See ``Simulation.events``.
    """
    return _simulation(site, trajectory, speed, seed, duration, config).events(scan_stride)
