"""Per-tree DBH: select each tree's slice around breast height, fit its sub-slice cylinders, vote.

The core is two steps so that the hyperparameter grid can reuse the first:

* ``select_slices`` cuts, for every tree region (a box), the points between
  breast height - h/2 and + h/2, where breast height is 1.3 m above the DTM at
  the region's centre (the paper's point selection);
* ``fit_slices`` splits each slice into ``n_cyls`` vertical sub-slices, fits
  them all in one batch (``dbh.fit.fit_cylinder_batch``) and votes.

``estimate_trees`` does both. One bad tree gets a status and a reason; it
never stops the run. Units: metres.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from dbh.config import DbhConfig
from dbh.fit import CylinderBatch, estimate_normals, fit_cylinder_batch, pad_groups, vertical_continuity
from dbh.ground import GroundModel
from treeslam.errors import InputError
from treeslam.progress import ProgressCallback

log = logging.getLogger(__name__)

STATUSES = ("ok", "too_few_points", "fit_failed", "outside_map")

SELECTION_MARGIN_M = 1.0
"""Height band (beyond h/2 around breast height above the local DTM) pre-selected before the per-box cut, metres."""
BOX_CELL_M = 0.5
"""Grid cell of ``within_any_box``'s prefilter, metres (boxes are about a metre across)."""
BOX_Z_MARGIN_M = 0.01
"""``within_any_box`` keeps points this far above and below the boxes' z range, metres (float32 rounding)."""

CONTINUITY_LAYERS = 6
"""Layers of the slice for the vertical-continuity test of RANSAC's scoring points."""
CONTINUITY_MIN = 0.66
"""A point is vertically continuous when its column is occupied in at least this share of the layers."""

MEDIAN_EFFICIENCY = np.sqrt(np.pi / 2.0)
"""Standard error of a median of normal samples over that of their mean (1.2533)."""
ONE_SIGMA_QUANTILE = 0.841345
"""The normal distribution's cumulative probability at +1 sigma."""
MAP_ERROR_RATIO = 1.0
"""Diameter error per metre of shell thickness beyond the sensor's (a surface displaced by delta moves the fit by ~delta)."""


@dataclass(frozen=True)
class TreeBox:
    """An axis-aligned box around one trunk (the paper's manual segmentation), metres."""

    tree_id: int
    xmin: float
    ymin: float
    zmin: float
    xmax: float
    ymax: float
    zmax: float

    @property
    def center_xy(self) -> tuple[float, float]:
        return (0.5 * (self.xmin + self.xmax), 0.5 * (self.ymin + self.ymax))


@dataclass(frozen=True)
class TreeDbh:
    """One tree's DBH estimate.

    ``x, y`` the stem centre at breast height (the box centre when no fit);
    ``z_ground`` the DTM height there; ``dbh_m`` and ``dbh_sigma_m`` metres
    (NaN unless ``status == "ok"``); ``n_points`` the slice's point count;
    ``reason`` why a status is not ok; ``cylinder_diameters_m`` the voting
    sub-slices' diameters (NaN for a failed sub-slice); ``axis`` the median
    unit stem axis; ``rms_m`` the median RMS residual of the cylinders.
    """

    tree_id: int
    x: float
    y: float
    z_ground: float
    dbh_m: float
    dbh_sigma_m: float
    n_points: int
    status: str
    reason: str = ""
    cylinder_diameters_m: tuple[float, ...] = ()
    axis: tuple[float, float, float] = (float("nan"),) * 3
    rms_m: float = float("nan")
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class TreeSlices:
    """The slice points of T trees around breast height.

    ``points (K, 3)`` and ``tree_index (K,)`` (into the per-tree arrays);
    ``breast_z (T,)`` the breast-height z; ``thickness_m`` the selected slice
    thickness (fits may use a thinner one); ``status``/``reason`` (T,) a
    status already decided at selection (``outside_map``), else "".
    """

    tree_ids: np.ndarray
    center_xy: np.ndarray
    z_ground: np.ndarray
    breast_z: np.ndarray
    points: np.ndarray
    tree_index: np.ndarray
    thickness_m: float
    status: list[str]
    reason: list[str]
    viewpoints: np.ndarray | None = None
    weights: np.ndarray | None = None
    """Each slice point's relative weight (K,) (a map voxel's hit count), or None: every point counts once."""

    def __len__(self) -> int:
        return len(self.tree_ids)

    def normals(self, q: int) -> np.ndarray:
        """PCA normals (K, 3) of the slice points, neighbours taken within each tree only."""
        if len(self.points) < 3:
            return np.full(self.points.shape, np.nan)
        # shift every tree far apart along x so one KD-tree never mixes two trees
        separated = self.points + np.column_stack([self.tree_index * 1.0e4, np.zeros((len(self.points), 2))])
        return estimate_normals(separated, q)


