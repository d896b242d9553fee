"""Factors of the treeslam graph: trunk landmarks, wheel odometry, ICP registration (with a scale), landmark merges.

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


def line_of_sight(point_base: np.ndarray) -> np.ndarray:
    """Horizontal unit vector (3,) from the base origin towards a trunk-axis point (base frame)."""
    u = np.r_[np.asarray(point_base, float)[:2], 0.0]
    n = np.linalg.norm(u)
    return u / n if n > 1e-9 else u


def _trunk_range_bias_error_function(point_base: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                                     jacobians) -> np.ndarray:
    """The trunk error with the axis moved by a range bias ``b`` (1-vector, m) along the line of sight."""
    keys = this.keys()
    u = line_of_sight(point_base)
    bias = float(values.atVector(keys[2])[0])
    error, J_pose, J_landmark = trunk_error(values.atPose3(keys[0]), values.atPoint2(keys[1]), point_base + bias * u)
    if jacobians is not None:
        jacobians[0], jacobians[1] = J_pose, J_landmark
        jacobians[2] = (J_pose[:, 3:] @ u).reshape(2, 1)  # d/db of [R (p + b u) + t]_xy
    return error


def trunk_factor(pose_key: int, landmark_key: int, point_base: np.ndarray, noise: gtsam.noiseModel.Base,
                 range_bias_key: int | None = None) -> gtsam.CustomFactor:
    """A trunk landmark factor between a Pose3 ``pose_key`` and a Point2 ``landmark_key``.

    ``point_base`` (3,) metres: the measured trunk-axis point in the base frame. With ``range_bias_key``
    (a 1-vector, m) the axis is moved by that bias along the line of sight: a circle fitted to the one
    side a keyframe sees comes out too small and its axis too close (0.7 cm on the simulated mature loop),
    which shrinks the trajectory between the sightings from ahead and from behind; the graph estimates it.
    """
    point = np.asarray(point_base, float).reshape(3).copy()
    if range_bias_key is None:
        return gtsam.CustomFactor(noise, [pose_key, landmark_key], partial(_trunk_error_function, point))
    return gtsam.CustomFactor(noise, [pose_key, landmark_key, range_bias_key], partial(_trunk_range_bias_error_function, point))


def between_pose_factor(key_a: int, key_b: int, T_a_b: np.ndarray, noise: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPose3:
    """A relative-pose factor (wheel odometry, ICP step, fallback link) measuring ``T_a_b`` (4x4)."""
    return gtsam.BetweenFactorPose3(key_a, key_b, pose3_from_matrix(T_a_b), noise)


def scaled_between_error(pose_a: gtsam.Pose3, pose_b: gtsam.Pose3, scale: float, T_a_b: np.ndarray,
                         origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Error (6,) of a relative pose ``T_a_b`` (4x4) whose translation is scaled by ``scale`` about ``origin``
    (3-vector, m; zero by default), and its Jacobians wrt pose a (6x6), pose b (6x6) and the scale (6x1).

    ``e = Log(M(s)^-1 X_a^-1 X_b)`` with ``M(s) = (R, o + s (t - o))``: a between factor that learns a scale error
    of the measurement (scan-to-map ICP under-estimates translation, see docs/slam-graph.md). A non-zero origin
    serves the front end's absolute poses (``X_a`` its drifting map frame), scaled about the position where the
    scale entered the graph so that the scaled measurements continue the unscaled ones.
    """
    R = np.asarray(T_a_b, float)[:3, :3]
    o = np.zeros(3) if origin is None else np.asarray(origin, float).reshape(3)
    t = np.asarray(T_a_b, float)[:3, 3] - o
    measured = gtsam.Pose3(gtsam.Rot3(R), o + scale * t)
    H_a, H_b = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    relative = pose_a.between(pose_b, H_a, H_b)
    H_m, H_rel = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    delta = measured.between(relative, H_m, H_rel)
    H_log = np.zeros((6, 6), order="F")
    error = gtsam.Pose3.Logmap(delta, H_log)
    d_measured_d_scale = np.r_[np.zeros(3), R.T @ t]  # M(s + ds) = M(s) Exp([0, R^T t ds])
    return error, H_log @ H_rel @ H_a, H_log @ H_rel @ H_b, (H_log @ H_m @ d_measured_d_scale).reshape(6, 1)


def _scaled_between_error_function(T_a_b: np.ndarray, origin: np.ndarray | None, this: gtsam.CustomFactor,
                                   values: gtsam.Values, jacobians) -> np.ndarray:
    keys = this.keys()
    error, J_a, J_b, J_s = scaled_between_error(values.atPose3(keys[0]), values.atPose3(keys[1]),
                                                float(values.atVector(keys[2])[0]), T_a_b, origin)
    if jacobians is not None:
        jacobians[0], jacobians[1], jacobians[2] = J_a, J_b, J_s
    return error


def scaled_between_factor(key_a: int, key_b: int, scale_key: int, T_a_b: np.ndarray,
                          noise: gtsam.noiseModel.Base, origin: np.ndarray | None = None) -> gtsam.CustomFactor:
    """A relative-pose factor measuring ``T_a_b`` (4x4) with its translation times the scalar (1-vector) ``scale_key``
    (about ``origin``, 3-vector m, when given)."""
    o = None if origin is None else np.asarray(origin, float).reshape(3).copy()
    return gtsam.CustomFactor(noise, [key_a, key_b, scale_key],
                              partial(_scaled_between_error_function, np.asarray(T_a_b, float).copy(), o))


def landmark_merge_factor(key_keep: int, key_merged: int, noise: gtsam.noiseModel.Base) -> gtsam.BetweenFactorPoint2:
    """Two landmark keys are the same trunk: their positions are equal (a loop-closing constraint)."""
    return gtsam.BetweenFactorPoint2(key_keep, key_merged, np.zeros(2), noise)
