"""Deskewing: move every point of a sweep to the pose at the scan's stamp.

A point measured at ``stamp + tau`` sits in the lidar frame of that instant;
with the motion prior's base poses ``T_ref_tau`` (base at ``tau`` in the base at
the stamp) it is mapped by ``T_ref_tau @ T_base_lidar``. Point times are
quantised to ``TIME_BIN_S`` so only a few hundred poses are interpolated per
sweep; the points themselves are transformed in one vectorised gather.
"""

from __future__ import annotations

import numpy as np

from slam.motion import MotionPrior
from treeslam.geometry import interpolate_poses, transform_points

#: Point-time quantisation (s): 0.5 ms moves a point by < 1 mm at 1 m/s and < 3 mm at 10 m range and 1 rad/s.
TIME_BIN_S = 0.0005


def deskew_points(points: np.ndarray, times: np.ndarray, grid: np.ndarray, grid_poses: np.ndarray, T_base_lidar: np.ndarray) -> np.ndarray:
    """Lidar-frame points (N,3) with times (N,) (absolute s, inside ``grid``) -> base frame at the reference time.

    ``grid`` (K,) and ``grid_poses`` (K,4,4) are base poses relative to the reference base frame.
    Returns float32 (N,3).
    """
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    in_base = transform_points(T_base_lidar, points.astype(np.float64))
    t0 = float(times.min())
    bins = np.floor((times - t0) / TIME_BIN_S).astype(np.int64)
    n_bins = int(bins.max()) + 1
    centers = t0 + (np.arange(n_bins) + 0.5) * TIME_BIN_S
    used = np.unique(bins)
    poses = np.zeros((n_bins, 4, 4))
    poses[used] = interpolate_poses(grid, grid_poses, centers[used])
    return transform_points(poses[bins], in_base).astype(np.float32)


def deskew_scan(points: np.ndarray, times: np.ndarray, stamp: float, motion: MotionPrior, T_base_lidar: np.ndarray) -> np.ndarray:
    """Deskew one sweep (lidar-frame points, times relative to ``stamp``) into the base frame at ``stamp``."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    absolute = stamp + times.astype(np.float64)
    if float(absolute.max() - absolute.min()) < TIME_BIN_S:
        return transform_points(T_base_lidar, points.astype(np.float64)).astype(np.float32)
    grid, poses = motion.relative_poses(stamp, absolute)
    return deskew_points(points, absolute, grid, poses, T_base_lidar)