def within_any_box(points: np.ndarray, boxes: list[TreeBox], cell_m: float = BOX_CELL_M) -> np.ndarray:
    """Mask (N,) of the points (N, 3) that may lie in one of the boxes, conservatively: the point's ``cell_m`` grid
    cell is within one cell of a box's xy extent and its z within the z range of the boxes there (1 cm margin).

    One pass over the whole map in its own dtype, so that the per-box selection handles only the points near boxes."""
    points = np.asarray(points)
    if not boxes or len(points) == 0:
        return np.zeros(len(points), bool)
    lows = np.array([[b.xmin, b.ymin] for b in boxes], float)
    highs = np.array([[b.xmax, b.ymax] for b in boxes], float)
    origin = lows.min(axis=0) - 2.0 * cell_m
    first = np.floor((lows - origin) / cell_m).astype(np.int64) - 1
    last = np.floor((highs - origin) / cell_m).astype(np.int64) + 1
    shape = tuple(int(n) for n in last.max(axis=0) + 2)
    z_low = np.full(shape, np.inf, np.float32)
    z_high = np.full(shape, -np.inf, np.float32)
    for box, (i0, j0), (i1, j1) in zip(boxes, first, last):  # a few hundred boxes, not points
        z_low[i0:i1 + 1, j0:j1 + 1] = np.minimum(z_low[i0:i1 + 1, j0:j1 + 1], box.zmin - BOX_Z_MARGIN_M)
        z_high[i0:i1 + 1, j0:j1 + 1] = np.maximum(z_high[i0:i1 + 1, j0:j1 + 1], box.zmax + BOX_Z_MARGIN_M)
    dtype = points.dtype if points.dtype in (np.float32, np.float64) else np.dtype(np.float64)  # integer maps too
    x, y, z = (points[:, k] for k in range(3))
    i = np.floor((x - dtype.type(origin[0])) / dtype.type(cell_m))
    j = np.floor((y - dtype.type(origin[1])) / dtype.type(cell_m))
    on_grid = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
    i = np.where(on_grid, i, 0).astype(np.int64)
    j = np.where(on_grid, j, 0).astype(np.int64)
    flat = i * shape[1] + j
    return on_grid & (z >= z_low.ravel()[flat]) & (z <= z_high.ravel()[flat])


