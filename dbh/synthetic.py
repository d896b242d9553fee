"""Synthetic forest plots with known DBH: for tests and benchmarks of the DBH library.

Not the simulator (``sim`` ray-casts a moving HDL-32); this draws points
directly on known shapes, fast and with every nuisance under control: sloped
and bumpy terrain, tapered and leaning stems seen over a partial arc, radial
noise, branches and shrubs. Units: metres, degrees where named ``_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SyntheticTree:
    """Ground truth of one synthetic stem: base position, terrain height, DBH (at 1.3 m), lean."""

    tree_id: int
    x: float
    y: float
    z_ground: float
    dbh_m: float
    lean_deg: float
    lean_azimuth: float


def terrain_height(xy: np.ndarray, slope: float, bumps: float) -> np.ndarray:
    """Terrain z at ``xy (N, 2)``: a plane rising ``slope`` (m/m) along x plus sinusoidal bumps (m)."""
    return slope * xy[:, 0] + bumps * np.sin(xy[:, 0] / 3.0) * np.cos(xy[:, 1] / 4.0)


def stem_points(
    rng: np.random.Generator,
    base: np.ndarray,
    dbh: float,
    lean_deg: float,
    lean_azimuth: float,
    n_points: int,
    arc_deg: float = 360.0,
    noise_m: float = 0.005,
    z_range: tuple[float, float] = (0.0, 3.0),
    taper_m_per_m: float = 0.01,
    view_azimuth: float = 0.0,
) -> np.ndarray:
    """Points on a tapered, leaning stem: ``n_points`` uniformly over heights ``z_range`` along the axis
    (relative to ``base``) and over an arc of ``arc_deg`` centred on ``view_azimuth`` (radians)."""
    t = rng.uniform(*z_range, n_points)
    theta = view_azimuth + rng.uniform(-0.5, 0.5, n_points) * np.radians(arc_deg)
    radius = 0.5 * (dbh - taper_m_per_m * (t - 1.3)) + rng.normal(0.0, noise_m, n_points)
    lean = np.radians(lean_deg)
    axis = np.array([np.sin(lean) * np.cos(lean_azimuth), np.sin(lean) * np.sin(lean_azimuth), np.cos(lean)])
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    # angles measured from +x in the horizontal plane: rotate the frame so theta=0 points along +x
    phi0 = np.arctan2(e1[1], e1[0])
    theta = theta - phi0
    # the axis parameter t is the height above the base along z for a vertical stem; scale for the lean
    along = t / np.cos(lean)
    return base + along[:, None] * axis + radius[:, None] * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)


def make_forest(
    n_trees: int = 50,
    size_m: float = 40.0,
    seed: int = 0,
    slope: float = 0.1,
    bumps: float = 0.3,
    ground_density: float = 200.0,
    stem_points_per_tree: tuple[int, int] = (800, 3000),
    arc_deg: tuple[float, float] = (150.0, 360.0),
    max_lean_deg: float = 8.0,
    noise_m: float = 0.007,
    n_shrubs: int = 20,
    branches_per_tree: int = 1,
) -> tuple[np.ndarray, list[SyntheticTree]]:
    """A square plot ``size_m`` wide: map points (N, 3) and the trees' truth.

    Trees are at least 1.5 m apart; each stem has 0.1 to 0.6 m DBH, a lean up to
    ``max_lean_deg`` and is seen over an arc drawn from ``arc_deg``; shrubs are
    0.4 to 1.2 m tall blobs; branches leave the stem between 1.2 and 2.2 m.
    """
    rng = np.random.default_rng(seed)
    positions = []
    attempts = 0
    while len(positions) < n_trees and attempts < n_trees * 200:
        attempts += 1
        p = rng.uniform(1.0, size_m - 1.0, 2)
        if all(np.hypot(*(p - q)) >= 1.5 for q in positions):
            positions.append(p)
    positions = np.array(positions).reshape(-1, 2)
    z_ground = terrain_height(positions, slope, bumps)
    trees, clouds = [], []
    for i, (p, zg) in enumerate(zip(positions, z_ground)):
        dbh = rng.uniform(0.1, 0.6)
        lean = rng.uniform(0.0, max_lean_deg)
        azimuth = rng.uniform(-np.pi, np.pi)
        n = int(rng.integers(*stem_points_per_tree))
        arc = rng.uniform(*arc_deg)
        base = np.array([p[0], p[1], zg - 0.2])
        clouds.append(stem_points(rng, base, dbh, lean, azimuth, n, arc, noise_m, (0.0, 3.5), view_azimuth=rng.uniform(-np.pi, np.pi)))
        for _ in range(branches_per_tree):
            start_h = rng.uniform(1.2, 2.2)
            direction = rng.uniform(-np.pi, np.pi)
            length = rng.uniform(0.5, 1.5)
            s = rng.uniform(0, length, 80)
            rise = np.tan(np.radians(rng.uniform(10, 45)))
            branch = np.column_stack([
                p[0] + (dbh / 2 + s) * np.cos(direction),
                p[1] + (dbh / 2 + s) * np.sin(direction),
                zg + start_h + s * rise,
            ]) + rng.normal(0, 0.01, (80, 3))
            clouds.append(branch)
        # truth at the base of the stem (where it meets the terrain)
        trees.append(SyntheticTree(i + 1, float(p[0]), float(p[1]), float(zg), float(dbh), float(lean), float(azimuth)))
    n_ground = int(ground_density * size_m * size_m)
    gxy = rng.uniform(0, size_m, (n_ground, 2))
    clouds.append(np.column_stack([gxy, terrain_height(gxy, slope, bumps) + rng.normal(0, 0.02, n_ground)]))
    for _ in range(n_shrubs):
        c = rng.uniform(0, size_m, 2)
        height = rng.uniform(0.4, 1.2)
        m = 300
        sxy = c + rng.normal(0, rng.uniform(0.2, 0.5), (m, 2))
        sz = terrain_height(sxy, slope, bumps) + rng.uniform(0.05, height, m)
        clouds.append(np.column_stack([sxy, sz]))
    return np.concatenate(clouds), trees


def boxes_for(trees: list[SyntheticTree], half_width_m: float = 0.6, slope: float = 0.1, bumps: float = 0.3):
    """Boxes (``dbh.estimate.TreeBox``) centred on each tree's stem at breast height."""
    from dbh.estimate import TreeBox

    out = []
    for t in trees:
        lean = np.radians(t.lean_deg)
        shift = 1.5 * np.tan(lean)
        cx = t.x + shift * np.cos(t.lean_azimuth)
        cy = t.y + shift * np.sin(t.lean_azimuth)
        hw = half_width_m + t.dbh_m / 2
        out.append(TreeBox(t.tree_id, cx - hw, cy - hw, t.z_ground - 1.0, cx + hw, cy + hw, t.z_ground + 4.0))
    return out
