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
    Each point gets the pose of its ``TIME_BIN_S`` bin composed with the lidar extrinsic; the
    transform is applied as twelve gathered multiply-adds (float32), not a per-point matrix stack:
    per output coordinate, four 1-D gathers from the (12, bins) table into contiguous columns (a
    (N,12) row gather and strided (N,3) products took twice the time). Returns float32 (N,3).
    """
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    t0 = float(times.min())
    bins = np.floor((times - t0) / TIME_BIN_S).astype(np.int32)
    n_bins = int(bins.max()) + 1
    centers = t0 + (np.arange(n_bins) + 0.5) * TIME_BIN_S
    poses = interpolate_poses(grid, grid_poses, centers) @ T_base_lidar  # (bins, 4, 4): lidar at t -> base at ref
    M = np.ascontiguousarray(poses[:, :3, :].reshape(n_bins, 12).astype(np.float32).T)  # (12, bins): rows of [R | t]
    x, y, z = np.ascontiguousarray(np.asarray(points, np.float32).T)
    out = np.empty((len(x), 3), np.float32)
    for r in range(3):  # out[:, r] = R[r, 0] x + R[r, 1] y + R[r, 2] z + t[r], in that order (float32)
        column = out[:, r]
        np.multiply(M[4 * r].take(bins), x, out=column)
        column += M[4 * r + 1].take(bins) * y
        column += M[4 * r + 2].take(bins) * z
        column += M[4 * r + 3].take(bins)
    return out


def deskew_scan(points: np.ndarray, times: np.ndarray, stamp: float, motion: MotionPrior, T_base_lidar: np.ndarray) -> np.ndarray:
    """Deskew one sweep (lidar-frame points, times relative to ``stamp``) into the base frame at ``stamp``."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    absolute = stamp + times.astype(np.float64)
    if float(absolute.max() - absolute.min()) < TIME_BIN_S:
        return transform_points(T_base_lidar, points.astype(np.float64)).astype(np.float32)
    grid, poses = motion.relative_poses(stamp, absolute)
    return deskew_points(points, absolute, grid, poses, T_base_lidar)
