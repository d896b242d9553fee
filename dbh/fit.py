"""Circle and cylinder fitting, batched over many point sets at once (no I/O).

Many small point sets (sub-slices of many trees) are fitted together: they are
padded into arrays ``points (B, M, d)`` with a boolean ``mask (B, M)`` marking
the real rows, so every fit below is a handful of numpy calls on the whole
batch instead of a Python loop over trees.

Methods (Tremblay et al., section "Least square cylinder fitting"):

* circle fits: Hyper (Al-Sharadqah & Chernov 2009), Pratt (1987), Taubin (1991),
  all in Chernov's SVD formulations;
* PCA surface normals over the q nearest neighbours;
* axis: A_N (vertical) or A_LLS (third right singular vector of the normals);
* cylinder: C_NLS (geometric least squares, Levenberg-Marquardt in an
  unconstrained 5-parameter local parametrisation) and C_NLSN (plus the
  normals penalty sum (n_i . a)^2);
* RANSAC on three-point circles with tolerance eps.

Units: metres.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

CIRCLE_METHODS = ("hyper", "pratt", "taubin")

RETRY_SHARE = 0.5
"""An A_N cylinder whose inliers are fewer than this share of its set's points is refitted from the A_LLS axis."""
RETRY_NORMALS_Q = 20
"""Neighbours of the normals that the A_LLS restart computes when none were given."""

MAX_INTERIOR_SHARE = 0.25
"""A fitted cylinder is rejected when the points well inside it exceed this share of its inliers."""

_FLOAT_TINY = 1e-300


# ---------------------------------------------------------------- batching


