"""Forest sites: terrain heightfield, tapered leaning stems, branches, foliage, shrubs, fallen logs.

Everything is a triangle mesh built with vectorised numpy (one batch per kind
of object, no per-vertex Python) and loaded into an open3d ``RaycastingScene``
(Embree). Stems are finely tessellated (5 cm rings, 32 segments) from 0.5 to
2.5 m above the ground and coarse above. The ground truth DBH of each tree is
what a diameter tape measures on that very mesh: the perimeter of the convex
hull of the stem's cross-section 1.3 m above the local ground, divided by pi.

Sites are seeded: ``build_forest(preset, seed)`` always gives the same forest,
whatever trajectory is driven through it (both trails are kept clear of stems).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from sim.config import SITE_PRESETS
from sim.trajectory import path_polyline
from treeslam.errors import ConfigError

BREAST_HEIGHT_M = 1.3
"""Height of the DBH cross-section above the local ground, metres."""
STEM_SEGMENTS = 32
"""Vertices around each stem ring."""
FINE_RING_STEP_M = 0.05
"""Ring spacing of the finely tessellated stem band, metres."""
FINE_BAND_M = (0.5, 2.5)
"""Stem band (above local ground) tessellated finely, metres; coarse rings outside it."""
COARSE_RINGS_ABOVE = 6
"""Rings between the top of the fine band and the tree top."""
GROUND_CELL_M = 0.5
"""Terrain mesh grid spacing, metres."""
GROUND_MARGIN_M = 20.0
"""Terrain extends this far beyond the site's edges, metres (so low lasers see ground)."""
TRAIL_CLEARANCE_M = 1.3
"""No stem surface, shrub or log closer than this to a trail's centre line, metres."""

# geometry classes in the raycasting scene (their open3d geometry ids are the same numbers)
GROUND, STEM, BRANCH, FOLIAGE, SHRUB, LOG = range(6)
CLASS_NAMES = ("ground", "stem", "branch", "foliage", "shrub", "log")


@dataclass(frozen=True)
class Species:
    """What sets a species apart in the simulator."""

    name: str
    bark_roughness_m: float
    """Standard deviation of the radial bark relief, metres (rough red maple, smooth balsam fir)."""
    crown: str
    """Crown shape: ``cone`` (conifers) or ``ellipsoid`` (broadleaves)."""
    height_scale: float
    """Tree height relative to the shared allometry."""
    reflectivity: float
    """Bark reflectivity, 0-1 (sets lidar intensity)."""


SPECIES = {
    s.name: s
    for s in (
        Species("balsam_fir", 0.0008, "cone", 0.8, 0.45),
        Species("white_spruce", 0.0015, "cone", 0.9, 0.40),
        Species("black_spruce", 0.0020, "cone", 0.8, 0.38),
        Species("paper_birch", 0.0012, "ellipsoid", 0.9, 0.75),
        Species("quaking_aspen", 0.0012, "ellipsoid", 1.0, 0.65),
        Species("sugar_maple", 0.0035, "ellipsoid", 1.0, 0.50),
        Species("red_maple", 0.0060, "ellipsoid", 0.95, 0.48),
    )
}


@dataclass(frozen=True)
class SitePreset:
    """Parameters of one forest site (lengths in metres, densities per hectare or per square metre)."""

    name: str
    width_m: float
    length_m: float
    slope_percent: float
    """Mean incline of the terrain, percent (rise over run x 100)."""
    undulation_m: float
    """RMS height of the smooth terrain undulations (wavelengths 3-25 m), metres."""
    roughness_m: float
    """RMS of the fine ground relief (per mesh vertex), metres."""
    stems_per_ha: float
    species: dict[str, float]
    """Species mix: name -> fraction."""
    dbh_median_m: float
    dbh_log_sigma: float
    """Spread of the lognormal DBH distribution (log units); DBH is clipped to 10-60 cm."""
    small_stem_fraction: float
    """Fraction of stems with DBH 2-10 cm (not merchantable, still in the truth)."""
    min_spacing_m: float
    branch_start_m: float
    """Lowest branch, metres above ground (low values hide the trunk at breast height)."""
    branches_per_m: float
    """Branches per metre of stem between branch_start_m and the top."""
    branch_length_m: float
    crown_base_ratio: float
    """Crown base height as a fraction of the tree height."""
    foliage: bool
    foliage_keep: float
    """Fraction of crown-surface triangles kept (porosity of the foliage)."""
    shrubs_per_m2: float
    logs_per_m2: float
    """Fallen branches and logs on the ground, per square metre."""


