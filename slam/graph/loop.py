"""Loop closure from trees: match the trunk constellation seen now against the old landmark map.

RANSAC over trunk pairs: a pair of current trunks and a pair of old trunks
with the same separation (and compatible radii) give a 2D rigid transform
(yaw + translation); every hypothesis is scored by how many current trunks
land on an old trunk of a compatible radius. A match is accepted only when it
has enough inliers, a small residual, a plausible correction, and clearly
beats every *distinct* hypothesis: in a regular plantation, shifting by one
row explains the trunks almost as well, and such an ambiguous match is
refused rather than guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from slam.graph.config import LoopConfig


@dataclass(frozen=True)
class LoopMatch:
    """A verified constellation match: ``old = R(yaw) @ current + translation``."""

    yaw: float
    translation: np.ndarray
    pairs: list[tuple[int, int]] = field(default_factory=list)
    """(index into current, index into old) of the inliers."""
    rms_m: float = 0.0
    runner_up_inliers: int = 0


@dataclass(frozen=True)
class LoopAttempt:
    """The outcome of one attempt: a match, or the reason there is none."""

    match: LoopMatch | None
    reason: str = ""
    """``too_few_trunks``, ``no_hypothesis``, ``too_few_inliers``, ``residual_too_large``, ``ambiguous``,
    ``correction_too_large``; empty when matched."""
    n_inliers: int = 0


def rotation_2d(yaw: np.ndarray) -> np.ndarray:
    """(…,2,2) rotation matrices of yaw angles (rad)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def fit_rigid_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares yaw (rad) and translation (m) with ``dst ~ R src + t`` (Kabsch in 2D)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    yaw = float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))
    return yaw, mu_d - rotation_2d(yaw) @ mu_s


