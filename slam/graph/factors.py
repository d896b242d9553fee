"""Factors of the treeslam graph: trunk landmarks, wheel odometry, ICP registration, landmark merges.

Trunk landmark representation (why a 2D point): a landmark ``L`` is the
trunk axis as a point in the world's horizontal plane (``gtsam.Point2``,
metres). Stems stand close to vertical, so every point of the axis has the
same world (x, y) within ``dz * tan(lean)``; the detector measures the axis at
a fixed height in the base frame each time, so a leaning stem gives a constant
offset, not an inconsistency. A 2-vector keeps the landmark state minimal
(a Point3 would have an unobservable height, a line 4 dof of which two only
matter); the radius does not couple with poses and is averaged outside the
graph, then DBH is measured on the rebuilt map.

The measurement is the axis point ``p_base`` (3-vector, base frame). The
error is the world-plane position of the measured point minus the landmark:

    e(X, L) = [R_X p_base + t_X]_xy - L

With GTSAM's right perturbation ``X exp(xi)``, ``xi = (omega, v)``:
``d/domega = -R [p]_x``, ``d/dv = R`` (rows x, y), and ``d/dL = -I``.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from slam.graph.noise import pose3_from_matrix


def skew(v: np.ndarray) -> np.ndarray:
    """The 3x3 cross-product matrix of a 3-vector."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def trunk_error(pose: gtsam.Pose3, landmark_xy: np.ndarray, point_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Error (2,) of a trunk observation and its Jacobians wrt the pose (2x6) and the landmark (2x2)."""
    R = pose.rotation().matrix()
    t = pose.translation()
    world = R @ point_base + t
    error = world[:2] - np.asarray(landmark_xy, float)
    J_pose = np.hstack([-R @ skew(point_base), R])[:2]
    J_landmark = -np.eye(2)
    return error, J_pose, J_landmark


def _trunk_error_function(point_base: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
    keys = this.keys()
    error, J_pose, J_landmark = trunk_error(values.atPose3(keys[0]), values.atPoint2(keys[1]), point_base)
    if jacobians is not None:
        jacobians[0] = J_pose
        jacobians[1] = J_landmark
    return error


def trunk_factor(pose_key: int, landmark_key: int, point_base: np.ndarray, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """A trunk landmark factor between a Pose3 ``pose_key`` and a Point2 ``landmark_key``.

    ``point_base`` (3,) metres: the measured trunk-axis point in the base frame.
    """
    point = np.asarray(point_base, float).reshape(3).copy()
    return gtsam.CustomFactor(noise, [pose_key, landmark_key], partial(_trunk_error_function, point))


def between_pose_factor(key_a: int, key_b: int, T_a_b: np.ndarray, noise: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPose3:
    """A relative-pose factor (wheel odometry, ICP step, fallback link) measuring ``T_a_b`` (4x4)."""
    return gtsam.BetweenFactorPose3(key_a, key_b, pose3_from_matrix(T_a_b), noise)


def landmark_merge_factor(key_keep: int, key_merged: int, noise: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPoint2:
    """Two landmark keys are the same trunk: their positions are equal (a loop-closing constraint)."""
    return gtsam.BetweenFactorPoint2(key_keep, key_merged, np.zeros(2), noise)