PRESETS: dict[str, SitePreset] = {
    "young": SitePreset("young", 30.0, 35.0, 30.0, 0.12, 0.05, 2800.0, {"balsam_fir": 0.85, "paper_birch": 0.15},
                        0.14, 0.30, 0.15, 1.6, 0.3, 10.0, 1.0, 0.15, True, 0.45, 0.01, 0.01),
    "mixed": SitePreset("mixed", 50.0, 30.0, 0.0, 0.05, 0.03, 1100.0,
                        {"quaking_aspen": 0.4, "balsam_fir": 0.35, "white_spruce": 0.25},
                        0.18, 0.35, 0.2, 2.0, 2.0, 3.0, 1.5, 0.4, True, 0.5, 0.12, 0.06),
    "mature": SitePreset("mature", 30.0, 40.0, 10.0, 0.20, 0.06, 1000.0,
                         {"balsam_fir": 0.5, "white_spruce": 0.3, "black_spruce": 0.2},
                         0.28, 0.35, 0.1, 2.5, 4.0, 2.0, 2.0, 0.45, True, 0.5, 0.01, 0.005),
    "maple": SitePreset("maple", 100.0, 100.0, 0.0, 0.04, 0.02, 1100.0, {"sugar_maple": 0.7, "red_maple": 0.3},
                        0.25, 0.35, 0.1, 1.8, 5.0, 1.0, 3.0, 0.5, True, 0.5, 0.005, 0.002),
}
PRESETS["maple-leafoff"] = SitePreset(**{**asdict(PRESETS["maple"]), "name": "maple-leafoff", "foliage": False})
assert tuple(PRESETS) == SITE_PRESETS