def _pairs(xy: np.ndarray, min_length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    i, j = np.triu_indices(len(xy), 1)
    length = np.linalg.norm(xy[j] - xy[i], axis=1)
    keep = length > min_length
    return i[keep], j[keep], length[keep]


def match_constellation(current_xy: np.ndarray, current_radius: np.ndarray, old_xy: np.ndarray, old_radius: np.ndarray,
                        config: LoopConfig, radius_tolerance_m: float, rng: np.random.Generator,
                        anchor_xy: np.ndarray | None = None) -> LoopAttempt:
    """Find the rigid transform taking current trunks (N,2) onto old trunks (M,2), or say why not.

    ``anchor_xy`` (the vehicle's position) is where the correction magnitude is
    measured; the centroid of the current trunks otherwise.
    """
    n, m = len(current_xy), len(old_xy)
    if n < config.min_inliers or m < config.min_inliers:
        return LoopAttempt(None, "too_few_trunks")
    tol = config.inlier_tolerance_m
    ci, cj, clen = _pairs(current_xy, 4 * tol)
    oi, oj, olen = _pairs(old_xy, 4 * tol)
    if len(clen) == 0 or len(olen) == 0:
        return LoopAttempt(None, "too_few_trunks")
    pick = rng.choice(len(clen), size=min(len(clen), config.ransac_iterations), replace=False)
    order = np.argsort(olen)
    olen_sorted = olen[order]
    lo = np.searchsorted(olen_sorted, clen[pick] - tol)
    hi = np.searchsorted(olen_sorted, clen[pick] + tol)
    counts = hi - lo
    if counts.sum() == 0:
        return LoopAttempt(None, "no_hypothesis")
    # expand (current pair, old pair) hypotheses, both orientations of the old pair
    cur = np.repeat(pick, counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    old = order[np.repeat(lo, counts) + offsets]
    max_hyp = 20 * config.ransac_iterations
    if len(cur) > max_hyp:
        sub = rng.choice(len(cur), size=max_hyp, replace=False)
        cur, old = cur[sub], old[sub]
    src_a = np.r_[ci[cur], ci[cur]]
    src_b = np.r_[cj[cur], cj[cur]]
    dst_a = np.r_[oi[old], oj[old]]
    dst_b = np.r_[oj[old], oi[old]]
    radius_ok = (np.abs(current_radius[src_a] - old_radius[dst_a]) <= radius_tolerance_m) & (
        np.abs(current_radius[src_b] - old_radius[dst_b]) <= radius_tolerance_m)
    src_a, src_b, dst_a, dst_b = src_a[radius_ok], src_b[radius_ok], dst_a[radius_ok], dst_b[radius_ok]
    if len(src_a) == 0:
        return LoopAttempt(None, "no_hypothesis")
    vs = current_xy[src_b] - current_xy[src_a]
    vd = old_xy[dst_b] - old_xy[dst_a]
    yaw = np.arctan2(vd[:, 1], vd[:, 0]) - np.arctan2(vs[:, 1], vs[:, 0])
    R = rotation_2d(yaw)
    mid_s = 0.5 * (current_xy[src_a] + current_xy[src_b])
    mid_d = 0.5 * (old_xy[dst_a] + old_xy[dst_b])
    t = mid_d - np.einsum("hij,hj->hi", R, mid_s)
    anchor = current_xy.mean(0) if anchor_xy is None else np.asarray(anchor_xy, float)
    shift = np.einsum("hij,j->hi", R, anchor) + t - anchor  # where the anchor goes
    plausible = np.linalg.norm(shift, axis=1) <= config.max_correction_m
    if not plausible.any():
        return LoopAttempt(None, "correction_too_large")
    R, t, shift = R[plausible], t[plausible], shift[plausible]
    moved = np.einsum("hij,nj->hni", R, current_xy) + t[:, None, :]  # (H, N, 2)
    tree = cKDTree(old_xy)
    dist, idx = tree.query(moved.reshape(-1, 2))
    dist, idx = dist.reshape(moved.shape[:2]), idx.reshape(moved.shape[:2])
    inlier = (dist < tol) & (np.abs(current_radius[None, :] - old_radius[idx]) <= radius_tolerance_m)
    score = inlier.sum(1)
    best = int(np.argmax(score - 1e-3 * np.where(inlier, dist, 0).sum(1)))
    best_inliers = int(score[best])
    # the best distinct hypothesis: one that moves the anchor elsewhere
    distinct = np.linalg.norm(shift - shift[best], axis=1) > 2 * tol
    runner_up = int(score[distinct].max()) if distinct.any() else 0
    if best_inliers < config.min_inliers:
        return LoopAttempt(None, "too_few_inliers", best_inliers)
    if runner_up * config.ambiguity_ratio > best_inliers:
        return LoopAttempt(None, "ambiguous", best_inliers)
    # refine on the inliers, then re-collect them
    src = current_xy[inlier[best]]
    dst = old_xy[idx[best][inlier[best]]]
    yaw_ref, t_ref = fit_rigid_2d(src, dst)
    moved_ref = current_xy @ rotation_2d(yaw_ref).T + t_ref
    d_ref, i_ref = tree.query(moved_ref)
    ok = (d_ref < tol) & (np.abs(current_radius - old_radius[i_ref]) <= radius_tolerance_m)
    # one old trunk takes at most one current trunk (the closest)
    pairs: dict[int, tuple[float, int]] = {}
    for c in np.flatnonzero(ok):
        o = int(i_ref[c])
        if o not in pairs or d_ref[c] < pairs[o][0]:
            pairs[o] = (float(d_ref[c]), int(c))
    matched = sorted((c, o) for o, (_, c) in pairs.items())
    if len(matched) < config.min_inliers:
        return LoopAttempt(None, "too_few_inliers", len(matched))
    rms = float(np.sqrt(np.mean([pairs[o][0] ** 2 for _, o in matched])))
    if rms > config.max_rms_m:
        return LoopAttempt(None, "residual_too_large", len(matched))
    return LoopAttempt(LoopMatch(yaw_ref, t_ref, matched, rms, runner_up), "", len(matched))
