"""Pose refinement on the map's stems: the scans' poses and the stems' cylinders adjusted together.

The graph's poses are good to a few millimetres, but a young stem's DBH fit is sensitive to exactly that: when the
scans that see one stem are misaligned by 2-5 mm, the stem blurs and its circle errs (``docs/slam-graph.md``).
The trunk landmarks cannot fix it: each keyframe's sighting is one circle fitted to one arc, good to 1-2 cm.
Here the map's own points at breast height speak instead: every point of a stem measures, along its ray, where its
scan places that stem's surface, hundreds per stem and scan pass. The unknowns are a smooth planar
correction of the trajectory (x, y, yaw, metres and radians, linear between knots ``knot_s`` apart, as the graph's
error is smooth over a second or more) and every stem's centre and radius. A least-squares fit (Levenberg-Marquardt
on the sparse normal equations, analytic Jacobian) finds them; tight priors keep the correction small and smooth,
so that it fixes relative misalignment and leaves the trajectory's shape to the graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

#: Half-height of the band around breast height whose points are used, metres.
BAND_HALF_M = 0.4
#: A point is used when its range is within this of the range at which its ray meets its stem's circle, metres.
#: 2.5 cm (``gate_m``) lowered the alignment's own error on the simulated runs, but it hurt a 12 s drive (unless a
#: first round kept 4 cm) and raw points with 2 cm of range noise (``docs/slam-graph.md``, "The stem alignment's point
#: gate"), so 4 cm stays.
GATE_M = 0.04
#: Only points whose ray meets the stem's surface within this angle of its normal, degrees: near grazing incidence
#: the range at which a ray meets a circle moves fast with the circle, and the detector's edges are the least sure.
MAX_INCIDENCE_DEG = 35.0
#: Only points at least this far from their lidar (horizontally), metres. Nearer, the map's points read a stem's
#: surface nearer than it is (young loop, true poses, hit-weighted: -1.7 mm within 3 m, -0.2 at 3-6 m, +0.5-0.7 mm
#: beyond 6 m), and a fit that trusts them pushes the near views outward: every stem came out fatter (DBH bias
#: +0.15-0.30 cm; the young and mature exhaustive runs 0.33 -> 0.44 and 0.35 -> 0.45 cm).
MIN_RANGE_M = 4.0
#: The unit of a point's residual, metres: about the lidar's range noise (the priors' sigmas are set against it).
POINT_SIGMA_M = 0.01
#: At most this many points per stem (a seeded random subset), to bound the problem.
MAX_POINTS_PER_STEM = 1500
#: Least-squares rounds; each re-selects the points with the last round's stems.
ROUNDS = 2


@dataclass(frozen=True)
class StemModel:
    """Stems as vertical-ish cylinders: ``center_xy (S,2)`` at ``breast_z (S,)``, ``lean (S,2)`` (axis x, y over
    axis z: the centre moves by lean per metre of height), ``radius (S,)``; metres."""

    center_xy: np.ndarray
    breast_z: np.ndarray
    lean: np.ndarray
    radius: np.ndarray

    def __len__(self) -> int:
        return len(self.radius)


@dataclass(frozen=True)
class AlignmentResult:
    """Refined poses (by stamp), the refined stems, and the figures of the fit (``stats``)."""

    poses_by_stamp: dict
    stems: StemModel
    stats: dict


def stems_from_estimates(estimates, breast_height_m: float) -> StemModel:
    """The ``ok`` trees of ``dbh.estimate.estimate_trees`` as a ``StemModel``."""
    ok = [e for e in estimates if e.status == "ok" and np.isfinite(e.dbh_m)]
    if not ok:
        return StemModel(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
    axes = np.array([e.axis if np.all(np.isfinite(e.axis)) else (0.0, 0.0, 1.0) for e in ok], float)
    axes *= np.sign(axes[:, 2:3] + 1e-12)  # pointing up
    lean = axes[:, :2] / np.maximum(axes[:, 2:3], 0.5)
    return StemModel(np.array([[e.x, e.y] for e in ok], float), np.array([e.z_ground + breast_height_m for e in ok], float),
                     lean, np.array([0.5 * e.dbh_m for e in ok], float))


class _Problem:
    """The gathered stem points and the residual / Jacobian of the joint fit (knot corrections, then stems)."""

    def __init__(self, xy, z, base_xy, sensor_xy, knot, alpha, stem, weight, n_knots, stems: StemModel, knot_sigmas,
                 step_sigmas, radius_sigma_m: float):
        self.z, self.base_xy, self.sensor_xy, self.knot, self.alpha, self.stem = z, base_xy, sensor_xy, knot, alpha, stem
        ray = xy - sensor_xy
        self.range = np.maximum(np.linalg.norm(ray, axis=1), 1e-9)  # horizontal, m
        self.ray = ray / self.range[:, None]
        self.scale = np.sqrt(weight / np.mean(weight)) / POINT_SIGMA_M  # per point: sqrt(relative weight) / sigma
        self.n_knots, self.stems = n_knots, stems
        self.knot_sigmas = np.asarray(knot_sigmas, float)  # (3,) x, y (m), yaw (rad)
        self.step_sigmas = np.asarray(step_sigmas, float)
        self.radius_sigma_m = float(radius_sigma_m)
        self.n_params = 3 * n_knots + 3 * len(stems)

    def unpack(self, params):
        knots = params[: 3 * self.n_knots].reshape(-1, 3)
        stems = params[3 * self.n_knots:].reshape(-1, 3)
        return knots, stems

    def initial(self) -> np.ndarray:
        return np.concatenate([np.zeros(3 * self.n_knots),
                               np.column_stack([self.stems.center_xy, self.stems.radius]).ravel()])

    def _point_terms(self, params):
        """Each point's residual (scaled) and the pieces of its derivatives.

        The residual is along the point's ray: its measured horizontal range from its lidar minus the range at which
        that ray meets the stem's circle (the circle moved into the scan's uncorrected placement by the inverse of
        the scan's correction), so the lidar's range noise, which lies along the ray, enters it unbent; a radial
        residual would read the noise's component along the surface as an outward offset (sigma^2 sin^2 / 2r)."""
        knots, stems = self.unpack(params)
        a = self.alpha[:, None]
        correction = (1.0 - a) * knots[self.knot] + a * knots[self.knot + 1]  # (N,3)
        cos, sin = np.cos(correction[:, 2]), np.sin(correction[:, 2])
        centre = stems[self.stem, :2] + self.stems.lean[self.stem] * (self.z - self.stems.breast_z[self.stem])[:, None]
        v = centre - self.base_xy - correction[:, :2]
        back = np.column_stack([cos * v[:, 0] + sin * v[:, 1], -sin * v[:, 0] + cos * v[:, 1]])  # R(-yaw) v
        g = back + self.base_xy - self.sensor_xy
        u, u_perp = self.ray, np.column_stack([-self.ray[:, 1], self.ray[:, 0]])
        along, across = np.sum(u * g, axis=1), np.sum(u_perp * g, axis=1)
        radius = stems[self.stem, 2]
        root = np.sqrt(np.maximum(radius**2 - across**2, (0.2 * radius) ** 2))
        residual = (self.range - (along - root)) * self.scale
        q = u + (across / root)[:, None] * u_perp  # d predicted range / d g
        return residual, q, back, radius / root, cos, sin

    def residuals(self, params) -> np.ndarray:
        knots, stems = self.unpack(params)
        residual = self._point_terms(params)[0]
        prior = (knots / self.knot_sigmas).ravel()
        step = (np.diff(knots, axis=0) / self.step_sigmas).ravel()
        radius = (stems[:, 2] - self.stems.radius) / self.radius_sigma_m
        return np.concatenate([residual, prior, step, radius])

    def jacobian(self, params):
        _, q, back, d_radius, cos, sin = self._point_terms(params)
        n = len(q)
        rows = np.arange(n)
        rotated_q = np.column_stack([cos * q[:, 0] - sin * q[:, 1], sin * q[:, 0] + cos * q[:, 1]])  # R(yaw) q
        d_yaw = -(q[:, 0] * -back[:, 1] + q[:, 1] * back[:, 0])  # q . (-J R(-yaw) v)
        # the residual is range - predicted: every derivative of the predicted range, negated
        local = np.column_stack([rotated_q, -d_yaw]) * self.scale[:, None]  # d residual / d (x, y, yaw) of the correction
        a = self.alpha[:, None]
        blocks = [(np.repeat(rows, 3), (3 * self.knot[:, None] + np.arange(3)).ravel(), ((1.0 - a) * local).ravel()),
                  (np.repeat(rows, 3), (3 * (self.knot + 1)[:, None] + np.arange(3)).ravel(), (a * local).ravel())]
        stem_cols = 3 * self.n_knots + 3 * self.stem[:, None] + np.arange(3)
        blocks.append((np.repeat(rows, 3), stem_cols.ravel(), (np.column_stack([-rotated_q, d_radius]) * self.scale[:, None]).ravel()))
        k3 = 3 * self.n_knots
        prior_rows = n + np.arange(k3)
        blocks.append((prior_rows, np.arange(k3), np.tile(1.0 / self.knot_sigmas, self.n_knots)))
        steps = 3 * (self.n_knots - 1)
        step_rows = n + k3 + np.arange(steps)
        inverse = np.tile(1.0 / self.step_sigmas, self.n_knots - 1)
        blocks.append((step_rows, np.arange(steps) + 3, inverse))
        blocks.append((step_rows, np.arange(steps), -inverse))
        n_stems = len(self.stems)
        blocks.append((n + k3 + steps + np.arange(n_stems), k3 + 3 * np.arange(n_stems) + 2, np.full(n_stems, 1.0 / self.radius_sigma_m)))
        r, c, v = (np.concatenate(parts) for parts in zip(*blocks))
        return sparse.csr_matrix((v, (r, c)), shape=(n + k3 + steps + n_stems, self.n_params))