def get_preset(name: str) -> SitePreset:
    """The preset called ``name``, or a one-line ``ConfigError``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown site preset {name!r}; choose one of {', '.join(PRESETS)}") from None


class Terrain:
    """Ground height: an incline plus smooth sinusoidal undulations, plus fine relief in the mesh only.

    ``smooth_height_and_gradient`` (analytic, C-infinity) is what the vehicle
    follows; ``height`` is the mesh itself (the triangulated grid the lidar sees).
    """

    def __init__(self, preset: SitePreset, rng: np.random.Generator):
        self.x0, self.y0 = -GROUND_MARGIN_M, -GROUND_MARGIN_M
        azimuth = rng.uniform(0, 2 * np.pi)
        self.slope = preset.slope_percent / 100.0 * np.array([np.cos(azimuth), np.sin(azimuth)])
        n_modes = 12
        wavelength = rng.uniform(3.0, 25.0, n_modes)
        direction = rng.uniform(0, 2 * np.pi, n_modes)
        self.wavevectors = (2 * np.pi / wavelength)[:, None] * np.column_stack([np.cos(direction), np.sin(direction)])
        amplitude = wavelength / np.sqrt(np.sum(wavelength**2) / 2)  # RMS of the sum = 1
        self.amplitudes = preset.undulation_m * amplitude
        self.phases = rng.uniform(0, 2 * np.pi, n_modes)
        nx = int(np.ceil((preset.width_m + 2 * GROUND_MARGIN_M) / GROUND_CELL_M)) + 1
        ny = int(np.ceil((preset.length_m + 2 * GROUND_MARGIN_M) / GROUND_CELL_M)) + 1
        gx = self.x0 + GROUND_CELL_M * np.arange(nx)
        gy = self.y0 + GROUND_CELL_M * np.arange(ny)
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        Z, _ = self.smooth_height_and_gradient(X.ravel(), Y.ravel())
        self.grid = Z.reshape(nx, ny) + rng.normal(0.0, preset.roughness_m, (nx, ny))
        """Mesh vertex heights (nx, ny), metres."""

    def smooth_height_and_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Smooth terrain height (N,) and its gradient (N,2) at points (metres)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        arg = np.outer(x, self.wavevectors[:, 0]) + np.outer(y, self.wavevectors[:, 1]) + self.phases
        z = self.slope[0] * x + self.slope[1] * y + np.sin(arg) @ self.amplitudes
        c = np.cos(arg) * self.amplitudes
        grad = np.column_stack([self.slope[0] + c @ self.wavevectors[:, 0], self.slope[1] + c @ self.wavevectors[:, 1]])
        return z, grad

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the terrain mesh (exact: the same triangles the lidar hits) at points (metres)."""
        u = (np.asarray(x, float) - self.x0) / GROUND_CELL_M
        v = (np.asarray(y, float) - self.y0) / GROUND_CELL_M
        i = np.clip(np.floor(u).astype(int), 0, self.grid.shape[0] - 2)
        j = np.clip(np.floor(v).astype(int), 0, self.grid.shape[1] - 2)
        fu, fv = u - i, v - j
        z00, z10 = self.grid[i, j], self.grid[i + 1, j]
        z01, z11 = self.grid[i, j + 1], self.grid[i + 1, j + 1]
        # each cell is split along its (0,0)-(1,1) diagonal, as in ``mesh``
        lower = fu >= fv
        return np.where(lower, z00 + fu * (z10 - z00) + fv * (z11 - z10), z00 + fv * (z01 - z00) + fu * (z11 - z01))

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (V,3) and triangles (F,3) of the terrain grid."""
        nx, ny = self.grid.shape
        gx = self.x0 + GROUND_CELL_M * np.arange(nx)
        gy = self.y0 + GROUND_CELL_M * np.arange(ny)
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        vertices = np.column_stack([X.ravel(), Y.ravel(), self.grid.ravel()])
        idx = np.arange(nx * ny).reshape(nx, ny)
        v00, v10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
        v01, v11 = idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
        triangles = np.concatenate([np.column_stack([v00, v10, v11]), np.column_stack([v00, v11, v01])])
        return vertices, triangles


def tube_mesh(centers: np.ndarray, radii: np.ndarray, axis_u: np.ndarray, axis_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A batch of K tubes with R rings of S vertices each, as one triangle mesh.

    ``centers`` (K,R,3) ring centres; ``radii`` (K,R,S) radius of every vertex
    (metres); ``axis_u``, ``axis_v`` (K,3) orthonormal vectors spanning the ring
    planes. Returns vertices (K*R*S,3) and triangles (K*(R-1)*S*2,3), ordered
    tube by tube (so a triangle's tube is ``index // ((R-1)*S*2)``).
    """
    K, R, S = radii.shape
    theta = 2 * np.pi * np.arange(S) / S
    ring = np.cos(theta)[None, :, None] * axis_u[:, None, :] + np.sin(theta)[None, :, None] * axis_v[:, None, :]
    vertices = centers[:, :, None, :] + radii[..., None] * ring[:, None, :, :]
    r, s = np.meshgrid(np.arange(R - 1), np.arange(S), indexing="ij")
    a = r * S + s
    b = r * S + (s + 1) % S
    c = (r + 1) * S + (s + 1) % S
    d = (r + 1) * S + s
    template = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    triangles = template[None, :, :] + (np.arange(K) * R * S)[:, None, None]
    return vertices.reshape(-1, 3), triangles.reshape(-1, 3)