def pad_groups(
    values: np.ndarray,
    group: np.ndarray,
    n_groups: int,
    max_per_group: int | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scatter rows ``values (N, d)`` into padded per-group arrays.

    ``group (N,)`` holds each row's group in ``[0, n_groups)``. Returns
    ``padded (n_groups, M, d)``, ``mask (n_groups, M)`` and ``index
    (n_groups, M)`` (the source row of each slot, -1 for padding). Groups with
    more than ``max_per_group`` rows keep a random subset (seeded by ``rng``).
    """
    values = np.asarray(values, float)
    if values.ndim == 1:
        values = values[:, None]
    group = np.asarray(group, np.int64)
    if rng is not None and max_per_group is not None:
        order = np.lexsort((rng.random(len(group)), group))
    else:
        order = np.argsort(group, kind="stable")
    sorted_group = group[order]
    counts = np.bincount(sorted_group, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(order)) - starts[sorted_group]
    if max_per_group is not None:
        keep = rank < max_per_group
        order, sorted_group, rank = order[keep], sorted_group[keep], rank[keep]
        counts = np.minimum(counts, max_per_group)
    width = max(int(counts.max()) if n_groups else 0, 1)
    padded = np.zeros((n_groups, width, values.shape[1]))
    index = np.full((n_groups, width), -1, np.int64)
    padded[sorted_group, rank] = values[order]
    index[sorted_group, rank] = order
    return padded, index >= 0, index


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of ``values (B, M, d)`` using ``mask (B, M)``; NaN for empty sets."""
    n = mask.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (values * mask[..., None]).sum(axis=1) / n[:, None]


def vertical_continuity(
    points: np.ndarray,
    group: np.ndarray,
    layer: np.ndarray,
    n_layers: int,
    cell_m: float = 0.06,
) -> np.ndarray:
    """Fraction (N,) of a group's horizontal layers in which each point's column is occupied.

    The xy plane of every group is cut into ``cell_m`` cells; a column is the
    3x3 cells around a point's cell; the result is how many of the
    ``n_layers`` layers (``layer (N,)`` in ``[0, n_layers)``) put at least one
    point in that column, over ``n_layers``. A stem's surface is occupied at
    every height (close to 1); branches, foliage and noise only in a few layers.
    """
    points = np.asarray(points, float)
    group = np.asarray(group, np.int64)
    if len(points) == 0:
        return np.zeros(0)
    n_groups = int(group.max()) + 1
    low = np.full((n_groups, 2), np.inf)
    np.minimum.at(low, group, points[:, :2])
    ij = np.floor((points[:, :2] - low[group]) / cell_m).astype(np.int64) + 1
    K = int(ij.max()) + 3
    key = (group * K + ij[:, 0]) * K + ij[:, 1]
    cells, inverse = np.unique(key, return_inverse=True)
    bits = np.zeros(len(cells), np.int64)
    np.bitwise_or.at(bits, inverse, np.left_shift(1, np.clip(layer, 0, 62).astype(np.int64)))
    column = np.zeros(len(cells), np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            neighbour = cells + dx * K + dy
            pos = np.minimum(np.searchsorted(cells, neighbour), len(cells) - 1)
            found = cells[pos] == neighbour
            column |= np.where(found, bits[pos], 0)
    return np.bitwise_count(column[inverse]).astype(float) / n_layers


# ---------------------------------------------------------------- circles


@dataclass(frozen=True)
class CircleBatch:
    """Circles fitted to B point sets: ``center (B, 2)``, ``radius (B,)``, ``ok (B,)``."""

    center: np.ndarray
    radius: np.ndarray
    ok: np.ndarray


def fit_circles(xy: np.ndarray, mask: np.ndarray | None = None, method: str = "hyper",
                weights: np.ndarray | None = None) -> CircleBatch:
    """Algebraic circle fits of B padded 2D point sets ``xy (B, M, 2)``.

    ``method`` is ``hyper`` (Al-Sharadqah & Chernov 2009, unbiased on short
    arcs), ``pratt`` or ``taubin``. Sets with fewer than 3 points, or
    degenerate (collinear) ones, come back with ``ok`` False and NaN.
    ``weights (B, M)``, optional, > 0: each point's relative weight (a map voxel's hit count), which
    the moments are taken with (a point of weight k counts as k points there).
    """
    xy = np.asarray(xy, float)
    if mask is None:
        mask = np.ones(xy.shape[:2], bool)
    if method not in CIRCLE_METHODS:
        raise ValueError(f"unknown circle fit {method!r}; expected one of {CIRCLE_METHODS}")
    B = xy.shape[0]
    count = mask.sum(axis=1)
    w = mask.astype(float) if weights is None else np.where(mask, weights, 0.0)
    m, n = np.sqrt(w), w.sum(axis=1)  # every row scaled by sqrt(weight): the design's moments are the weighted ones
    with np.errstate(invalid="ignore", divide="ignore"):
        centroid = (xy * w[..., None]).sum(axis=1) / n[:, None]
    centroid = np.where(np.isfinite(centroid), centroid, 0.0)
    dx = xy[..., 0] - centroid[:, None, 0]
    dy = xy[..., 1] - centroid[:, None, 1]
    X, Y = dx * m, dy * m
    Z = (dx * dx + dy * dy) * m
    z_mean = (Z * m).sum(axis=1) / np.where(n > 0, n, 1.0)
    if method == "taubin":
        scale = 2.0 * np.sqrt(np.maximum(z_mean, _FLOAT_TINY))
        Z0 = (Z - z_mean[:, None] * m) / scale[:, None]
        design = np.stack([Z0, X, Y], axis=-1)
        _, _, Vt = np.linalg.svd(design, full_matrices=False)
        A3 = Vt[:, 2, :]
        A0 = A3[:, 0] / scale
        A = np.column_stack([A0, A3[:, 1], A3[:, 2], -z_mean * A0])
    else:
        design = np.stack([Z, X, Y, m], axis=-1)
        _, S, Vt = np.linalg.svd(design, full_matrices=False)
        V = np.swapaxes(Vt, 1, 2)
        singular = S[:, 3] <= 1e-12 * S[:, 0]
        Ninv = np.zeros((B, 4, 4))
        Ninv[:, 1, 1] = Ninv[:, 2, 2] = 1.0
        if method == "hyper":
            Ninv[:, 0, 3] = Ninv[:, 3, 0] = 0.5
            Ninv[:, 3, 3] = -2.0 * z_mean
        else:  # pratt
            Ninv[:, 0, 3] = Ninv[:, 3, 0] = -0.5
        W = V @ (S[:, :, None] * Vt)
        _, E = np.linalg.eigh(W @ Ninv @ W)
        A_star = E[:, :, 1]
        W_safe = W + singular[:, None, None] * np.eye(4)
        A = np.linalg.solve(W_safe, A_star[..., None])[..., 0]
        A = np.where(singular[:, None], V[:, :, 3], A)
    with np.errstate(invalid="ignore", divide="ignore"):
        center = -A[:, 1:3] / (2.0 * A[:, :1]) + centroid
        radius = np.sqrt(A[:, 1] ** 2 + A[:, 2] ** 2 - 4.0 * A[:, 0] * A[:, 3]) / np.abs(A[:, 0]) / 2.0
    ok = (count >= 3) & np.isfinite(radius) & np.all(np.isfinite(center), axis=1) & (radius > 0)
    center = np.where(ok[:, None], center, np.nan)
    radius = np.where(ok, radius, np.nan)
    return CircleBatch(center, radius, ok)


def _fit_one_circle(xy, method: str) -> tuple[float, float, float]:
    xy = np.asarray(xy, float)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"expected points of shape (N, 2), got {xy.shape}")
    fit = fit_circles(xy[None], None, method)
    return float(fit.center[0, 0]), float(fit.center[0, 1]), float(fit.radius[0])


def fit_circle_hyper(xy) -> tuple[float, float, float]:
    """Hyper circle fit (Al-Sharadqah & Chernov 2009) of points (N, 2): ``(xc, yc, r)``, metres."""
    return _fit_one_circle(xy, "hyper")


def fit_circle_pratt(xy) -> tuple[float, float, float]:
    """Pratt (1987) circle fit of points (N, 2): ``(xc, yc, r)``."""
    return _fit_one_circle(xy, "pratt")


def fit_circle_taubin(xy) -> tuple[float, float, float]:
    """Taubin (1991) circle fit of points (N, 2): ``(xc, yc, r)``."""
    return _fit_one_circle(xy, "taubin")


def circle_residuals(xy: np.ndarray, center: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Signed point-to-circle distances (B, M) of padded points (B, M, 2)."""
    return np.linalg.norm(xy - center[:, None, :], axis=-1) - radius[:, None]


def circle_radius_sigma(xy: np.ndarray, mask: np.ndarray, center: np.ndarray, radius: np.ndarray, full: bool = False):
    """RMS residual (B,) and the radius' standard error (B,) of geometric circle fits, metres.

    Standard error from the linearised least-squares covariance
    ``s^2 (J^T J)^-1`` with ``s^2 = sum d^2 / (n - 3)``; with ``full`` the
    (B, 3, 3) covariance of ``(xc, yc, r)`` comes third.
    """
    m = mask.astype(float)
    n = m.sum(axis=1)
    diff = xy - center[:, None, :]
    rho = np.maximum(np.linalg.norm(diff, axis=-1), 1e-12)
    d = (rho - radius[:, None]) * m
    J = np.concatenate([-diff / rho[..., None], -np.ones(rho.shape + (1,))], axis=-1) * m[..., None]
    H = np.einsum("bmi,bmj->bij", J, J) + 1e-18 * np.eye(3)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt((d**2).sum(axis=1) / n)
        s2 = (d**2).sum(axis=1) / np.maximum(n - 3, 1)
    cov = s2[:, None, None] * _safe_inverse(H)
    sigma = np.sqrt(np.maximum(cov[:, 2, 2], 0.0))
    return (rms, sigma, cov) if full else (rms, sigma)


def _safe_inverse(H: np.ndarray) -> np.ndarray:
    """Batched inverse that returns NaN (not an exception) for singular matrices."""
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        out = np.full_like(H, np.nan)
        for i in range(len(H)):  # only on the rare singular batch
            try:
                out[i] = np.linalg.inv(H[i])
            except np.linalg.LinAlgError:
                pass
        return out


def circles_from_three_points(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcircles of point triples (..., 2): centres (..., 2) and radii (...); inf for collinear."""
    ax, ay = p1[..., 0], p1[..., 1]
    bx, by = p2[..., 0], p2[..., 1]
    cx, cy = p3[..., 0], p3[..., 1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    center = np.stack([ux, uy], axis=-1)
    radius = np.hypot(ax - ux, ay - uy)
    radius = np.where(np.isfinite(radius), radius, np.inf)
    return center, radius


def ransac_circles(
    xy: np.ndarray,
    mask: np.ndarray,
    eps: float,
    iterations: int,
    rng: np.random.Generator,
    max_radius: float = np.inf,
    min_radius: float = 0.0,
    score_points: int = 64,
    work_budget: int = 4_000_000,
    score_mask: np.ndarray | None = None,
) -> np.ndarray:
    """RANSAC inliers (B, M) of padded 2D sets: the three-point circle with most points within ``eps``.

    Each set draws ``iterations`` three-point circles; they are scored on a
    random subset of at most ``score_points`` of its points (the count of
    inliers there estimates the count over all points) as inliers minus the
    points well inside the circle (a trunk is opaque, so a circle around a
    crown or a whorl of branches loses), and the best one's inliers are then
    taken over all points. Hypotheses with a radius outside
    ``[min_radius, max_radius]`` are skipped. Sets with fewer than 3 points
    come back with no inliers. With ``score_mask (B, M)``, hypotheses are
    drawn from and scored on the masked points only (e.g. the vertically
    continuous ones, so that branches cannot outvote the stem); a set with
    fewer than 10 such points uses all of its points.
    """
    B, M = mask.shape
    n = mask.sum(axis=1)
    centroid = np.where(np.isfinite(c := _masked_mean(xy, mask)), c, 0.0)
    local = (xy - centroid[:, None, :]) * mask[..., None]
    eligible = mask if score_mask is None else (score_mask & mask)
    n_eligible = eligible.sum(axis=1)
    eligible = np.where((n_eligible >= 10)[:, None], eligible, mask)
    n_eligible = eligible.sum(axis=1)
    # the eligible points of every set first, so that [0, n_eligible) indexes them
    eligible_order = np.argsort(~eligible, axis=1, kind="stable")
    safe_n = np.maximum(n_eligible, 1)
    S = min(score_points, M)
    rows_all = np.arange(B)[:, None]
    score_idx = eligible_order[rows_all, np.floor(rng.random((B, S)) * safe_n[:, None]).astype(np.int64)]
    scored = local[rows_all, score_idx]  # (B, S, 2)
    picks = np.floor(rng.random((B, iterations, 3)) * safe_n[:, None, None]).astype(np.int64)
    picks = eligible_order[rows_all[..., None], picks]
    p1, p2, p3 = (local[rows_all, picks[..., k]] for k in range(3))
    center, radius = circles_from_three_points(p1, p2, p3)
    plausible = (radius <= max_radius) & (radius >= min_radius)
    lo2 = np.maximum(radius - eps, 0.0) ** 2
    hi2 = (radius + eps) ** 2
    # a stem is opaque: points well inside a hypothesis circle (branches, a crown's envelope) count against it
    with np.errstate(invalid="ignore"):
        in2 = np.nan_to_num(np.maximum(radius - np.maximum(2.0 * eps, 0.25 * radius), 0.0) ** 2)
    score = np.zeros((B, iterations), np.int64)
    chunk = max(1, work_budget // max(1, iterations * S))
    for lo in range(0, B, chunk):
        sl = slice(lo, min(B, lo + chunk))
        dx = scored[sl, None, :, 0] - center[sl, :, None, 0]
        dy = scored[sl, None, :, 1] - center[sl, :, None, 1]
        d2 = dx * dx + dy * dy
        inside = (d2 < in2[sl, :, None]).sum(axis=2)
        score[sl] = ((d2 > lo2[sl, :, None]) & (d2 < hi2[sl, :, None])).sum(axis=2) - inside
    score = np.where(plausible, score, -1)
    best = np.argmax(score, axis=1)
    rows = np.arange(B)
    bc = center[rows, best]
    dx = local[..., 0] - bc[:, None, 0]
    dy = local[..., 1] - bc[:, None, 1]
    d2 = dx * dx + dy * dy
    inliers = (d2 > lo2[rows, best][:, None]) & (d2 < hi2[rows, best][:, None]) & mask
    inliers &= (score[rows, best] >= 0)[:, None] & (n >= 3)[:, None] & (inliers.sum(axis=1) >= 3)[:, None]
    return inliers


# ---------------------------------------------------------------- normals and axes


def estimate_normals(points: np.ndarray, q: int) -> np.ndarray:
    """Unit PCA surface normals (N, 3) of points (N, 3) from their ``q`` nearest neighbours.

    The normal is the eigenvector of the smallest eigenvalue of the
    neighbourhood covariance. Needs at least 3 points; with fewer than ``q``
    points all of them are the neighbourhood.
    """
    points = np.asarray(points, float)
    if len(points) < 3:
        return np.full_like(points, np.nan)
    k = min(q, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    neighbours = points[idx]
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vectors = np.linalg.eigh(cov)
    return vectors[:, :, 0]


def axis_from_normals(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """A_LLS axes (B, 3): the third right singular vector of each padded normals matrix, z >= 0."""
    nm = np.where(mask[..., None], np.nan_to_num(normals), 0.0)
    gram = np.einsum("bmi,bmj->bij", nm, nm)
    _, vectors = np.linalg.eigh(gram)
    axis = vectors[:, :, 0]
    return axis * np.where(axis[:, 2:3] < 0, -1.0, 1.0)


def orthonormal_frames(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (B, 3) each that complete the unit ``axis (B, 3)`` to a right-handed frame."""
    helper = np.where(np.abs(axis[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    return e1, e2


# ---------------------------------------------------------------- cylinders


@dataclass(frozen=True)
class CylinderBatch:
    """Cylinders fitted to B point sets.

    ``axis (B, 3)`` unit, z >= 0; ``center (B, 3)`` a point on the axis at the
    set's mean height along it; ``radius (B,)``; ``rms (B,)`` RMS residual;
    ``radius_sigma (B,)`` the radius' standard error; ``n_used (B,)`` points
    used (RANSAC inliers); ``ok (B,)``; ``shell (B,)`` the shell thickness
    (``shell_thickness``); ``roundness (B,)`` the radius' sensitivity to
    out-of-roundness (``roundness_sensitivity``, per unit relative amplitude). Metres.
    """

    axis: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    rms: np.ndarray
    radius_sigma: np.ndarray
    n_used: np.ndarray
    ok: np.ndarray
    covariance: np.ndarray | None = None
    inliers: np.ndarray | None = None
    shell: np.ndarray | None = None
    roundness: np.ndarray | None = None

    def position_covariance(self, along: np.ndarray | float = 0.0) -> np.ndarray:
        """Covariance (B, 3, 3) of the axis point ``along`` metres from ``center`` along the axis.

        Propagates the chart covariance: the point moves by ``s e1 + t e2``
        and, through the tilt ``(u, v)``, by ``along (u e1 + v e2)``.
        """
        e1, e2 = orthonormal_frames(np.nan_to_num(self.axis) + np.array([0, 0, 1e-12]))
        along = np.broadcast_to(np.asarray(along, float), (len(self.axis),))
        G = np.zeros((len(self.axis), 3, 5))
        G[:, :, 0] = along[:, None] * e1
        G[:, :, 1] = along[:, None] * e2
        G[:, :, 2] = e1
        G[:, :, 3] = e2
        cov = np.nan_to_num(self.covariance) if self.covariance is not None else np.zeros((len(G), 5, 5))
        return G @ cov @ np.swapaxes(G, 1, 2)


def _dot(components: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """Per-batch dot products (B, M) of channel-first points ``(3, B, M)`` with vectors ``(B, 3)``."""
    return components[0] * vector[:, 0, None] + components[1] * vector[:, 1, None] + components[2] * vector[:, 2, None]


def _cylinder_cost(P, m, a, c, r, normals, weight):
    """Cost (B,) and the pieces the Jacobian needs; ``P`` and ``normals`` are channel-first (3, B, M)."""
    w = P - c.T[:, :, None]
    wa = _dot(w, a)
    rho = np.sqrt(np.maximum((w * w).sum(0) - wa * wa, 1e-24))
    d = (rho - r[:, None]) * m
    cost = (d * d).sum(1)
    if normals is not None:
        na = _dot(normals, a) * m * weight
        cost = cost + (na * na).sum(1)
    return cost, w, wa, rho, d


def fit_cylinders_nls(
    points: np.ndarray,
    mask: np.ndarray,
    axis0: np.ndarray,
    center0: np.ndarray,
    radius0: np.ndarray,
    normals: np.ndarray | None = None,
    normals_weight: float = 1.0,
    iterations: int = 10,
    weights: np.ndarray | None = None,
):
    """Batched non-linear least-squares cylinders (C_NLS; C_NLSN when ``normals`` are given).

    Minimises ``sum (|(p_i - c) x a| - r)^2 [+ w^2 sum (n_i . a)^2]`` by
    Levenberg-Marquardt. Each step works in an unconstrained 5-parameter
    local chart around the current cylinder: the axis tilts by ``(u, v)``
    along the two directions orthogonal to it, the axis point moves by
    ``(s, t)`` in the plane orthogonal to it (so ``a . c`` stays fixed, the
    gauge Lukacs et al. remove), and ``r`` changes; no constraint is ever
    active. Returns ``axis, center, radius, rms, radius_sigma, covariance``;
    ``covariance (B, 5, 5)`` is ``s^2 (J^T J)^-1`` of ``(u, v, s, t, r)`` in the
    chart of the returned axis (``orthonormal_frames(axis)``). ``weights (B, M)``, optional: each point's
    relative weight (mean 1 over a set keeps ``rms`` and the covariance in points), which multiplies its
    squared residual (its normals term too).
    """
    m = _root_weights(mask, weights)
    n = (m * m).sum(axis=1)
    a = axis0 / np.linalg.norm(axis0, axis=1, keepdims=True)
    c = center0.astype(float).copy()
    r = radius0.astype(float).copy()
    P = np.moveaxis(np.where(mask[..., None], points, 0.0), -1, 0)
    N = None if normals is None else np.moveaxis(np.where(mask[..., None], np.nan_to_num(normals), 0.0), -1, 0)
    lam = np.full(len(a), 1e-3)
    cost, w, wa, rho, d = _cylinder_cost(P, m, a, c, r, N, normals_weight)
    eye = np.eye(5)

    for _ in range(iterations):
        J, e1, e2 = _cylinder_jacobian(m, a, w, wa, rho)
        H = J @ np.swapaxes(J, 1, 2)
        g = (J @ d[..., None])[..., 0]
        if N is not None:
            rn = _dot(N, a) * m * normals_weight
            Jn = np.zeros((len(a), 2, rho.shape[1]))
            Jn[:, 0] = _dot(N, e1) * m * normals_weight
            Jn[:, 1] = _dot(N, e2) * m * normals_weight
            H[:, :2, :2] += Jn @ np.swapaxes(Jn, 1, 2)
            g[:, :2] += (Jn @ rn[..., None])[..., 0]
        damped = H + lam[:, None, None] * (eye * np.diagonal(H, axis1=1, axis2=2)[:, None, :] + 1e-12 * eye)
        try:
            step = -np.linalg.solve(damped, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            step = -(_safe_inverse(damped) @ g[..., None])[..., 0]
        step = np.nan_to_num(step)
        a_new = a + step[:, :1] * e1 + step[:, 1:2] * e2
        a_new /= np.linalg.norm(a_new, axis=1, keepdims=True)
        c_new = c + step[:, 2:3] * e1 + step[:, 3:4] * e2
        r_new = r + step[:, 4]
        cost_new, w_new, wa_new, rho_new, d_new = _cylinder_cost(P, m, a_new, c_new, r_new, N, normals_weight)
        better = cost_new < cost
        a = np.where(better[:, None], a_new, a)
        c = np.where(better[:, None], c_new, c)
        r = np.where(better, r_new, r)
        cost = np.where(better, cost_new, cost)
        w = np.where(better[None, :, None], w_new, w)
        wa = np.where(better[:, None], wa_new, wa)
        rho = np.where(better[:, None], rho_new, rho)
        d = np.where(better[:, None], d_new, d)
        lam = np.where(better, lam / 3.0, lam * 4.0)
        # converged (steps below a micrometre and a micro-radian) or stalled (damping huge) everywhere
        if np.all((np.abs(step).max(axis=1) < 1e-6) | (lam > 1e6)):
            break

    # keep the axis pointing up and the axis point at the set's mean height along the axis
    a = a * np.where(a[:, 2:3] < 0, -1.0, 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_along = (_dot(P - c.T[:, :, None], a) * m * m).sum(1) / n
    c = c + np.nan_to_num(mean_along)[:, None] * a
    rms, radius_sigma, covariance = _cylinder_statistics(P, m, a, c, r)
    return a, c, np.abs(r), rms, radius_sigma, covariance


def _root_weights(mask: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """The per-point factor (B, M) the residuals are multiplied by: the mask as 0/1, times sqrt(weight) when given."""
    m = mask.astype(float)
    return m if weights is None else m * np.sqrt(np.maximum(weights, 0.0))


def _cylinder_jacobian(m, a, w, wa, rho):
    """J (B, 5, M): the derivatives of the point residuals in the chart at ``a``, and the chart's ``e1, e2``."""
    e1, e2 = orthonormal_frames(a)
    inv = m / rho
    we1 = _dot(w, e1) * inv
    we2 = _dot(w, e2) * inv
    J = np.empty((len(a), 5, rho.shape[1]))
    J[:, 0] = -wa * we1
    J[:, 1] = -wa * we2
    J[:, 2] = -we1
    J[:, 3] = -we2
    J[:, 4] = -m
    return J, e1, e2


def _cylinder_statistics(P, m, a, c, r):
    """RMS residual (B,), radius standard error (B,) and chart covariance ``s^2 (J^T J)^-1`` (B, 5, 5); ``P`` channel-first,
    ``m`` the residuals' factor (``_root_weights``)."""
    n = (m * m).sum(axis=1)
    _, w, wa, rho, d = _cylinder_cost(P, m, a, c, r, None, 1.0)
    J, _, _ = _cylinder_jacobian(m, a, w, wa, rho)
    H = J @ np.swapaxes(J, 1, 2) + 1e-18 * np.eye(5)
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = (d * d).sum(1)
        rms = np.sqrt(sq / n)
        s2 = sq / np.maximum(n - 5, 1)
    covariance = s2[:, None, None] * _safe_inverse(H)
    return rms, np.sqrt(np.maximum(covariance[:, 4, 4], 0.0)), covariance


# ---------------------------------------------------------------- range noise along the rays

GAUSS_HERMITE_STEP = np.sqrt(3.0)
"""Nodes 0, +-sqrt(3) sigma (weights 2/3, 1/6, 1/6): exact Gaussian expectations of polynomials up to degree 5."""
SINGLE_ARC_GAP_RATIO = 2.0
"""Without viewpoints, a set is one arc (seen from one range of sides) when its largest angular gap is this many times its next."""
MAX_NOISE_RADIUS_RATIO = 0.4
"""The correction is a second-order expansion in sigma / r: sets noisier than this (thin stems) keep the geometric fit."""
DEBIAS_ITERATIONS = 4
"""Gauss-Newton iterations of the corrected score (``debias_cylinders``) from the geometric fit."""


def ray_noise_factors(points: np.ndarray, mask: np.ndarray, viewpoints: np.ndarray) -> np.ndarray:
    """Unit noise directions (1, B, M, 3) of padded points seen from ``viewpoints (B, M, 3)``: along each ray."""
    los = np.where(mask[..., None], points - viewpoints, 0.0)
    norm = np.linalg.norm(los, axis=-1, keepdims=True)
    return np.where(norm > 1e-9, los / np.maximum(norm, 1e-9), 0.0)[None]


def arc_noise_factors(points: np.ndarray, mask: np.ndarray, axis: np.ndarray, center: np.ndarray,
                      min_gap: float = 0.0) -> np.ndarray:
    """Square-root factors (2, B, M, 3) of each point's unit range-noise covariance when the viewpoints are unknown.

    A lidar sees a stem's surface from viewers facing it; a far viewer at azimuth w (about the axis) sees the
    half circle |u - w| < 90 deg. So the arc a set covers (360 deg minus its largest angular gap) tells from which
    azimuths it was seen: [start + 90, end - 90] when it covers more than 180 deg, its mid-angle otherwise. Each
    point's noise covariance is the mean of v(w) v(w)^T over the viewers that see it, weighted by cos(u - w)
    (the density of returns a viewer puts on the surface), v(w) the horizontal unit vector toward viewer w.
    Exact for one far viewer; an approximation for a stem seen from several sides, where the bias is small.
    Sets whose largest gap is narrower than ``min_gap`` (radians) or than ``SINGLE_ARC_GAP_RATIO`` times their
    next gap (seen nearly all around, or from opposite sides: viewers this model cannot place) get zero
    factors: no correction.
    """
    axis = np.nan_to_num(axis) + np.array([0.0, 0.0, 1e-12])
    e1, e2 = orthonormal_frames(axis)
    w = points - np.nan_to_num(center)[:, None, :]
    u = np.arctan2(np.einsum("bmi,bi->bm", w, e2), np.einsum("bmi,bi->bm", w, e1))
    # the arc: the complement of the largest gap between consecutive angles (masked points only)
    sorted_u = np.sort(np.where(mask, u, np.inf), axis=1)
    n = mask.sum(axis=1)
    rows = np.arange(len(u))
    first = sorted_u[:, 0]
    last = sorted_u[rows, np.maximum(n - 1, 0)]
    with np.errstate(invalid="ignore"):
        gaps = np.diff(sorted_u, axis=1)
    gaps = np.where(np.isfinite(gaps), gaps, -np.inf)
    inner = np.argmax(gaps, axis=1)
    inner_gap = gaps[rows, inner] if gaps.shape[1] else np.full(len(u), -np.inf)
    wrap_gap = 2 * np.pi - (last - first)
    use_wrap = wrap_gap >= inner_gap
    start = np.where(use_wrap, first, sorted_u[rows, np.minimum(inner + 1, u.shape[1] - 1)])
    span = 2 * np.pi - np.where(use_wrap, wrap_gap, inner_gap)
    # one arc: its largest gap is at least twice the next (two opposite views leave two similar gaps at the flanks)
    all_gaps = np.concatenate([gaps, wrap_gap[:, None]], axis=1)
    second_gap = -np.partition(-all_gaps, 1, axis=1)[:, 1] if all_gaps.shape[1] > 1 else np.zeros(len(u))
    single_arc = (2 * np.pi - span >= min_gap) & (2 * np.pi - span >= SINGLE_ARC_GAP_RATIO * second_gap)
    # viewer azimuths relative to the arc's start: a point at x = u - start sees the viewers alpha = w - u
    w_lo = np.where(span > np.pi, 0.5 * np.pi, 0.5 * span)
    w_hi = np.where(span > np.pi, span - 0.5 * np.pi, 0.5 * span)
    x = np.mod(u - start[:, None], 2 * np.pi)
    a1 = np.clip(w_lo[:, None] - x, -0.5 * np.pi, 0.5 * np.pi)
    a2 = np.clip(w_hi[:, None] - x, -0.5 * np.pi, 0.5 * np.pi)
    mid = 0.5 * (a1 + a2)
    wide = (a2 - a1) > 1e-3
    s1, s2 = np.sin(a1), np.sin(a2)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(wide, s2 - s1, 1.0)
        crr = np.where(wide, (s2 - s2**3 / 3 - s1 + s1**3 / 3) / z, np.cos(mid) ** 2)
        ctt = np.where(wide, (s2**3 - s1**3) / 3 / z, np.sin(mid) ** 2)
        crt = np.where(wide, (np.cos(a1) ** 3 - np.cos(a2) ** 3) / 3 / z, np.sin(mid) * np.cos(mid))
    # eigen-decomposition of [[crr, crt], [crt, ctt]] in the (radial, tangential) basis
    half_sum, half_diff = 0.5 * (crr + ctt), 0.5 * (crr - ctt)
    root = np.hypot(half_diff, crt)
    beta = 0.5 * np.arctan2(2 * crt, crr - ctt)
    big, small = np.sqrt(np.maximum(half_sum + root, 0.0)), np.sqrt(np.maximum(half_sum - root, 0.0))
    radial = np.cos(u)[..., None] * e1[:, None, :] + np.sin(u)[..., None] * e2[:, None, :]
    tangential = -np.sin(u)[..., None] * e1[:, None, :] + np.cos(u)[..., None] * e2[:, None, :]
    cb, sb = np.cos(beta)[..., None], np.sin(beta)[..., None]
    f1 = big[..., None] * (cb * radial + sb * tangential)
    f2 = small[..., None] * (-sb * radial + cb * tangential)
    keep = mask[..., None] & single_arc[:, None, None]
    return np.stack([np.where(keep, f1, 0.0), np.where(keep, f2, 0.0)])


def _score_and_bias(P, m, a, c, r, factors):
    """The geometric fit's score ``J d`` (B, 5) and its second-order noise expectation (B, 5) at unit noise.

    ``E[d J] - d J`` over Gaussian noise with covariance ``sum_k f_k f_k^T`` (``factors (K, 3, B, M)``,
    channel-first) at every point, by Gauss-Hermite quadrature along each factor.
    """
    _, w, wa, rho, d = _cylinder_cost(P, m, a, c, r, None, 1.0)
    J, _, _ = _cylinder_jacobian(m, a, w, wa, rho)
    f0 = J * d[:, None, :]
    expected = np.zeros_like(f0)
    for f in factors:
        for sign in (1.0, -1.0):
            _, wk, wak, rhok, dk = _cylinder_cost(P + sign * GAUSS_HERMITE_STEP * f, m, a, c, r, None, 1.0)
            Jk, _, _ = _cylinder_jacobian(m, a, wk, wak, rhok)
            expected += (Jk * dk[:, None, :] - f0) / 6.0
    return f0.sum(2), expected.sum(2), J


def truncated_variance_ratio(c: np.ndarray) -> np.ndarray:
    """Var(X | |X| < c s) / s^2 for a centred Gaussian X of standard deviation s: ``1 - 2 c phi(c) / (2 Phi(c) - 1)``."""
    from scipy.special import ndtr

    c = np.maximum(np.asarray(c, float), 1e-6)
    inside = 2.0 * ndtr(c) - 1.0
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        ratio = 1.0 - 2.0 * c * np.exp(-0.5 * c * c) / np.sqrt(2.0 * np.pi) / inside
    return np.where(c < 1e-2, c * c / 3.0, np.clip(np.nan_to_num(ratio, nan=1.0), 0.0, 1.0))


def estimate_range_noise(points: np.ndarray, mask: np.ndarray, axis: np.ndarray, center: np.ndarray, radius: np.ndarray,
                         factors: np.ndarray, window: float, weights: np.ndarray | None = None) -> np.ndarray:
    """Range noise sigma (B,) of each set from its residuals about a fitted cylinder, metres; ``weights (B, M)``,
    optional, the points' relative weights (both sums weighted).

    A point's radial residual has the variance ``sigma^2 |F_i^T n_i|^2`` (``factors (K, B, M, 3)``, unit-sigma
    square-root factors of its noise covariance, ``n_i`` the surface normal), and the set holds only points
    with ``|d| < window`` (RANSAC's eps, about sigma on a mobile lidar): sigma solves
    ``sum d_i^2 = sum sigma^2 |F_i^T n_i|^2 truncated_variance_ratio(window / (sigma |F_i^T n_i|))`` (bisection).
    """
    m = mask.astype(float)
    P = np.moveaxis(np.where(mask[..., None], points, 0.0), -1, 0)
    a = np.nan_to_num(axis) + np.array([0.0, 0.0, 1e-12])
    _, w, wa, rho, d = _cylinder_cost(P, m, a, np.nan_to_num(center), np.nan_to_num(radius), None, 1.0)
    normal = (w - wa[None] * a.T[:, :, None]) / rho[None]
    seen = sum(((np.moveaxis(f, -1, 0) * normal).sum(0)) ** 2 for f in factors) * m
    m = m if weights is None else m * weights
    target = (d * d * m).sum(1)
    lo, hi = np.full(len(d), np.log(1e-4)), np.full(len(d), np.log(0.5))
    for _ in range(20):  # the truncated variance grows with sigma (20 halvings of log(5000): 1e-5 relative)
        mid = 0.5 * (lo + hi)
        s2 = np.exp(2 * mid)[:, None] * seen
        model = (s2 * truncated_variance_ratio(window / np.sqrt(np.maximum(s2, 1e-30))) * m).sum(1)
        lo, hi = np.where(model < target, mid, lo), np.where(model < target, hi, mid)
    return np.exp(0.5 * (lo + hi))


def debias_cylinders(points: np.ndarray, mask: np.ndarray, axis: np.ndarray, center: np.ndarray, radius: np.ndarray,
                     factors: np.ndarray, noise_sigma: float | np.ndarray, iterations: int = DEBIAS_ITERATIONS,
                     weights: np.ndarray | None = None):
    """Remove the second-order bias of geometric cylinder fits under anisotropic (range) noise.

    The geometric fit solves ``sum_i d_i grad d_i = 0`` (``d_i`` the radial residual). With noise along a
    direction that is not the surface normal (a lidar's range noise near a stem's silhouette runs almost
    tangentially) ``E[d_i grad d_i] != 0`` at the true cylinder: a tangential displacement moves a point
    outwards by ``delta^2 / (2 r)``, and the tangential-radial coupling pulls the centre toward the viewer;
    on a half arc, whose centre and radius are correlated, the radius comes out about ``2 sigma^2 / r`` small.
    This solves the corrected score ``sum_i (d_i grad d_i - b_i) = 0`` (``b_i`` that expectation, by
    Gauss-Hermite quadrature along the noise factors) by Gauss-Newton from the geometric fit.

    ``factors (K, B, M, 3)``: unit-sigma square-root factors of each point's noise covariance
    (``ray_noise_factors``, ``arc_noise_factors``); ``noise_sigma`` (m, scalar or (B,)). Returns
    ``axis, center, radius``; a set whose radius moves by more than 2 sigma (the iteration did not settle),
    or whose sigma exceeds ``MAX_NOISE_RADIUS_RATIO`` r, keeps its input. ``weights (B, M)``, optional: the
    points' relative weights, as in ``fit_cylinders_nls`` (the weighted score and its expectation).
    """
    m = _root_weights(mask, weights)
    P = np.moveaxis(np.where(mask[..., None], points, 0.0), -1, 0)
    a = np.nan_to_num(axis) + np.array([0.0, 0.0, 1e-12])
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    c, r = np.nan_to_num(center).copy(), np.nan_to_num(radius).copy()
    sigma = np.nan_to_num(np.broadcast_to(np.asarray(noise_sigma, float), (len(a),)))
    F = np.moveaxis(factors, -1, 1) * sigma[None, None, :, None]  # (K, 3, B, M)
    a0, c0, r0 = a.copy(), c.copy(), r.copy()
    for _ in range(iterations):
        g, bias, J = _score_and_bias(P, m, a, c, r, F)
        H = J @ np.swapaxes(J, 1, 2) + 1e-12 * np.eye(5)
        step = np.nan_to_num(-(_safe_inverse(H) @ (g - bias)[..., None])[..., 0])
        e1, e2 = orthonormal_frames(a)
        a = a + step[:, :1] * e1 + step[:, 1:2] * e2
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        c = c + step[:, 2:3] * e1 + step[:, 3:4] * e2
        r = r + step[:, 4]
    settled = np.isfinite(r) & (np.abs(r - r0) <= np.maximum(2.0 * sigma, 1e-4)) & (r > 0) & (sigma <= MAX_NOISE_RADIUS_RATIO * r0)
    a = np.where(settled[:, None], a, a0)
    c = np.where(settled[:, None], c, c0)
    r = np.where(settled, r, r0)
    return a * np.where(a[:, 2:3] < 0, -1.0, 1.0), c, r


def _correct_range_noise(local, inliers, axis, center, radius, stats, eps, viewpoints, noise_sigma, min_gap_deg, weights=None):
    """``debias_cylinders`` on the sets it applies to (all with ``viewpoints``, else the one-arc sets), with the
    noise estimated (``noise_sigma`` None) or given; returns axis, center, radius and the refreshed statistics."""
    if viewpoints is not None:
        factors = ray_noise_factors(local, inliers, viewpoints)
    else:
        factors = arc_noise_factors(local, inliers, axis, center, min_gap=np.radians(min_gap_deg))
    active = np.nonzero(factors.any(axis=(0, 2, 3)))[0]
    axis, center, radius = axis.copy(), center.copy(), radius.copy()
    rms, radius_sigma, covariance = (x.copy() for x in stats)
    if len(active) == 0:
        return axis, center, radius, rms, radius_sigma, covariance
    pts, use, f = local[active], inliers[active], factors[:, active]
    sigma = noise_sigma
    wts = None if weights is None else weights[active]
    if sigma is None:
        sigma = estimate_range_noise(pts, use, axis[active], center[active], radius[active], f, eps, wts)
    a, c, r = debias_cylinders(pts, use, axis[active], center[active], radius[active], f, sigma, weights=wts)
    axis[active], center[active], radius[active] = a, c, r
    rms[active], radius_sigma[active], covariance[active] = _cylinder_statistics(
        np.moveaxis(np.where(use[..., None], pts, 0.0), -1, 0), _root_weights(use, wts), a, c, r)
    return axis, center, radius, rms, radius_sigma, covariance


def shell_thickness(points: np.ndarray, mask: np.ndarray, axis: np.ndarray, center: np.ndarray, radius: np.ndarray,
                    window: float) -> np.ndarray:
    """Shell thickness (B,) of padded sets around fitted cylinders: 1.4826 x the median |radial residual|, metres.

    Taken over every point within ``window`` of the surface, not only RANSAC's inliers (whose
    residuals eps truncates), so a smeared or doubled stem shows a thicker shell than a sharp
    one. NaN for a set with no point in the window.
    """
    axis = np.nan_to_num(axis) + np.array([0.0, 0.0, 1e-12])
    w = points - np.nan_to_num(center)[:, None, :]
    wa = np.einsum("bmi,bi->bm", w, axis)
    d = np.abs(np.sqrt(np.maximum((w * w).sum(-1) - wa * wa, 0.0)) - np.nan_to_num(radius)[:, None])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return 1.4826 * np.nanmedian(np.where(mask & (d < window), d, np.nan), axis=1)


def roundness_sensitivity(points: np.ndarray, mask: np.ndarray, axis: np.ndarray, center: np.ndarray,
                          harmonics: tuple[int, ...] = (2, 3)) -> np.ndarray:
    """How much a stem's out-of-roundness moves each fitted radius (B,), per unit relative amplitude.

    A stem ``rho(theta) = r (1 + e cos(n (theta - phi)))`` (ovality n = 2, three lobes n = 3) seen at
    the angles ``theta_i`` of the masked points: to first order the fitted radius moves by
    ``r e c_n(phi)``, ``c_n`` the constant term of the least-squares regression of
    ``cos(n (theta - phi))`` on ``(1, cos theta, sin theta)`` over those angles (what a circle fit
    cannot tell apart from a shift of the centre and the radius). Returns
    ``sqrt(sum_n E_phi c_n^2)`` for a random phase: 0 for points all around the stem (the
    harmonics are orthogonal to the circle there), 1.3 on a 180-degree arc, 4.1 on a 90-degree arc
    (n = 2 alone: 1.0 and 1.8). A tape measures the
    mean radius whatever the shape, so this is an error of the fit.
    """
    axis = np.nan_to_num(axis) + np.array([0.0, 0.0, 1e-12])
    e1, e2 = orthonormal_frames(axis)
    w = points - np.nan_to_num(center)[:, None, :]
    theta = np.arctan2(np.einsum("bmi,bi->bm", w, e2), np.einsum("bmi,bi->bm", w, e1))
    m = mask.astype(float)
    X = np.stack([m, np.cos(theta) * m, np.sin(theta) * m], axis=-1)
    Y = np.stack([f(n * theta) * m for n in harmonics for f in (np.cos, np.sin)], axis=-1)
    coef = _safe_inverse(np.einsum("bmi,bmj->bij", X, X) + 1e-9 * np.eye(3)) @ np.einsum("bmi,bmj->bij", X, Y)
    # E_phi (a cos(n phi) + b sin(n phi))^2 = (a^2 + b^2) / 2 for the constant terms a, b of cos and sin
    return np.sqrt(0.5 * (coef[:, 0, :] ** 2).sum(axis=1))


def fit_cylinder_batch(
    points: np.ndarray,
    mask: np.ndarray,
    normals: np.ndarray | None,
    *,
    axis_method: str = "A_N",
    cylinder_method: str = "C_NLS",
    circle_method: str = "hyper",
    eps: float = 0.02,
    ransac_iterations: int = 100,
    nls_iterations: int = 10,
    normals_weight: float = 1.0,
    min_points: int = 8,
    max_radius: float = 1.0,
    rng: np.random.Generator | None = None,
    score_mask: np.ndarray | None = None,
    restart_from_normals: bool = False,
    max_tilt_deg: float = 90.0,
    noise_correction: bool = False,
    viewpoints: np.ndarray | None = None,
    noise_sigma: float | None = None,
    min_gap_deg: float = 60.0,
    weights: np.ndarray | None = None,
) -> CylinderBatch:
    """The paper's per-slice pipeline on B padded sub-slices ``points (B, M, 3)``.

    Axis (A_N or A_LLS from ``normals``), projection on the plane orthogonal
    to it, RANSAC with tolerance ``eps``, algebraic circle fit on the
    inliers, then optional C_NLS / C_NLSN refinement on the inliers starting
    from that circle. A set with fewer than ``min_points`` points or inliers,
    or a radius above ``max_radius``, is not ``ok``. ``score_mask`` restricts
    RANSAC's hypotheses and scoring (see ``ransac_circles``). With
    ``restart_from_normals``, an A_N cylinder fit whose inliers are fewer than
    ``RETRY_SHARE`` of its set is refitted from the A_LLS axis (normals computed
    for those sets when none are given), and the cylinder with clearly more
    inliers is kept: a vertical first guess on a tall, tilted set seen over a
    short arc otherwise converges to a thin wrong cylinder through a band. A
    restart whose axis leans more than ``max_tilt_deg`` from the vertical is
    not kept (the caller would reject it as a branch). With ``noise_correction``
    the C_NLS / C_NLSN cylinders are refitted by ``debias_cylinders`` for range
    noise along the rays: from ``viewpoints (B, M, 3)`` (each point's sensor
    position) when given, else on the one-arc sets (``arc_noise_factors`` with
    ``min_gap_deg``); ``noise_sigma`` (m) or, when None, the noise estimated
    from the inliers (``estimate_range_noise``). ``weights (B, M)``, optional, > 0: each point's relative
    weight (a map voxel's hit count: how many returns the one point stands for), which the algebraic circle,
    C_NLS / C_NLSN and the noise correction weight the inliers by (normalised to mean 1 over each set);
    RANSAC, the shell thickness, the roundness and the interior test count points.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    if weights is not None:
        weights = np.where(mask, np.maximum(np.asarray(weights, float), 0.0), 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            weights = np.nan_to_num(weights * (mask.sum(axis=1) / weights.sum(axis=1))[:, None])
    B = len(points)
    n_points = mask.sum(axis=1)
    if axis_method == "A_N":
        axis = np.tile([0.0, 0.0, 1.0], (B, 1))
    elif axis_method == "A_LLS":
        if normals is None:
            raise ValueError("A_LLS needs normals")
        axis = axis_from_normals(normals, mask)
    else:
        raise ValueError(f"unknown axis method {axis_method!r}")
    if cylinder_method not in ("none", "C_NLS", "C_NLSN"):
        raise ValueError(f"unknown cylinder method {cylinder_method!r}")
    e1, e2 = orthonormal_frames(axis)
    origin = np.nan_to_num(_masked_mean(points, mask))
    local = points - origin[:, None, :]
    xy = np.stack([np.einsum("bmi,bi->bm", local, e1), np.einsum("bmi,bi->bm", local, e2)], axis=-1)
    xy = np.where(mask[..., None], xy, 0.0)

    inliers = ransac_circles(xy, mask, eps, ransac_iterations, rng, max_radius=max_radius, score_mask=score_mask)
    circle = fit_circles(xy, inliers, circle_method, weights)
    # one consensus refresh around the algebraic circle, then refit
    refreshed = (np.abs(circle_residuals(xy, np.nan_to_num(circle.center), np.nan_to_num(circle.radius))) < eps) & mask
    if weights is None:
        use_refresh = circle.ok & (refreshed.sum(1) >= inliers.sum(1))
    else:  # more weight, not more points: the window re-centred on the weighted circle
        use_refresh = circle.ok & ((refreshed * weights).sum(1) >= (inliers * weights).sum(1))
    inliers = np.where(use_refresh[:, None], refreshed, inliers)
    circle = fit_circles(xy, inliers, circle_method, weights)
    n_used = inliers.sum(axis=1)
    ok = circle.ok & (n_used >= min_points) & (n_points >= min_points)

    centre2 = np.nan_to_num(circle.center)
    radius = np.nan_to_num(circle.radius)
    along = _masked_mean(np.einsum("bmi,bi->bm", local, axis)[..., None], inliers)[:, 0]
    center3 = origin + centre2[:, :1] * e1 + centre2[:, 1:2] * e2 + np.nan_to_num(along)[:, None] * axis
    if cylinder_method == "none":
        rms, radius_sigma, circle_cov = circle_radius_sigma(xy, inliers, centre2, radius, full=True)
        # the circle's (x, y, r) in the A_N/A_LLS frame are the chart's (s, t, r); the axis is not estimated
        covariance = np.zeros((B, 5, 5))
        covariance[:, 2:, 2:] = circle_cov
    else:
        use_normals = normals if cylinder_method == "C_NLSN" else None
        if use_normals is not None and not np.all(np.isfinite(use_normals[mask])):
            use_normals = np.nan_to_num(use_normals)
        axis, center3, radius, rms, radius_sigma, covariance = fit_cylinders_nls(
            local,
            inliers,
            axis,
            center3 - origin,
            radius,
            normals=use_normals,
            normals_weight=normals_weight,
            iterations=nls_iterations,
            weights=weights,
        )
        # consensus refresh in 3D: a tilted stem seen along a vertical first guess
        # keeps only a band of inliers, so re-select them around the cylinder and refit
        w = local - center3[:, None, :]
        wa = np.einsum("bmi,bi->bm", w, axis)
        dist = np.sqrt(np.maximum((w * w).sum(-1) - wa * wa, 0.0)) - radius[:, None]
        refreshed = (np.abs(dist) < eps) & mask
        grow = refreshed.sum(1) > 1.05 * n_used + 2
        if weights is not None:  # RANSAC's window came from the unweighted points: re-centre it on the weighted cylinder
            grow = (refreshed != inliers).any(axis=1) & (refreshed.sum(1) >= 0.5 * n_used)
        if np.any(grow):
            inliers = np.where(grow[:, None], refreshed, inliers)
            n_used = inliers.sum(axis=1)
            axis, center3, radius, rms, radius_sigma, covariance = fit_cylinders_nls(
                local,
                inliers,
                axis,
                center3,
                radius,
                normals=use_normals,
                normals_weight=normals_weight,
                iterations=max(3, nls_iterations // 2),
                weights=weights,
            )
        if noise_correction:
            # the range noise runs along the rays, not along the normals: remove the bias that leaves
            views = None if viewpoints is None else viewpoints - origin[:, None, :]
            axis, center3, radius, rms, radius_sigma, covariance = _correct_range_noise(
                local, inliers, axis, center3, radius, (rms, radius_sigma, covariance), eps, views, noise_sigma, min_gap_deg,
                weights)
        center3 = center3 + origin
    ok = ok & np.isfinite(radius) & (radius > 0) & (radius <= max_radius) & np.isfinite(rms)
    # a trunk is opaque: a cylinder with many points well inside it is a crown's or a whorl's envelope
    w = points - center3[:, None, :]
    wa = np.einsum("bmi,bi->bm", w, np.nan_to_num(axis))
    axial = np.sqrt(np.maximum((w * w).sum(-1) - wa * wa, 0.0))
    with np.errstate(invalid="ignore"):
        interior = ((axial < (radius - np.maximum(2.0 * eps, 0.25 * radius))[:, None]) & mask).sum(axis=1)
    ok = ok & (interior <= MAX_INTERIOR_SHARE * np.maximum(n_used, 1))
    shell = shell_thickness(points, mask, axis, center3, radius, 3.0 * eps)
    roundness = roundness_sensitivity(points, inliers, axis, center3)
    nan = np.nan
    result = CylinderBatch(
        axis=np.where(ok[:, None], axis, nan),
        center=np.where(ok[:, None], center3, nan),
        radius=np.where(ok, radius, nan),
        rms=np.where(ok, rms, nan),
        radius_sigma=np.where(ok, radius_sigma, nan),
        n_used=n_used,
        ok=ok,
        covariance=np.where(ok[:, None, None], covariance, nan),
        inliers=inliers & ok[:, None],
        shell=np.where(ok, shell, nan),
        roundness=np.where(ok, roundness, nan),
    )
    # a vertical first guess on a tall, tilted, short-arc set can converge to a thin wrong cylinder that keeps
    # only a band of the points: restart those from the A_LLS axis and keep whichever cylinder explains more points
    retry = restart_from_normals & (axis_method == "A_N") & (cylinder_method != "none") & (n_points >= min_points) \
        & (n_used < RETRY_SHARE * n_points)
    if np.any(retry):
        idx = np.nonzero(retry)[0]
        if normals is None:
            local_pts = np.where(mask[idx, :, None], points[idx], 0.0)
            separated = local_pts + (np.arange(len(idx)) * 1.0e4)[:, None, None] * np.array([1.0, 0.0, 0.0])
            rows = mask[idx]
            sub_normals = np.zeros_like(local_pts)
            sub_normals[rows] = estimate_normals(separated[rows], RETRY_NORMALS_Q)
        else:
            sub_normals = normals[idx]
        second = fit_cylinder_batch(points[idx], mask[idx], sub_normals, axis_method="A_LLS", cylinder_method=cylinder_method,
                                    circle_method=circle_method, eps=eps, ransac_iterations=ransac_iterations,
                                    nls_iterations=nls_iterations, normals_weight=normals_weight, min_points=min_points,
                                    max_radius=max_radius, rng=rng, score_mask=None if score_mask is None else score_mask[idx],
                                    noise_correction=noise_correction, viewpoints=None if viewpoints is None else viewpoints[idx],
                                    noise_sigma=noise_sigma, min_gap_deg=min_gap_deg,
                                    weights=None if weights is None else weights[idx])
        # a restart leaning beyond max_tilt_deg is not kept: it would replace an upright cylinder that fit_slices then
        # rejects as too tilted (on smeared or doubled stems, a tilted cylinder through a thin slab explains more points)
        with np.errstate(invalid="ignore"):
            upright = second.axis[:, 2] >= np.cos(np.radians(max_tilt_deg))
        better = second.ok & upright & (~ok[idx] | (second.n_used > 1.05 * n_used[idx] + 2))
        if np.any(better):
            take = idx[better]
            fields = {}
            for name in ("axis", "center", "radius", "rms", "radius_sigma", "n_used", "ok", "covariance", "inliers", "shell", "roundness"):
                merged = getattr(result, name).copy()
                merged[take] = getattr(second, name)[better]
                fields[name] = merged
            result = CylinderBatch(**fields)
    return result