def ray_range_error(points_xy, sensor_xy, centre_xy, radius):
    """Per point (N,): its horizontal range from its sensor minus the range at which its ray meets the circle
    (``centre_xy``, ``radius``), m; the ray's closest approach to the centre (signed, m); and the radius. A ray
    that misses the circle is measured against its closest approach (the root clipped at a fifth of the radius)."""
    ray = points_xy - sensor_xy
    distance = np.maximum(np.linalg.norm(ray, axis=1), 1e-9)
    u = ray / distance[:, None]
    g = centre_xy - sensor_xy
    along = np.sum(u * g, axis=1)
    across = u[:, 0] * g[:, 1] - u[:, 1] * g[:, 0]
    root = np.sqrt(np.maximum(radius**2 - across**2, (0.2 * radius) ** 2))
    return distance - (along - root), across, radius


#: Cell of the grid that finds each point's stem, metres.
GRID_CELL_M = 0.05
#: A point is a candidate of a stem within its radius plus this (m) of its breast-height centre: the gate, the lean
#: over the band and the stems' refinement fit inside it.
NEIGHBOURHOOD_M = 0.15


def _stem_grid(stems: StemModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2-D grid of ``GRID_CELL_M`` cells over the stems: each cell holds the index of the nearest stem whose
    neighbourhood (radius + ``NEIGHBOURHOOD_M``) covers it, else -1. Returns (grid (W,H) int32, origin xy, reach)."""
    reach = stems.radius + NEIGHBOURHOOD_M
    origin = stems.center_xy.min(axis=0) - reach.max() - GRID_CELL_M
    size = np.ceil((stems.center_xy.max(axis=0) + reach.max() + GRID_CELL_M - origin) / GRID_CELL_M).astype(int) + 1
    half = int(np.ceil(reach.max() / GRID_CELL_M)) + 1
    offsets = np.stack(np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1), indexing="ij"), -1).reshape(-1, 2)
    home = np.floor((stems.center_xy - origin) / GRID_CELL_M).astype(int)
    cells = home[:, None, :] + offsets[None, :, :]  # (S, O, 2)
    distance = np.linalg.norm((cells + 0.5) * GRID_CELL_M + origin - stems.center_xy[:, None, :], axis=2)
    inside = distance <= reach[:, None] + GRID_CELL_M
    stem = np.broadcast_to(np.arange(len(stems))[:, None], inside.shape)[inside]
    cells, distance = cells[inside], distance[inside]
    order = np.argsort(-distance)  # the nearest stem is written last and wins a shared cell
    grid = np.full(tuple(size), -1, np.int32)
    grid[cells[order, 0], cells[order, 1]] = stem[order]
    return grid, origin, reach


@dataclass(frozen=True)
class StemPoints:
    """Map points near the stems at breast height: world ``xy (N,2)``, ``z (N,)``, their scan's base and lidar xy
    ``origins (N,4)``, ``stamp (N,)`` (s), ``stem (N,)`` (index) and ``weight (N,)`` (hit count), metres."""

    xy: np.ndarray
    z: np.ndarray
    origins: np.ndarray
    stamp: np.ndarray
    stem: np.ndarray
    weight: np.ndarray

    def take(self, index: np.ndarray) -> "StemPoints":
        return StemPoints(self.xy[index], self.z[index], self.origins[index], self.stamp[index], self.stem[index], self.weight[index])


def gather_stem_points(clouds, poses_by_stamp: dict, stems: StemModel, hits=None, lidar_in_base=(0.0, 0.0, 0.0)) -> StemPoints:
    """The map points within their stem's neighbourhood (radius + ``NEIGHBOURHOOD_M``) and breast-height band.

    ``clouds`` are the pipeline's ``[(stamp, points_base (M,3))]``, placed by ``poses_by_stamp``; ``hits``
    (optional) each cloud's points' hit counts (``Pipeline.map_hits``' parts): a map keeps one point per voxel, so
    a shell of range noise holds more voxels outside a thin stem than inside it; the hit counts give the points
    back their density (without them the young loop's points sat 14 mm outside the true stems, median). One grid
    lookup per point (``_stem_grid``), no search tree: the 15 M points of the young loop's map take about a second."""
    grid, origin, _ = _stem_grid(stems)
    lidar = np.asarray(lidar_in_base, float)
    parts = []
    for i, (stamp, cloud) in enumerate(clouds):
        T = poses_by_stamp.get(float(stamp))
        if T is None or cloud is None or not len(cloud):
            continue
        cloud = np.asarray(cloud, np.float32)
        cell = np.floor((cloud @ T[:2, :3].T.astype(np.float32) + (T[:2, 3] - origin).astype(np.float32)) / GRID_CELL_M).astype(np.int64)
        inside = np.flatnonzero((cell[:, 0] >= 0) & (cell[:, 1] >= 0) & (cell[:, 0] < grid.shape[0]) & (cell[:, 1] < grid.shape[1]))
        stem = grid[cell[inside, 0], cell[inside, 1]]
        inside, stem = inside[stem >= 0], stem[stem >= 0]
        if not len(inside):
            continue
        world = cloud[inside].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        band = np.abs(world[:, 2] - stems.breast_z[stem]) < BAND_HALF_M
        if not band.any():
            continue
        n = int(band.sum())
        origins = np.broadcast_to(np.concatenate([T[:2, 3], T[:2, :3] @ lidar + T[:2, 3]]), (n, 4))
        weight = np.ones(n) if hits is None else np.asarray(hits[i], float)[inside[band]]
        parts.append((world[band, :2], world[band, 2], origins, np.full(n, float(stamp)), stem[band], weight))
    if not parts:
        return StemPoints(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 4)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
    return StemPoints(*(np.concatenate(column) for column in zip(*parts)))


def select_stem_points(points: StemPoints, stems: StemModel, gate_m: float = GATE_M,
                       max_points_per_stem: int = MAX_POINTS_PER_STEM, seed: int = 0, min_range_m: float = MIN_RANGE_M,
                       max_incidence_deg: float = MAX_INCIDENCE_DEG) -> StemPoints:
    """The points of ``gather_stem_points`` that the fit uses, chosen by each ray's own geometry, not by where its
    noisy return fell: the ray passes the (leaning) axis within r sin(``max_incidence_deg``), and its range is within
    ``gate_m`` of the range at which it meets the circle (a window symmetric about the true range, so the
    range noise is cut evenly on both sides), from at least ``min_range_m`` away; at most ``max_points_per_stem``
    per stem (a seeded random subset)."""
    stem = points.stem
    centre = stems.center_xy[stem] + stems.lean[stem] * (points.z - stems.breast_z[stem])[:, None]
    range_error, across, radius = ray_range_error(points.xy, points.origins[:, 2:], centre, stems.radius[stem])
    near = np.linalg.norm(points.xy - points.origins[:, 2:], axis=1) >= min_range_m
    keep = np.flatnonzero((np.abs(across) < radius * np.sin(np.radians(max_incidence_deg))) & (np.abs(range_error) < gate_m) & near)
    rank = np.random.default_rng(seed).random(len(keep))
    order = keep[np.lexsort((rank, stem[keep]))]
    starts = np.searchsorted(stem[order], np.arange(len(stems)))
    position = np.arange(len(order)) - starts[stem[order]]
    return points.take(np.sort(order[position < max_points_per_stem]))


def levenberg_marquardt(residuals, jacobian, x0: np.ndarray, max_evaluations: int = 30, tolerance: float = 1e-6):
    """Minimise ``sum(residuals(x)**2)`` from ``x0``: Gauss-Newton steps on the sparse normal equations (a direct
    sparse solve: the unknowns are a few thousand, the residuals up to a million, where an iterative least-squares
    solver spends its time in matrix products), damped Levenberg-Marquardt style when a step does not lower the
    cost. Returns (x, the number of residual evaluations)."""
    x = np.asarray(x0, float).copy()
    r = residuals(x)
    cost = float(r @ r)
    damping = 1e-6
    evaluations = 1
    while evaluations < max_evaluations:
        J = jacobian(x)
        H = (J.T @ J).tocsc()
        g = J.T @ r
        diagonal = H.diagonal()
        while evaluations < max_evaluations:
            step = spsolve(H + sparse.diags(damping * np.maximum(diagonal, 1e-12)), -g)
            trial = x + step
            r_trial = residuals(trial)
            evaluations += 1
            trial_cost = float(r_trial @ r_trial)
            if trial_cost < cost:
                break
            damping *= 10.0
        else:
            break
        improvement = (cost - trial_cost) / max(cost, 1e-300)
        x, r, cost = trial, r_trial, trial_cost
        damping = max(damping / 10.0, 1e-9)
        if improvement < tolerance:
            break
    return x, evaluations


def align_on_stems(clouds, poses_by_stamp: dict, stems: StemModel, hits=None, lidar_in_base=(0.0, 0.0, 0.0), knot_s: float = 1.0,
                   knot_sigmas=(0.02, 0.02, 0.002), step_sigmas=(0.002, 0.002, 0.0005), radius_sigma_m: float = 0.003,
                   min_points: int = 50, max_points_per_stem: int = MAX_POINTS_PER_STEM,
                   rounds: int = ROUNDS, max_evaluations: int = 30, min_range_m: float = MIN_RANGE_M,
                   max_incidence_deg: float = MAX_INCIDENCE_DEG, gate_m: float = GATE_M) -> AlignmentResult:
    """Refine ``poses_by_stamp`` (stamp s -> world-from-base 4x4) so that the map's stem points fit one cylinder
    per stem. ``clouds`` and ``hits`` as ``gather_stem_points`` takes them, ``stems`` the first map DBH's
    (``stems_from_estimates``), ``lidar_in_base`` the lidar's position in the base frame (m). ``knot_sigmas``
    bound each knot's correction (x, y in m, yaw in rad), ``step_sigmas`` the change between neighbouring knots,
    ``radius_sigma_m`` a stem's radius around its first estimate. Stems with fewer than ``min_points`` points are
    left out. ``max_incidence_deg`` and ``gate_m`` choose the points as ``select_stem_points`` says. Returns the poses unchanged (and ``stats['applied'] = False``) when there is too little to fit."""
    stamps_all = np.array(sorted(float(s) for s in poses_by_stamp))
    stats = {"applied": False, "stems": 0, "points": 0}
    if len(stems) == 0 or len(stamps_all) < 2:
        return AlignmentResult(dict(poses_by_stamp), stems, stats)
    t0, t1 = stamps_all[0], stamps_all[-1]
    n_knots = max(2, int(np.ceil((t1 - t0) / knot_s)) + 1)
    spacing = max((t1 - t0) / (n_knots - 1), 1e-9)
    candidates = gather_stem_points(clouds, poses_by_stamp, stems, hits, lidar_in_base)
    current = StemModel(stems.center_xy.copy(), stems.breast_z, stems.lean, stems.radius.copy())  # refined in place
    active = np.ones(len(stems), bool)
    knots = np.zeros((n_knots, 3))
    for round_index in range(rounds):
        chosen = select_stem_points(candidates, current, gate_m, max_points_per_stem=max_points_per_stem, min_range_m=min_range_m,
                                    max_incidence_deg=max_incidence_deg)
        active &= np.bincount(chosen.stem, minlength=len(stems)) >= min_points
        if active.sum() < 3:
            return AlignmentResult(dict(poses_by_stamp), stems, stats)
        chosen = chosen.take(np.flatnonzero(active[chosen.stem]))
        position = (chosen.stamp - t0) / spacing
        knot = np.clip(np.floor(position).astype(np.int64), 0, n_knots - 2)
        fitted = StemModel(current.center_xy[active], stems.breast_z[active], stems.lean[active], stems.radius[active])
        problem = _Problem(chosen.xy, chosen.z, chosen.origins[:, :2], chosen.origins[:, 2:], knot, position - knot,
                           (np.cumsum(active) - 1)[chosen.stem], chosen.weight, n_knots, fitted, knot_sigmas, step_sigmas,
                           radius_sigma_m)
        start = problem.initial()
        start[: 3 * n_knots] = knots.ravel()  # the last round's trajectory correction
        start[3 * n_knots + 2::3] = current.radius[active]
        if round_index == 0:
            before = problem.residuals(start)[: len(chosen.xy)]
        solution, evaluations = levenberg_marquardt(problem.residuals, problem.jacobian, start, max_evaluations)
        after = problem.residuals(solution)[: len(chosen.xy)]
        knots, stem_params = problem.unpack(solution)
        current.center_xy[active], current.radius[active] = stem_params[:, :2], stem_params[:, 2]
        stats.update({"stems": int(active.sum()), "points": int(len(chosen.xy)), "rounds": round_index + 1,
                      "evaluations": int(stats.get("evaluations", 0) + evaluations),
                      "residual_median_mm_before": round(1000 * POINT_SIGMA_M * float(np.median(np.abs(before))), 3),
                      "residual_median_mm_after": round(1000 * POINT_SIGMA_M * float(np.median(np.abs(after))), 3),
                      "correction_rms_mm": round(1000 * float(np.sqrt(np.mean(np.sum(knots[:, :2] ** 2, axis=1)))), 3),
                      "yaw_rms_mrad": round(1000 * float(np.sqrt(np.mean(knots[:, 2] ** 2))), 3)})
    # every pose moved by its interpolated correction: rotated by the yaw about its own base, then shifted
    position = (stamps_all - t0) / spacing
    knot = np.clip(np.floor(position).astype(np.int64), 0, n_knots - 2)
    a = (position - knot)[:, None]
    correction = (1.0 - a) * knots[knot] + a * knots[knot + 1]
    poses = np.stack([np.asarray(poses_by_stamp[s], float) for s in stamps_all])
    cos, sin = np.cos(correction[:, 2]), np.sin(correction[:, 2])
    yaw = np.zeros((len(stamps_all), 3, 3))
    yaw[:, 0, 0], yaw[:, 0, 1], yaw[:, 1, 0], yaw[:, 1, 1], yaw[:, 2, 2] = cos, -sin, sin, cos, 1.0
    poses[:, :3, :3] = yaw @ poses[:, :3, :3]
    poses[:, :2, 3] += correction[:, :2]
    stats["applied"] = True
    result_stems = StemModel(current.center_xy[active], current.breast_z[active], current.lean[active], current.radius[active])
    return AlignmentResult(dict(zip(stamps_all.tolist(), poses)), result_stems, stats)