def _perpendicular_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K,3) orthogonal to each direction (K,3) and to each other."""
    d = direction / np.linalg.norm(direction, axis=1, keepdims=True)
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(d, u)


def slice_perimeter(vertices: np.ndarray, triangles: np.ndarray, z: float) -> float:
    """Perimeter (m) of the convex hull of a mesh's cross-section with the plane at height ``z``.

    This is what a diameter tape wrapped around the stem at that height measures.
    Returns NaN when the plane misses the mesh.
    """
    tri = vertices[triangles]  # (F,3,3)
    dz = tri[:, :, 2] - z
    points = [tri[np.abs(dz) < 1e-9][:, :2]]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        cross = dz[:, i] * dz[:, j] < 0
        w = (dz[cross, i] / (dz[cross, i] - dz[cross, j]))[:, None]
        points.append(tri[cross, i, :2] + w * (tri[cross, j, :2] - tri[cross, i, :2]))
    xy = np.unique(np.concatenate(points), axis=0)
    if len(xy) < 3:
        return float("nan")
    return float(ConvexHull(xy).area)  # in 2D, "area" is the perimeter


@dataclass
class TreeTruth:
    """Ground truth of one tree (metres, degrees)."""

    tree_id: int
    species: str
    x: float
    """Stem centre at the ground (base position), metres."""
    y: float
    z_ground: float
    """Terrain-mesh height at the stem base, metres."""
    dbh_m: float
    """Tape DBH: convex-hull perimeter of the mesh cross-section at z_ground + 1.3 m, divided by pi."""
    lean_deg: float
    x_bh: float = 0.0
    """Stem centre at breast height (the base moved by the lean), metres."""
    y_bh: float = 0.0
    height_m: float = 0.0
    """Tree height above the local ground, metres."""

    CSV_COLUMNS = ("tree_id", "species", "x", "y", "z_ground", "dbh_m", "lean_deg")


@dataclass
class Forest:
    """A built site: the preset, its terrain, the trees' truth, the meshes and the raycasting scene."""

    preset: SitePreset
    seed: int
    terrain: Terrain
    trees: list[TreeTruth]
    meshes: dict[int, tuple[np.ndarray, np.ndarray]]
    """Class id -> (vertices float32 (V,3), triangles uint32 (F,3))."""
    stem_triangles_per_tree: int
    scene: object = field(repr=False, default=None)
    reflectivity: dict[int, float] = field(default_factory=dict)
    """Class id -> reflectivity 0-1 (stems use ``stem_reflectivity``)."""
    stem_reflectivity: np.ndarray = field(repr=False, default=None)
    """Bark reflectivity of each tree (N,), 0-1."""

    @property
    def n_triangles(self) -> int:
        return int(sum(len(f) for _, f in self.meshes.values()))

    def tree_of_stem_triangle(self, primitive_ids: np.ndarray) -> np.ndarray:
        """Tree index (into ``trees``) of stem-triangle ids from the raycaster."""
        return np.asarray(primitive_ids, np.int64) // self.stem_triangles_per_tree

    def summary(self) -> dict:
        """Site parameters and counts, for ``site.yaml``."""
        dbh = np.array([t.dbh_m for t in self.trees])
        return {
            "preset": asdict(self.preset),
            "seed": self.seed,
            "bounds_m": {"x": [0.0, self.preset.width_m], "y": [0.0, self.preset.length_m]},
            "n_trees": len(self.trees),
            "n_trees_dbh_ge_10cm": int(np.sum(dbh >= 0.10)),
            "dbh_m": {"min": float(dbh.min()), "median": float(np.median(dbh)), "max": float(dbh.max())} if len(dbh) else {},
            "n_triangles": {CLASS_NAMES[k]: int(len(f)) for k, (_, f) in self.meshes.items()},
            "species_counts": {s: int(sum(t.species == s for t in self.trees)) for s in sorted({t.species for t in self.trees})},
        }


