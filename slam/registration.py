"""Scan-to-local-map registration (small_gicp GICP) with degeneracy and divergence checks.

Chosen over open3d point-to-plane by ``bench/frontend_registration.py``.
The information matrix handed to the factor graph is the GICP Hessian at
convergence, 6x6 in the pose tangent space with the ordering
``[rot_x, rot_y, rot_z, trans_x, trans_y, trans_z]`` and a right perturbation
``T * Exp(xi)``, the same as GTSAM's ``Pose3``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam.config import SlamConfig
from treeslam.geometry import invert_se3

#: Neighbours used to estimate each point's covariance.
NUM_NEIGHBORS = 10


@dataclass(frozen=True)
class Registration:
    """What one registration produced and whether to trust it."""

    T_world_base: np.ndarray
    """The registered pose (or the prediction when ``ok`` is False)."""
    information: np.ndarray | None
    """6x6 Hessian [rot, trans] at convergence; None when registration was rejected."""
    ok: bool
    reason: str
    """Empty when ok; otherwise why it was rejected (``no_overlap``, ``too_few_inliers``, ``jump``, ``degenerate``, ``diverged``)."""
    inlier_fraction: float
    iterations: int
    converged: bool = True
    """False when ICP stopped at ``max_iterations`` (the pose is kept when every other check passes)."""


def preprocess(points_base: np.ndarray, voxel: float, num_threads: int = 1):
    """Downsample (voxel, metres) and estimate covariances: a small_gicp PointCloud ready for GICP.

    The downsampling runs on one thread whatever ``num_threads`` says: small_gicp's parallel voxel grid gives each
    thread's share of a voxel its own point, so its output changed from run to run (a few millimetres of pose after
    a hundred scans). The covariances, one per point from its neighbours, are the same on any number of threads."""
    import small_gicp

    cloud = small_gicp.voxelgrid_sampling(np.asarray(points_base, np.float64), voxel, num_threads=1)
    tree = small_gicp.KdTree(cloud, num_threads=num_threads)
    small_gicp.estimate_covariances(cloud, tree, num_neighbors=NUM_NEIGHBORS, num_threads=num_threads)
    return cloud


def rotation_angle(T: np.ndarray) -> float:
    """Rotation angle (rad) of a pose."""
    return float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def register_scan(local_map, source, T_predicted: np.ndarray, config: SlamConfig, num_threads: int = 1,
                  max_jump_m: float | None = None) -> Registration:
    """Register a preprocessed scan (base frame) against the local map starting from the prediction.

    Rejections fall back to the prediction: too little overlap with the local map at the predicted pose
    (checked before ICP), fewer inliers than ``min_inlier_fraction``, non-finite results,
    a pose farther from the prediction than ``max_jump_*`` allows, or a Hessian whose condition number
    exceeds ``max_condition_number`` (a corridor, a wall: a direction ICP cannot observe).
    ``max_jump_m`` overrides ``max_jump_translation`` (metres) for a prediction known to be looser.
    """
    import small_gicp

    from treeslam.geometry import transform_points

    overlap = local_map.overlap(transform_points(np.asarray(T_predicted, float), np.asarray(source.points())[:, :3]))
    if overlap < config.min_inlier_fraction:
        return Registration(np.asarray(T_predicted, float), None, False, "no_overlap", overlap, 0)
    target, tree = local_map.target
    result = small_gicp.align(
        target,
        source,
        tree,
        np.asarray(T_predicted, float),
        registration_type="GICP",
        max_correspondence_distance=config.max_correspondence_distance,
        num_threads=num_threads,
        max_iterations=config.max_iterations,
    )
    n_source = max(source.size(), 1)
    inlier_fraction = float(result.num_inliers) / n_source
    T = np.asarray(result.T_target_source)
    H = np.asarray(result.H)
    H = 0.5 * (H + H.T)
    reason = ""
    if not np.all(np.isfinite(T)) or not np.all(np.isfinite(H)):
        reason = "diverged"
    elif inlier_fraction < config.min_inlier_fraction:
        reason = "too_few_inliers"
    else:
        delta = invert_se3(T_predicted) @ T
        max_jump = config.max_jump_translation if max_jump_m is None else max_jump_m
        if np.linalg.norm(delta[:3, 3]) > max_jump or np.degrees(rotation_angle(delta)) > config.max_jump_rotation_deg:
            reason = "jump"
        else:
            eig = np.linalg.eigvalsh(H)
            if eig[0] <= 0 or eig[-1] / eig[0] > config.max_condition_number:
                reason = "degenerate"
    if reason:
        return Registration(np.asarray(T_predicted, float), None, False, reason, inlier_fraction, int(result.iterations))
    return Registration(T, H, True, "", inlier_fraction, int(result.iterations), bool(result.converged))