def select_slices(
    points: np.ndarray,
    boxes: list[TreeBox],
    ground: GroundModel,
    config: DbhConfig,
    thickness_m: float | None = None,
    viewpoints: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> TreeSlices:
    """Points of each box between breast height - h/2 and + h/2 (h = ``thickness_m`` or the config's).

    ``viewpoints (N, 3)``, optional: the sensor position each point was measured from (m); kept with the
    slice points so the fit can model the range noise along each ray. ``weights (N,)``, optional, > 0: each
    point's relative weight (a thinned map's hit count per voxel, ``dbh.io.read_weights``), kept with the slice
    points for the weighted fit.
    """
    thickness = config.slice_thickness_m if thickness_m is None else thickness_m
    points = np.asarray(points)
    if viewpoints is not None:
        viewpoints = np.asarray(viewpoints)
        if viewpoints.shape != points.shape:
            raise InputError(f"viewpoints must have the points' shape {points.shape}, got {viewpoints.shape}")
    if weights is not None:
        weights = np.asarray(weights).reshape(-1)
        if len(weights) != len(points) or not np.all(np.isfinite(weights) & (weights > 0)):
            raise InputError(f"weights must be {len(points)} positive finite values, got {len(weights)}")
    # the points no box can hold leave first, in the input's precision (a whole map is tens of millions of points);
    # the rest, in their order, go on in float64 as before
    inside = within_any_box(points, boxes)
    points = np.asarray(np.compress(inside, points, axis=0), float)
    viewpoints = None if viewpoints is None else np.asarray(np.compress(inside, viewpoints, axis=0), float)
    weights = None if weights is None else np.asarray(np.compress(inside, weights), float)
    T = len(boxes)
    tree_ids = np.array([b.tree_id for b in boxes], np.int64)
    centers = np.array([b.center_xy for b in boxes], float).reshape(T, 2)
    z_ground = ground.height_at(centers) if T else np.zeros(0)
    breast_z = z_ground + config.breast_height_m
    status = [""] * T
    reason = [""] * T
    covered = ground.covers(centers) if T else np.zeros(0, bool)
    # keep only points near breast height above the local ground (boxes are cut by the DTM at their
    # centre, which may differ from the local ground by the slope across the box: hence the margin)
    if T and len(points):
        hag = ground.height_above_ground(points)
        near = np.abs(hag - config.breast_height_m) <= thickness / 2.0 + SELECTION_MARGIN_M
        points = points[near]
        viewpoints = None if viewpoints is None else viewpoints[near]
        weights = None if weights is None else weights[near]
    chunks_points, chunks_index, chunks_views, chunks_weights = [], [], [], []
    if T and len(points):
        from scipy.spatial import cKDTree

        half = np.array([[0.5 * (b.xmax - b.xmin), 0.5 * (b.ymax - b.ymin)] for b in boxes])
        # one KD-tree query per box (in C) for the points within the box's circumscribed circle
        near_lists = cKDTree(points[:, :2]).query_ball_point(centers, np.hypot(half[:, 0], half[:, 1]))
    else:
        near_lists = [[] for _ in boxes]
    for t, box in enumerate(boxes):
        if not covered[t]:
            status[t] = "outside_map"
            reason[t] = "the box centre is not over the map's ground"
            continue
        if not near_lists[t]:
            continue
        candidate = points[np.asarray(near_lists[t], np.int64)]
        z_lo = max(breast_z[t] - thickness / 2.0, box.zmin)
        z_hi = min(breast_z[t] + thickness / 2.0, box.zmax)
        keep = (
            (candidate[:, 0] >= box.xmin)
            & (candidate[:, 0] <= box.xmax)
            & (candidate[:, 1] >= box.ymin)
            & (candidate[:, 1] <= box.ymax)
            & (candidate[:, 2] >= z_lo)
            & (candidate[:, 2] <= z_hi)
        )
        if keep.any():
            chunks_points.append(candidate[keep])
            chunks_index.append(np.full(int(keep.sum()), t, np.int64))
            if viewpoints is not None:
                chunks_views.append(viewpoints[np.asarray(near_lists[t], np.int64)][keep])
            if weights is not None:
                chunks_weights.append(weights[np.asarray(near_lists[t], np.int64)][keep])
    sel_points = np.concatenate(chunks_points) if chunks_points else np.zeros((0, 3))
    sel_index = np.concatenate(chunks_index) if chunks_index else np.zeros(0, np.int64)
    sel_views = None
    if viewpoints is not None:
        sel_views = np.concatenate(chunks_views) if chunks_views else np.zeros((0, 3))
    sel_weights = None
    if weights is not None:
        sel_weights = np.concatenate(chunks_weights) if chunks_weights else np.zeros(0)
    return TreeSlices(tree_ids, centers, z_ground, breast_z, sel_points, sel_index, thickness, status, reason, sel_views,
                      sel_weights)


def _vote(diameters: np.ndarray, sigmas: np.ndarray, ok: np.ndarray, voting: str, rms: np.ndarray | None = None,
          model_error_ratio: float = 0.0, shell: np.ndarray | None = None, surface_noise_m: float | None = None,
          roundness: np.ndarray | None = None, out_of_roundness: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """DBH (T,) and its standard error (T,) from sub-slice diameters (T, C), metres.

    ``sigma^2 = stat^2 + model^2 + shape^2 + map^2``, four independent error sources:

    * ``stat = f sqrt((t_{k-1}^2 s_d^2 + s_fit^2) / k)``: the statistical error of the vote over the
      k sub-slices that gave a cylinder. ``s_d`` is the standard deviation of their diameters (taper,
      bark pits, occlusion and noise that differ between heights), ``s_fit`` the RMS of each fit's own
      standard error (``s^2 (J^T J)^-1``, the only term when k = 1; it already grows on a short arc,
      whose radius is poorly determined). ``t_{k-1}`` is Student's t quantile at 84.13 % with k - 1
      degrees of freedom (1.84 for k = 2, 1.14 for k = 5): s_d is itself estimated from k values.
      ``f`` = 1.2533 for V_median (a median's standard error over a mean's), 1 for V_mean.
    * ``model = model_error_ratio x the median RMS residual``: the error of a least-squares cylinder
      against the tape, which voting does not average away because it is the same at every height
      (a tape rides on the bark's ridges, a fit runs through them).
    * ``shape = out_of_roundness x DBH x the median roundness sensitivity``
      (``dbh.fit.roundness_sensitivity``): an oval or lobed stem seen over part of its
      circumference looks rounder or flatter than its mean; the same at every height, so voting
      does not average it either. Zero for a stem seen all around, 1.3 x out_of_roundness x DBH
      on a 180-degree arc, 4.1 x on a 90-degree arc.
    * ``map = sqrt(max(shell^2 - surface_noise_m^2, 0))`` (``MAP_ERROR_RATIO`` = 1): the shell
      thickness (median over sub-slices of ``dbh.fit.shell_thickness``, a robust residual scale)
      beyond what the sensor gives a well-registered stem is evidence of map error (a smeared or
      doubled stem); a surface displaced by delta moves the fitted diameter by about as much.
    """
    d = np.where(ok, diameters, np.nan)
    s = np.where(ok, sigmas, np.nan)
    k = ok.sum(axis=1)
    import warnings

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        dbh = np.nanmedian(d, axis=1) if voting == "V_median" else np.nanmean(d, axis=1)
        factor = MEDIAN_EFFICIENCY if voting == "V_median" else 1.0
        spread = np.where(k >= 2, np.nanstd(d, axis=1, ddof=1), 0.0)
        spread = np.nan_to_num(spread) * student_t_1sigma(k - 1)
        formal = np.sqrt(np.nanmean(s * s, axis=1))
        sigma = factor * np.sqrt((spread**2 + formal**2) / np.maximum(k, 1))
        if rms is not None and model_error_ratio > 0:
            systematic = model_error_ratio * np.nanmedian(np.where(ok, rms, np.nan), axis=1)
            sigma = np.sqrt(sigma**2 + np.nan_to_num(systematic) ** 2)
        if roundness is not None and out_of_roundness > 0:
            shape = out_of_roundness * dbh * np.nanmedian(np.where(ok, roundness, np.nan), axis=1)
            sigma = np.sqrt(sigma**2 + np.nan_to_num(shape) ** 2)
        if shell is not None and surface_noise_m is not None:
            thick = np.nanmedian(np.where(ok, shell, np.nan), axis=1)
            excess = np.sqrt(np.maximum(np.nan_to_num(thick) ** 2 - surface_noise_m**2, 0.0))
            sigma = np.sqrt(sigma**2 + (MAP_ERROR_RATIO * excess) ** 2)
    return np.where(k > 0, dbh, np.nan), np.where(k > 0, sigma, np.nan)


def student_t_1sigma(dof: np.ndarray) -> np.ndarray:
    """Student's t quantile at 84.13 % (the one-sigma point of a normal) for ``dof`` degrees of freedom; 1 where dof < 1."""
    from scipy.stats import t

    dof = np.asarray(dof)
    return np.where(dof >= 1, t.ppf(ONE_SIGMA_QUANTILE, np.maximum(dof, 1)), 1.0)


def fit_slices(
    slices: TreeSlices,
    config: DbhConfig,
    normals: np.ndarray | None = None,
    on_progress: ProgressCallback | None = None,
    element_budget: int = 600_000,
) -> list[TreeDbh]:
    """DBH of every tree in ``slices`` with the method and hyperparameters of ``config``.

    ``config.slice_thickness_m`` may be thinner than the selection's. Pass
    ``normals (K, 3)`` (from ``slices.normals(q)``) to reuse them across calls;
    they are computed when A_LLS or C_NLSN needs them.
    """
    T = len(slices)
    h = config.slice_thickness_m
    if h > slices.thickness_m + 1e-9:
        raise ValueError(f"slices were selected {slices.thickness_m} m thick, cannot fit {h} m")
    needs_normals = config.axis == "A_LLS" or config.cylinder == "C_NLSN"
    if needs_normals and normals is None:
        normals = slices.normals(config.q)
    dz = slices.points[:, 2] - slices.breast_z[slices.tree_index] if len(slices.points) else np.zeros(0)
    inside = np.abs(dz) <= h / 2.0
    pts, tidx, dz = slices.points[inside], slices.tree_index[inside], dz[inside]
    views = None if slices.viewpoints is None else slices.viewpoints[inside]
    wts = None if slices.weights is None else slices.weights[inside]
    nrm = normals[inside] if needs_normals else None
    n_points = np.bincount(tidx, minlength=T)
    continuous = None
    if config.continuity_filter and len(pts):
        n_layers = CONTINUITY_LAYERS
        layer = np.clip(np.floor((dz + h / 2.0) / h * n_layers).astype(np.int64), 0, n_layers - 1)
        continuous = vertical_continuity(pts, tidx, layer, n_layers) >= CONTINUITY_MIN
    C = config.n_cyls
    sub = np.clip(np.floor((dz + h / 2.0) / h * C).astype(np.int64), 0, C - 1)
    group = tidx * C + sub
    G = T * C
    group_counts = np.bincount(group, minlength=G)

    diameters = np.full(G, np.nan)
    sigmas = np.full(G, np.nan)
    rms = np.full(G, np.nan)
    axes = np.full((G, 3), np.nan)
    centers = np.full((G, 3), np.nan)
    shell = np.full(G, np.nan)
    roundness = np.full(G, np.nan)
    ok = np.zeros(G, bool)
    failed_chunk = np.zeros(G, bool)
    rng = np.random.default_rng(config.seed)

    fit_groups = np.nonzero(group_counts >= config.min_points_per_cylinder)[0]
    # batch sub-slices of similar size together so padding wastes little
    fit_groups = fit_groups[np.argsort(np.minimum(group_counts[fit_groups], config.max_points_per_cylinder), kind="stable")]
    order = np.argsort(group, kind="stable")
    starts = np.concatenate([[0], np.cumsum(group_counts)[:-1]])
    done = 0
    pos = 0
    while pos < len(fit_groups):
        width = min(int(group_counts[fit_groups[pos]]), config.max_points_per_cylinder)
        # grow the chunk while the padded size stays within the budget
        end = pos + 1
        while end < len(fit_groups):
            w = min(int(group_counts[fit_groups[end]]), config.max_points_per_cylinder)
            if (end + 1 - pos) * max(w, width) > element_budget:
                break
            width = max(width, w)
            end += 1
        chunk = fit_groups[pos:end]
        rows = np.concatenate([order[starts[g] : starts[g] + group_counts[g]] for g in chunk])
        local_group = np.repeat(np.arange(len(chunk)), group_counts[chunk])
        P, mask, index = pad_groups(pts[rows], local_group, len(chunk), config.max_points_per_cylinder, rng)
        score_mask = None
        if continuous is not None:
            score_mask = mask & continuous[rows][np.maximum(index, 0)]
        N = None
        if nrm is not None:
            N = np.where(mask[..., None], nrm[rows][np.maximum(index, 0)], 0.0)
        V = None
        if views is not None:
            V = np.where(mask[..., None], views[rows][np.maximum(index, 0)], P)
        W = None if wts is None else np.where(mask, wts[rows][np.maximum(index, 0)], 0.0)
        try:
            fit = fit_cylinder_batch(
                P,
                mask,
                N,
                axis_method=config.axis,
                cylinder_method=config.cylinder,
                circle_method=config.circle,
                eps=config.ransac_eps_m,
                ransac_iterations=config.ransac_iterations,
                nls_iterations=config.nls_iterations,
                normals_weight=config.normals_weight,
                min_points=config.min_points_per_cylinder,
                max_radius=config.max_dbh_m / 2.0,
                rng=rng,
                score_mask=score_mask,
                restart_from_normals=True,
                max_tilt_deg=config.max_tilt_deg,
                noise_correction=config.noise_correction,
                viewpoints=V,
                noise_sigma=config.range_noise_m,
                min_gap_deg=config.noise_min_gap_deg,
                weights=W,
            )
            too_tilted = fit.ok & (fit.axis[:, 2] < np.cos(np.radians(config.max_tilt_deg)))
            if too_tilted.any():
                fit = replace(fit, ok=fit.ok & ~too_tilted)
            _store(fit, chunk, diameters, sigmas, rms, axes, centers, ok)
            shell[chunk] = fit.shell
            roundness[chunk] = fit.roundness
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:  # one bad batch must not stop the run
            log.warning("a batch of %d sub-slices failed (%s); its trees are marked fit_failed", len(chunk), exc)
            failed_chunk[chunk] = True
        done += len(chunk)
        pos = end
        if on_progress is not None:
            on_progress(done, len(fit_groups))

    d2 = diameters.reshape(T, C)
    s2 = sigmas.reshape(T, C)
    ok2 = ok.reshape(T, C)
    dbh, dbh_sigma = _vote(d2, s2, ok2, config.voting, rms.reshape(T, C), config.model_error_ratio,
                           shell.reshape(T, C), config.surface_noise_m, roundness.reshape(T, C), config.out_of_roundness)
    need = max(1, int(np.ceil(config.min_cylinder_share * C - 1e-9)))
    results = []
    for t in range(T):
        rows_t = slice(t * C, (t + 1) * C)
        base = dict(tree_id=int(slices.tree_ids[t]), z_ground=float(slices.z_ground[t]), n_points=int(n_points[t]),
                    cylinder_diameters_m=tuple(d2[t].tolist()))
        cx, cy = (float(v) for v in slices.center_xy[t])

        def failed(status: str, reason: str) -> TreeDbh:
            return TreeDbh(x=cx, y=cy, dbh_m=np.nan, dbh_sigma_m=np.nan, status=status, reason=reason, **base)

        k = int(ok2[t].sum())
        if slices.status[t]:
            results.append(failed(slices.status[t], slices.reason[t]))
            continue
        if k == 0:
            if failed_chunk[rows_t].any():
                results.append(failed("fit_failed", "the batched fit raised; see the log"))
            elif group_counts[rows_t].max(initial=0) < config.min_points_per_cylinder:
                results.append(failed("too_few_points", f"{int(n_points[t])} slice points; every sub-slice has fewer "
                                                        f"than {config.min_points_per_cylinder}"))
            else:
                results.append(failed("fit_failed", "no sub-slice gave a plausible cylinder (RANSAC inliers or radius out of range)"))
            continue
        if k < need:
            results.append(failed("fit_failed", f"only {k} of {C} sub-slices gave a plausible cylinder (need {need})"))
            continue
        sel = ok2[t]
        good = d2[t][sel]
        if k == 2:
            spread = abs(good[0] - good[1]) / np.sqrt(2.0) / np.mean(good)
        else:
            spread = 1.4826 * np.median(np.abs(good - np.median(good))) / np.median(good) if k >= 3 else 0.0
        if spread > config.max_cylinder_spread:
            results.append(failed("fit_failed", f"the sub-slice cylinders disagree (robust spread {100 * spread:.0f} % of the diameter)"))
            continue
        cyl_axes = axes[rows_t][sel]
        cyl_centers = centers[rows_t][sel]
        ax = np.median(cyl_axes, axis=0)
        ax = ax / np.linalg.norm(ax)
        # each cylinder's axis where it crosses the breast-height plane
        at_bh = cyl_centers[:, :2] + cyl_axes[:, :2] * ((slices.breast_z[t] - cyl_centers[:, 2]) / cyl_axes[:, 2])[:, None]
        x, y = np.median(at_bh, axis=0)
        results.append(TreeDbh(x=float(x), y=float(y), dbh_m=float(dbh[t]), dbh_sigma_m=float(dbh_sigma[t]), status="ok",
                               axis=(float(ax[0]), float(ax[1]), float(ax[2])), rms_m=float(np.nanmedian(rms[rows_t][sel])), **base))
    if config.tape_correction:
        results = _tape_corrected(results, pts, tidx, wts, slices.breast_z, shell.reshape(T, C), ok2, config)
    return results


def _tape_corrected(results: list[TreeDbh], pts: np.ndarray, tidx: np.ndarray, wts: np.ndarray | None,
                    breast_z: np.ndarray, shell: np.ndarray, ok: np.ndarray, config: DbhConfig) -> list[TreeDbh]:
    """``results`` with every ok DBH raised by the tape's excess over the fitted circle (``dbh.bark``), all trees at once.

    ``extra`` gains ``bark_relief_m`` (the relief's standard deviation seen in the binned residuals, m, 0 when not
    positive), ``bark_relief_var_m2`` (its unclipped variance, m^2, NaN if not measured), ``bark_relief_noise_m4``
    (that estimate's variance, m^4), ``shell_m`` (the median
    sub-slice shell thickness, m) and ``tape_excess_m`` (the added diameter, m).
    """
    from dbh.bark import MAX_SHELL_RATIO, RELIEF_WINDOW_SHELLS, bark_relief, stand_tape_excess

    good = np.array([r.status == "ok" for r in results], bool)
    if not good.any():
        return results
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        tree_shell = np.nanmedian(np.where(ok, shell, np.nan), axis=1)
    radius = np.array([r.dbh_m / 2.0 if g else np.nan for r, g in zip(results, good)])
    # a smeared or doubled stem (map error) shows structure that is not bark: no correction
    radius = np.where(np.isfinite(tree_shell) & (tree_shell <= MAX_SHELL_RATIO * config.surface_noise_m), radius, np.nan)
    centers = np.array([[r.x, r.y, z] for r, z in zip(results, breast_z)], float).reshape(-1, 3)
    axes = np.array([r.axis for r in results], float).reshape(-1, 3)
    relief, noise, _ = bark_relief(pts, tidx, centers, axes, radius, RELIEF_WINDOW_SHELLS * tree_shell,
                                   np.random.default_rng(config.seed), weights=wts)
    excess = stand_tape_excess(relief, noise, radius, tree_shell, config.bark_visibility, good)
    out = []
    for t, r in enumerate(results):
        if not good[t]:
            out.append(r)
            continue
        extra = dict(r.extra, bark_relief_m=float(np.sqrt(max(np.nan_to_num(relief[t]), 0.0))), tape_excess_m=float(excess[t]),
                     bark_relief_var_m2=float(relief[t]), bark_relief_noise_m4=float(noise[t]), shell_m=float(tree_shell[t]))
        out.append(replace(r, dbh_m=float(r.dbh_m + excess[t]), extra=extra))
    return out


def _store(fit: CylinderBatch, chunk, diameters, sigmas, rms, axes, centers, ok) -> None:
    diameters[chunk] = 2.0 * fit.radius
    sigmas[chunk] = 2.0 * fit.radius_sigma
    rms[chunk] = fit.rms
    axes[chunk] = fit.axis
    centers[chunk] = fit.center
    ok[chunk] = fit.ok


def estimate_trees(
    points: np.ndarray,
    boxes: list[TreeBox],
    ground: GroundModel,
    config: DbhConfig | None = None,
    on_progress: ProgressCallback | None = None,
    viewpoints: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> list[TreeDbh]:
    """DBH of every box's tree in a map ``points (N, 3)`` over ``ground``; one result per box, in order.

    ``viewpoints (N, 3)``, optional: each point's sensor position (m), for the range-noise model of the fit.
    ``weights (N,)``, optional, > 0: each point's relative weight, e.g. the hit count of a thinned map's voxel
    (one point kept per 2 cm voxel over a thousand scans fills a stem's range-noise shell evenly, and its
    outer half holds more voxels than its inner half: unweighted, the cylinder sits outside the bark).
    """
    config = config or DbhConfig()
    slices = select_slices(points, boxes, ground, config, viewpoints=viewpoints, weights=weights)
    return fit_slices(slices, config, on_progress=on_progress)