def _place_stems(preset: SitePreset, trails: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Stem positions (N,2) and DBH draws (N,) by dart throwing: min spacing, clear of the trails."""
    area_ha = preset.width_m * preset.length_m / 1e4
    n_target = int(round(preset.stems_per_ha * area_ha))
    n_cand = n_target * 6
    cand = rng.uniform([0.3, 0.3], [preset.width_m - 0.3, preset.length_m - 0.3], (n_cand, 2))
    small = rng.random(n_cand) < preset.small_stem_fraction
    dbh = np.where(
        small,
        rng.uniform(0.02, 0.10, n_cand),
        np.clip(preset.dbh_median_m * np.exp(preset.dbh_log_sigma * rng.standard_normal(n_cand)), 0.10, 0.60),
    )
    trail_dist, _ = cKDTree(trails).query(cand)
    ok = trail_dist > TRAIL_CLEARANCE_M + 0.6 * dbh
    cand, dbh = cand[ok], dbh[ok]
    chosen: list[int] = []
    chosen_xy = np.zeros((0, 2))
    for i in range(len(cand)):  # one iteration per candidate tree, not per point
        if len(chosen) >= n_target:
            break
        if len(chosen_xy) and np.min(np.sum((chosen_xy - cand[i]) ** 2, axis=1)) < preset.min_spacing_m**2:
            continue
        chosen.append(i)
        chosen_xy = np.vstack([chosen_xy, cand[i]])
    return cand[chosen], dbh[chosen]


@dataclass
class _StemLayout:
    """Per-tree arrays the branch and crown builders need."""

    xy: np.ndarray
    z_ground: np.ndarray
    lean_vec: np.ndarray
    """Horizontal offset of the stem axis per metre of height (N,2)."""
    height: np.ndarray
    species: list[Species]
    radius_bh: np.ndarray
    """Nominal stem radius at breast height (N,), metres."""


def _porous_tubes(centers: np.ndarray, radii: np.ndarray, keep: float, rng: np.random.Generator):
    """Vertical tubes (crowns, shrubs) with a random ``1 - keep`` share of their triangles removed (porosity)."""
    ones = np.ones((len(centers), 1))
    v, f = tube_mesh(centers, radii, ones * [1.0, 0.0, 0.0], ones * [0.0, 1.0, 0.0])
    return v, f[rng.random(len(f)) < keep]


def _branch_mesh(preset: SitePreset, stems: _StemLayout, rng: np.random.Generator):
    """Thin cones leaving the stems from ``branch_start_m`` to the top: drooping on conifers, rising on broadleaves."""
    stem_above = np.clip(stems.height - preset.branch_start_m, 0.0, None)
    owner = np.repeat(np.arange(len(stems.xy)), rng.poisson(preset.branches_per_m * stem_above))
    if not len(owner):
        return None
    hb = preset.branch_start_m + rng.random(len(owner)) * stem_above[owner]
    rel = hb / stems.height[owner]
    az = rng.uniform(0, 2 * np.pi, len(owner))
    conifer = np.array([stems.species[k].crown == "cone" for k in owner])
    elev = np.radians(np.where(conifer, rng.uniform(-15, 10, len(owner)), rng.uniform(15, 50, len(owner))))
    length = preset.branch_length_m * rng.uniform(0.4, 1.0, len(owner)) * np.where(conifer, 1.2 - rel, 0.5 + 0.5 * rel)
    direction = np.column_stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    base = np.column_stack([stems.xy[owner] + hb[:, None] * stems.lean_vec[owner], stems.z_ground[owner] + hb])
    r0 = np.clip(0.12 * stems.radius_bh[owner] * (1.2 - rel), 0.006, 0.05)
    centers = np.stack([base, base + length[:, None] * direction], axis=1)
    radii = np.stack([r0, 0.3 * r0], axis=1)[:, :, None] * np.ones((1, 1, 6))
    u, v = _perpendicular_basis(direction)
    return tube_mesh(centers, radii, u, v)


def _crown_mesh(preset: SitePreset, stems: _StemLayout, rng: np.random.Generator):
    """Porous crown shells: cones on conifers, ellipsoids on broadleaves, following the stem's lean."""
    n, lat = len(stems.xy), 10
    h = np.linspace(0.0, 1.0, lat)
    crown_base = np.maximum(preset.crown_base_ratio * stems.height, preset.branch_start_m + 0.5)
    crown_len = stems.height - crown_base + 0.3
    conifer = np.array([s.crown == "cone" for s in stems.species])
    crown_r = np.where(conifer, 0.12, 0.22) * stems.height * rng.uniform(0.7, 1.2, n)
    profile = np.where(conifer[:, None], (1 - h)[None, :] * 0.95 + 0.05 * np.sin(np.pi * h)[None, :],
                       np.sqrt(np.clip(1 - (2 * h - 1) ** 2, 0, 1))[None, :] + 0.02)
    z = crown_base[:, None] + crown_len[:, None] * h[None, :]
    centers = np.zeros((n, lat, 3))
    centers[:, :, :2] = stems.xy[:, None, :] + z[:, :, None] * stems.lean_vec[:, None, :]
    centers[:, :, 2] = stems.z_ground[:, None] + z
    radii = (crown_r[:, None] * profile)[:, :, None] * rng.uniform(0.8, 1.2, (n, lat, 16))
    return _porous_tubes(centers, radii, preset.foliage_keep, rng)


def _scatter(preset: SitePreset, per_m2: float, rng: np.random.Generator) -> np.ndarray:
    """A Poisson number (density ``per_m2``) of points placed uniformly over the site, (n,2) metres."""
    n = rng.poisson(per_m2 * preset.width_m * preset.length_m)
    return rng.uniform([0, 0], [preset.width_m, preset.length_m], (n, 2))


def _shrub_mesh(preset: SitePreset, terrain: Terrain, trails: np.ndarray, rng: np.random.Generator):
    """Porous half-ellipsoid shrubs, 0.3-0.9 m in radius, off the trails."""
    xy = _scatter(preset, preset.shrubs_per_m2, rng)
    if not len(xy):
        return None
    radius = rng.uniform(0.3, 0.9, len(xy))
    keep = cKDTree(trails).query(xy)[0] > TRAIL_CLEARANCE_M + radius
    xy, radius = xy[keep], radius[keep]
    lat = 7
    h = np.linspace(0.0, 1.0, lat)
    height = radius * rng.uniform(1.0, 2.0, len(radius))
    centers = np.zeros((len(xy), lat, 3))
    centers[:, :, :2] = xy[:, None, :]
    centers[:, :, 2] = terrain.height(xy[:, 0], xy[:, 1])[:, None] - 0.1 + height[:, None] * h[None, :]
    radii = (radius[:, None] * np.sqrt(np.clip(1 - h**2, 0, 1)) + 0.01)[:, :, None] * rng.uniform(0.7, 1.2, (len(xy), lat, 10))
    return _porous_tubes(centers, radii, 0.55, rng)


def _log_mesh(preset: SitePreset, terrain: Terrain, trails: np.ndarray, rng: np.random.Generator):
    """Fallen branches and logs (1-5 m long, 3-18 cm in radius) lying on the ground, well off the trails."""
    mid = _scatter(preset, preset.logs_per_m2, rng)
    n_log = len(mid)
    if not n_log:
        return None
    length = rng.uniform(1.0, 5.0, n_log)
    radius = rng.uniform(0.03, 0.18, n_log)
    az = rng.uniform(0, np.pi, n_log)
    direction = np.column_stack([np.cos(az), np.sin(az)])
    ends = np.stack([mid - 0.5 * length[:, None] * direction, mid + 0.5 * length[:, None] * direction], axis=1)  # (L,2,2)
    dist = cKDTree(trails).query(np.concatenate([ends, mid[:, None]], axis=1).reshape(-1, 2))[0].reshape(n_log, 3)
    keep = dist.min(axis=1) > TRAIL_CLEARANCE_M + radius + 0.5 * length  # conservative: the whole log off the trail
    ends, radius = ends[keep], radius[keep]
    if not len(ends):
        return None
    z = terrain.height(ends[..., 0].ravel(), ends[..., 1].ravel()).reshape(-1, 2) + radius[:, None] * 0.7
    centers = np.concatenate([ends, z[..., None]], axis=2)
    u, v = _perpendicular_basis(centers[:, 1] - centers[:, 0])
    return tube_mesh(centers, radius[:, None, None] * np.ones((1, 2, 8)), u, v)


def build_forest(preset_name: str, seed: int = 1, build_scene: bool = True) -> Forest:
    """Build the seeded site ``preset_name``: meshes, truth and (optionally) the raycasting scene."""
    preset = get_preset(preset_name)
    site_key = ("young", "mixed", "mature", "maple").index(preset_name.removesuffix("-leafoff"))
    rng = np.random.default_rng([seed, 0xF0 + site_key])  # maple and maple-leafoff: the same trees
    terrain = Terrain(preset, rng)
    trails = np.concatenate([path_polyline(k, preset.width_m, preset.length_m, 0.1) for k in ("loop", "exhaustive")])
    xy, dbh_draw = _place_stems(preset, trails, rng)
    n = len(xy)
    names = list(preset.species)
    species_idx = rng.choice(len(names), n, p=np.array(list(preset.species.values())) / sum(preset.species.values()))
    species = [SPECIES[names[k]] for k in species_idx]
    z_ground = terrain.height(xy[:, 0], xy[:, 1])
    lean = np.radians(np.abs(rng.normal(0.0, 2.0, n)).clip(0, 6))
    lean_azimuth = rng.uniform(0, 2 * np.pi, n)
    lean_vec = np.tan(lean)[:, None] * np.column_stack([np.cos(lean_azimuth), np.sin(lean_azimuth)])
    height_scale = np.array([s.height_scale for s in species])
    tree_height = 1.3 + height_scale * (4.0 + 28.0 * (1 - np.exp(-4.0 * dbh_draw))) * rng.uniform(0.9, 1.1, n)

    # --- stems: horizontal rings, one exactly at breast height -----------------------------------
    fine = FINE_BAND_M[0] + FINE_RING_STEP_M * np.arange(int(round((FINE_BAND_M[1] - FINE_BAND_M[0]) / FINE_RING_STEP_M)) + 1)
    low = np.array([-0.3, 0.0, 0.25])
    frac = np.arange(1, COARSE_RINGS_ABOVE + 1) / COARSE_RINGS_ABOVE
    coarse = FINE_BAND_M[1] + frac[None, :] * (tree_height[:, None] - FINE_BAND_M[1])  # (n, C)
    ring_z = np.concatenate([np.broadcast_to(np.concatenate([low, fine]), (n, len(low) + len(fine))), coarse], axis=1)
    zc = np.clip(ring_z, 0.0, None)
    taper = np.clip((tree_height[:, None] - zc) / (tree_height[:, None] - BREAST_HEIGHT_M), 0.0, None) ** 0.8
    flare = (1 + 0.25 * np.exp(-zc / 0.3)) / (1 + 0.25 * np.exp(-BREAST_HEIGHT_M / 0.3))
    radius = np.maximum(0.5 * dbh_draw[:, None] * taper * flare, 0.004)  # (n, R)
    S = STEM_SEGMENTS
    theta = 2 * np.pi * np.arange(S) / S
    ovality = rng.uniform(0.0, 0.04, (n, 1, 1)) * np.cos(2 * (theta[None, None, :] - rng.uniform(0, np.pi, (n, 1, 1))))
    lobes = rng.uniform(0.0, 0.02, (n, 1, 1)) * np.cos(3 * (theta[None, None, :] - rng.uniform(0, np.pi, (n, 1, 1))))
    rough = np.array([s.bark_roughness_m for s in species])[:, None, None]
    R = ring_z.shape[1]
    bark = rough * (0.8 * rng.standard_normal((n, 1, S)) + 0.6 * rng.standard_normal((n, R, S)))  # ridges + pits
    radii = np.maximum(radius[:, :, None] * (1 + ovality + lobes) + bark, 0.002)
    centers = np.zeros((n, R, 3))
    centers[:, :, :2] = xy[:, None, :] + ring_z[:, :, None] * lean_vec[:, None, :]
    centers[:, :, 2] = z_ground[:, None] + ring_z
    ones = np.ones((n, 1))
    stem_v, stem_f = tube_mesh(centers, radii, ones * [1.0, 0.0, 0.0], ones * [0.0, 1.0, 0.0])
    stem_tris = (R - 1) * S * 2

    trees = []
    bh_ring = len(low) + int(round((BREAST_HEIGHT_M - FINE_BAND_M[0]) / FINE_RING_STEP_M))
    for k in range(n):  # per tree: slice its own triangles at breast height
        faces = stem_f[k * stem_tris : (k + 1) * stem_tris]
        dbh = slice_perimeter(stem_v, faces, z_ground[k] + BREAST_HEIGHT_M) / np.pi
        c = centers[k, bh_ring]
        trees.append(TreeTruth(k + 1, species[k].name, float(xy[k, 0]), float(xy[k, 1]), float(z_ground[k]), float(dbh),
                               float(np.degrees(lean[k])), float(c[0]), float(c[1]), float(tree_height[k])))

    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {GROUND: terrain.mesh(), STEM: (stem_v, stem_f)}

    stems = _StemLayout(xy, z_ground, lean_vec, tree_height, species, radius[:, bh_ring])
    branches = _branch_mesh(preset, stems, rng)
    if branches is not None:
        meshes[BRANCH] = branches
    crowns = _crown_mesh(preset, stems, rng)  # drawn for leaf-off sites too, so the rest matches the leaf-on site
    if preset.foliage:
        meshes[FOLIAGE] = crowns
    for cls, mesh in ((SHRUB, _shrub_mesh(preset, terrain, trails, rng)), (LOG, _log_mesh(preset, terrain, trails, rng))):
        if mesh is not None:
            meshes[cls] = mesh

    meshes = {k: (np.ascontiguousarray(v, np.float32), np.ascontiguousarray(f, np.uint32)) for k, (v, f) in meshes.items()}
    reflectivity = {GROUND: 0.25, BRANCH: 0.42, FOLIAGE: 0.30, SHRUB: 0.32, LOG: 0.38}
    forest = Forest(preset, seed, terrain, trees, meshes, stem_tris, None, reflectivity,
                    np.array([s.reflectivity for s in species], np.float32))
    if build_scene:
        forest.scene = make_scene(meshes)
    return forest


def make_scene(meshes: dict[int, tuple[np.ndarray, np.ndarray]]):
    """An open3d (Embree) raycasting scene whose geometry ids are the class ids of ``meshes``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    empty_v = np.zeros((3, 3), np.float32) + np.float32(-1e6)  # a far-away degenerate placeholder keeps ids aligned
    for cls in range(len(CLASS_NAMES)):
        v, f = meshes.get(cls, (empty_v, np.array([[0, 1, 2]], np.uint32)))
        gid = scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
        if gid != cls:
            raise RuntimeError(f"raycasting scene returned geometry id {gid} for class {cls}")
    return scene
