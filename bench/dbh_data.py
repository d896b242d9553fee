"""Cached simulated maps for the DBH benchmarks: perfectly localised scans of the four sim sites.

Every ``stride``-th scan of a site's loop is placed with its exact
ground-truth pose (``sim.api.truth_map``'s contract). To keep memory and disk
small on the shared machine, each scan keeps only the points between 0.5 m
below and 2.2 m above the simulator's terrain, and one ground point in five
below 0.5 m: the DTM is still built from measured ground returns, and every
slice (1.3 m +/- 0.3 m) is complete. The result is cached as
``runs/cache/dbh_<site>_s<stride>.npz`` (outside git) so reruns are quick.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CACHE = Path(__file__).resolve().parent.parent / "runs" / "cache"
SITES = ("young", "mixed", "mature", "maple")


@dataclass
class SiteMap:
    """A cached site: map points (N, 3), the trees' truth (structured array), the trajectory (M, 3)."""

    site: str
    points: np.ndarray
    trees: np.ndarray
    trajectory: np.ndarray
    seconds: float


def load_site(site: str, stride: int = 5, seed: int = 1, speed: float = 0.5, rebuild: bool = False) -> SiteMap:
    """The cached map of ``site`` (built on first use, which takes 10-60 s per site)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"dbh_{site}_s{stride}_seed{seed}.npz"
    if path.is_file() and not rebuild:
        data = np.load(path)
        return SiteMap(site, data["points"].astype(float), data["trees"], data["trajectory"], float(data["seconds"]))
    from sim.api import TREE_DTYPE, _simulation

    started = time.perf_counter()
    sim = _simulation(site, "loop", speed, seed, None)
    rng = np.random.default_rng(seed)
    kept = []
    for k in range(0, sim.n_scans, stride):
        _, hits = sim.scan(int(k))
        p = hits.world_points
        hag = p[:, 2] - sim.forest.terrain.height(p[:, 0], p[:, 1])
        keep = (hag >= -0.5) & (hag <= 2.2) & ((hag >= 0.5) | (rng.random(len(p)) < 0.2))
        kept.append(p[keep].astype(np.float32))
    points = np.concatenate(kept)
    stamps = sim.scan_stamps(stride)
    trajectory = sim.base_poses(stamps)[:, :3, 3]
    trees = np.array([(t.tree_id, t.species, t.x, t.y, t.z_ground, t.dbh_m, t.lean_deg, t.x_bh, t.y_bh, t.height_m)
                      for t in sim.forest.trees], TREE_DTYPE)
    seconds = time.perf_counter() - started
    np.savez(path, points=points, trees=trees, trajectory=trajectory, seconds=seconds)
    return SiteMap(site, points.astype(float), trees, trajectory, seconds)
