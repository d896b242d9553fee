"""Trunk segmentation: from boxes (the paper's manual workflow) or detected automatically.

Automatic detection (``detect_trunks``) height-normalises the points with the
DTM, keeps a band (1.0 to 2.0 m above ground by default), finds connected
components of the band's 2D occupancy grid (a closing bridges the gaps of
sparse arcs), and fits one cylinder per component in a single batch (A_N +
RANSAC + Hyper + C_NLS, whose 3D consensus refresh follows leaning stems).
A component is a trunk when the fit is plausible: radius within limits,
residual small for its size, arc coverage wide enough, and inliers in most of
the band's sub-bands (vertical continuity; shrubs and branches fail it).
The SLAM back end calls it on every keyframe's local submap, so it is fully
vectorised. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbh.config import DbhConfig
from dbh.estimate import TreeBox
from dbh.fit import fit_cylinder_batch, orthonormal_frames, pad_groups
from dbh.ground import GroundModel, build_dtm
from treeslam.errors import InputError


DETECTION_RANSAC_ITERATIONS = 100
"""RANSAC hypotheses per trunk candidate in detection (at most the config's)."""
DETECTION_NLS_ITERATIONS = 8
"""Cylinder iterations per trunk candidate in detection (at most the config's)."""


@dataclass(frozen=True)
class TrunkDetection:
    """One detected trunk.

    ``center (3,)`` the point of the stem axis at breast height (world
    frame); ``axis (3,)`` its unit direction (z >= 0); ``radius_m`` and
    ``radius_sigma_m``; ``position_covariance (3, 3)`` of ``center`` (m^2,
    from the cylinder fit; its component along the axis is zero: the point is
    defined by the height); ``n_points`` the cylinder's inliers in the band;
    ``quality`` in [0, 1] (inlier share x arc coverage x residual margin);
    ``arc_deg`` the angular coverage; ``z_ground`` the DTM height under it.
    """

    center: np.ndarray
    axis: np.ndarray
    radius_m: float
    radius_sigma_m: float
    position_covariance: np.ndarray
    n_points: int
    quality: float
    arc_deg: float
    z_ground: float
    rms_m: float

    @property
    def dbh_m(self) -> float:
        return 2.0 * self.radius_m


def _components(xy: np.ndarray, cell: float) -> tuple[np.ndarray, int]:
    """Label (N,) of each 2D point's 8-connected occupancy component (after a 1-cell closing), and the count."""
    from scipy.ndimage import binary_closing, label

    origin = xy.min(axis=0) - 2 * cell
    ij = np.floor((xy - origin) / cell).astype(np.int64)
    shape = (int(ij[:, 1].max()) + 3, int(ij[:, 0].max()) + 3)
    grid = np.zeros(shape, bool)
    grid[ij[:, 1], ij[:, 0]] = True
    closed = binary_closing(grid, structure=np.ones((3, 3), bool)) | grid
    labels, count = label(closed, structure=np.ones((3, 3), int))
    return labels[ij[:, 1], ij[:, 0]] - 1, int(count)


def detect_trunks(
    points: np.ndarray,
    ground: GroundModel | None = None,
    config: DbhConfig | None = None,
    height_normalized: bool = False,
) -> list[TrunkDetection]:
    """Trunks in ``points (N, 3)`` (a map or a keyframe's local submap, any frame with z up).

    ``ground`` is built from the points when not given (or taken flat at 0
    with ``height_normalized``). Returns detections sorted by decreasing
    quality. Raises ``InputError`` on an empty cloud.
    """
    config = config or DbhConfig()
    seg = config.segment
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected points of shape (N, 3), got {points.shape}")
    if len(points) == 0:
        raise InputError("cannot detect trunks in an empty point cloud")
    if ground is None:
        ground = GroundModel.flat_ground(0.0) if height_normalized else build_dtm(points, config.ground)
    hag = ground.height_above_ground(points)
    in_band = (hag >= seg.band_min_m) & (hag <= seg.band_max_m)
    band = points[in_band]
    band_hag = hag[in_band]
    if len(band) < seg.min_points:
        return []
    labels, count = _components(band[:, :2], seg.cluster_cell_m)
    sizes = np.bincount(labels, minlength=count)
    # drop components too small to be a trunk, and those far wider than the largest trunk
    ext_min = np.full((count, 2), np.inf)
    ext_max = np.full((count, 2), -np.inf)
    np.minimum.at(ext_min, labels, band[:, :2])
    np.maximum.at(ext_max, labels, band[:, :2])
    extent = np.max(ext_max - ext_min, axis=1)
    keep_component = (sizes >= seg.min_points) & (extent >= seg.min_radius_m) & (extent <= 4 * seg.max_radius_m + 1.0)
    kept = np.nonzero(keep_component)[0]
    if len(kept) == 0:
        return []
    remap = np.full(count, -1)
    remap[kept] = np.arange(len(kept))
    group = remap[labels]
    sel = group >= 0
    rng = np.random.default_rng(config.seed)
    P, mask, index = pad_groups(band[sel], group[sel], len(kept), seg.max_points, rng)
    H = np.where(mask, band_hag[sel][np.maximum(index, 0)], np.nan)
    # detection needs a trunk's position, axis and radius, not the final DBH (estimate_trees refits with
    # every point), so it works on thinned candidates with fewer hypotheses and iterations
    common = dict(circle_method=config.circle, eps=config.ransac_eps_m,
                  ransac_iterations=min(config.ransac_iterations, DETECTION_RANSAC_ITERATIONS),
                  min_points=min(seg.min_points, seg.max_points), max_radius=seg.max_radius_m, rng=rng)
    # stage 1: a vertical circle per component rejects most shrubs and branches cheaply
    circle = fit_cylinder_batch(P, mask, None, axis_method="A_N", cylinder_method="none", **common)
    pre = circle.ok & (circle.radius >= 0.8 * seg.min_radius_m) & (circle.n_used >= seg.min_points)
    if not pre.any():
        return []
    P, mask, H = P[pre], mask[pre], H[pre]
    # stage 2: a full cylinder (tilt included) on the survivors
    fit = fit_cylinder_batch(P, mask, None, axis_method="A_N", cylinder_method="C_NLS",
                             nls_iterations=min(config.nls_iterations, DETECTION_NLS_ITERATIONS), **common)
    inliers = fit.inliers
    n_in = inliers.sum(axis=1)
    n_all = mask.sum(axis=1)

    # arc coverage: occupied 10-degree sectors of the inliers around the axis
    w = P - np.nan_to_num(fit.center)[:, None, :]
    e1, e2 = orthonormal_frames(np.nan_to_num(fit.axis) + np.array([0, 0, 1e-12]))
    angle = np.arctan2(np.einsum("bmi,bi->bm", w, e2), np.einsum("bmi,bi->bm", w, e1))
    sector = np.clip(((angle + np.pi) / (2 * np.pi) * 36).astype(np.int64), 0, 35)
    B = len(P)
    occupied = np.zeros((B, 36), bool)
    rows = np.broadcast_to(np.arange(B)[:, None], sector.shape)
    occupied[rows[inliers], sector[inliers]] = True
    arc_deg = occupied.sum(axis=1) * 10.0

    # vertical continuity: inliers in most sub-bands of the band
    nb = seg.n_sub_bands
    sub = np.clip(((np.nan_to_num(H) - seg.band_min_m) / (seg.band_max_m - seg.band_min_m) * nb).astype(np.int64), 0, nb - 1)
    sub = np.where(inliers, sub, 0)
    filled = np.zeros((B, nb), bool)
    filled[rows[inliers], sub[inliers]] = True
    continuity = filled.sum(axis=1) / nb
    need = max(1, int(np.ceil(0.75 * nb)))

    with np.errstate(invalid="ignore", divide="ignore"):
        residual_ratio = fit.rms / fit.radius
    plausible = (
        fit.ok
        & (fit.radius >= seg.min_radius_m)
        & (fit.radius <= seg.max_radius_m)
        & (residual_ratio <= seg.max_residual_ratio)
        & (arc_deg >= seg.min_arc_deg)
        & (filled.sum(axis=1) >= need)
        & (n_in >= seg.min_points)
    )
    idx = np.nonzero(plausible)[0]
    if len(idx) == 0:
        return []
    # the axis point at breast height: move along the axis from the fitted centre
    centres = fit.center[idx]
    axes = fit.axis[idx]
    z_ground = ground.height_at(centres[:, :2])
    target_z = z_ground + config.breast_height_m
    along = (target_z - centres[:, 2]) / axes[:, 2]
    at_bh = centres + along[:, None] * axes
    z_ground = ground.height_at(at_bh[:, :2])
    sub_fit = type(fit)(fit.axis[idx], fit.center[idx], fit.radius[idx], fit.rms[idx], fit.radius_sigma[idx],
                        fit.n_used[idx], fit.ok[idx], fit.covariance[idx], None)
    pos_cov = sub_fit.position_covariance(along)
    quality = (n_in[idx] / np.maximum(n_all[idx], 1)) * np.minimum(arc_deg[idx] / 180.0, 1.0) * np.clip(
        1.0 - residual_ratio[idx] / seg.max_residual_ratio, 0.0, 1.0
    ) * continuity[idx]
    detections = [
        TrunkDetection(
            center=at_bh[k],
            axis=axes[k],
            radius_m=float(fit.radius[i]),
            radius_sigma_m=float(fit.radius_sigma[i]),
            position_covariance=pos_cov[k],
            n_points=int(n_in[i]),
            quality=float(quality[k]),
            arc_deg=float(arc_deg[i]),
            z_ground=float(z_ground[k]),
            rms_m=float(fit.rms[i]),
        )
        for k, i in enumerate(idx)
    ]
    detections = _suppress_duplicates(detections)
    return sorted(detections, key=lambda d: -d.quality)


def _suppress_duplicates(detections: list[TrunkDetection]) -> list[TrunkDetection]:
    """Keep the better of two detections whose axes at breast height are closer than the larger radius."""
    if len(detections) < 2:
        return detections
    from scipy.spatial import cKDTree

    xy = np.array([d.center[:2] for d in detections])
    radius = np.array([d.radius_m for d in detections])
    quality = np.array([d.quality for d in detections])
    pairs = cKDTree(xy).query_pairs(float(radius.max()) * 1.0 + 1e-9, output_type="ndarray")
    drop = np.zeros(len(detections), bool)
    if len(pairs):
        dist = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
        close = dist < np.maximum(radius[pairs[:, 0]], radius[pairs[:, 1]])
        for a, b in pairs[close]:
            drop[b if quality[a] >= quality[b] else a] = True
    return [d for d, gone in zip(detections, drop) if not gone]


def boxes_from_detections(detections: list[TrunkDetection], margin_m: float = 0.15, first_id: int = 1) -> list[TreeBox]:
    """Boxes around detected trunks for ``estimate_trees``: the axis at breast height +/- (radius + margin + lean).

    The box spans 1 m below the ground to 4 m above it; ids are assigned in order from ``first_id``.
    """
    boxes = []
    for k, d in enumerate(detections):
        tilt = np.hypot(d.axis[0], d.axis[1]) / max(d.axis[2], 1e-6)
        half = d.radius_m + margin_m + 0.5 * tilt
        cx, cy = d.center[0], d.center[1]
        boxes.append(TreeBox(first_id + k, cx - half, cy - half, d.z_ground - 1.0, cx + half, cy + half, d.z_ground + 4.0))
    return boxes
