"""Small SE(3) helpers on plain numpy arrays, shared by sim, slam and dbh.

Conventions: a pose ``T_a_b`` is a 4x4 homogeneous matrix that maps points in
frame ``b`` into frame ``a``; quaternions are ROS-ordered ``(x, y, z, w)``;
angles are radians unless a name says ``_deg``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Build a 4x4 pose from a 3x3 rotation and a 3-vector translation (metres)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def se3_from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """Pose from a translation (metres) and roll, pitch, yaw (radians, extrinsic XYZ = ROS RPY)."""
    return se3(Rotation.from_euler("xyz", rpy).as_matrix(), np.asarray(xyz, float))


def se3_from_quat(xyz, quat_xyzw) -> np.ndarray:
    """Pose from a translation (metres) and a ROS-ordered quaternion (x, y, z, w)."""
    return se3(Rotation.from_quat(quat_xyzw).as_matrix(), np.asarray(xyz, float))


def quat_from_se3(T: np.ndarray) -> np.ndarray:
    """ROS-ordered quaternion(s) (x, y, z, w) of one pose (4,4) or many (N,4,4)."""
    return Rotation.from_matrix(np.asarray(T)[..., :3, :3]).as_quat()


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of one pose (4,4) or a stack of poses (N,4,4), without a general matrix inverse."""
    T = np.asarray(T, float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one pose (4,4) to points (N,3), or per-point poses (N,4,4) to points (N,3)."""
    T = np.asarray(T)
    if T.ndim == 2:
        return points @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses (M,4,4) at query times (s), by linear translation and slerp rotation.

    ``stamps`` (N,) must be increasing; queries outside are clamped to the ends.
    """
    from scipy.spatial.transform import Slerp

    stamps = np.asarray(stamps, float)
    poses = np.asarray(poses, float)
    query = np.clip(np.atleast_1d(np.asarray(query, float)), stamps[0], stamps[-1])
    rot = Slerp(stamps, Rotation.from_matrix(poses[:, :3, :3]))(query).as_matrix()
    trans = np.stack([np.interp(query, stamps, poses[:, i, 3]) for i in range(3)], axis=-1)
    out = np.zeros((len(query), 4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = trans
    out[:, 3, 3] = 1.0
    return out


def align_rigid(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid transform (4,4) that best maps points ``source`` (N,3) onto ``target`` (N,3).

    Least squares without scale (Umeyama 1991). Used to put a map, whose frame
    is the odometry frame at the start, into a ground-truth frame.
    """
    source = np.asarray(source, float)
    target = np.asarray(target, float)
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    cov = (target - mu_t).T @ (source - mu_s) / len(source)
    u, _, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    sign[2, 2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rotation = u @ sign @ vt
    return se3(rotation, mu_t - rotation @ mu_s)
