"""Trunk landmark and scaled ICP factors: analytic Jacobians against numerical differentiation, and their errors."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam.graph.factors import trunk_error, trunk_factor


def _random_pose(rng) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.3, 3)), rng.normal(0, 5, 3))


def _numerical_jacobians(pose, landmark, point, eps=1e-6):
    J_pose = np.zeros((2, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        plus = trunk_error(pose.retract(d), landmark, point)[0]
        minus = trunk_error(pose.retract(-d), landmark, point)[0]
        J_pose[:, i] = (plus - minus) / (2 * eps)
    J_landmark = np.zeros((2, 2))
    for i in range(2):
        d = np.zeros(2)
        d[i] = eps
        J_landmark[:, i] = (trunk_error(pose, landmark + d, point)[0] - trunk_error(pose, landmark - d, point)[0]) / (2 * eps)
    return J_pose, J_landmark


@pytest.mark.parametrize("trial", range(10))
def test_trunk_factor_jacobians_match_central_differences(rng, trial):
    for _ in range(trial + 1):
        pose = _random_pose(rng)
    landmark = rng.normal(0, 5, 2)
    point = rng.normal(0, 4, 3)
    _, J_pose, J_landmark = trunk_error(pose, landmark, point)
    num_pose, num_landmark = _numerical_jacobians(pose, landmark, point)
    np.testing.assert_allclose(J_pose, num_pose, atol=1e-6)
    np.testing.assert_allclose(J_landmark, num_landmark, atol=1e-8)


def test_custom_factor_linearisation_matches_central_differences(rng):
    pose = _random_pose(rng)
    landmark = np.array([3.0, -2.0])
    point = np.array([4.0, 1.0, 0.4])
    factor = trunk_factor(X(0), L(0), point, gtsam.noiseModel.Unit.Create(2))
    values = gtsam.Values()
    values.insert(X(0), pose)
    values.insert(L(0), landmark)
    A = factor.linearize(values).jacobian()[0]
    num_pose, num_landmark = _numerical_jacobians(pose, landmark, point)
    # unit noise: the whitened Jacobian is the Jacobian, keys in order X then L
    np.testing.assert_allclose(A[:, :6], num_pose, atol=1e-6)
    np.testing.assert_allclose(A[:, 6:8], num_landmark, atol=1e-8)


def test_trunk_error_is_zero_for_a_consistent_observation_and_grows_with_offset():
    pose = gtsam.Pose3(gtsam.Rot3.Yaw(np.pi / 2), np.array([1.0, 2.0, 0.3]))
    # a trunk 5 m ahead of a vehicle facing +y stands at (1, 7)
    point = np.array([5.0, 0.0, 1.0])
    np.testing.assert_allclose(trunk_error(pose, np.array([1.0, 7.0]), point)[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(trunk_error(pose, np.array([1.2, 7.0]), point)[0], [-0.2, 0.0], atol=1e-12)


def test_a_landmark_is_recovered_from_three_poses():
    truth = np.array([4.0, 3.0])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.05)
    for i in range(3):
        pose = gtsam.Pose3(gtsam.Rot3.Yaw(0.3 * i), np.array([i, 0.0, 0.0]))
        graph.add(gtsam.PriorFactorPose3(X(i), pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        point = pose.transformTo(np.r_[truth, 1.3])
        graph.add(trunk_factor(X(i), L(0), point, noise))
        values.insert(X(i), pose)
    values.insert(L(0), np.array([0.0, 0.0]))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    np.testing.assert_allclose(result.atPoint2(L(0)), truth, atol=1e-6)


def _numerical_factor_jacobian(factor, values, eps=1e-6) -> np.ndarray:
    """Central differences of ``factor.unwhitenedError`` over its keys (Pose3 ``x`` by right retraction,
    Point2 ``l`` and 1-vectors additively)."""
    columns = []
    for key in factor.keys():
        kind = chr(gtsam.Symbol(key).chr())
        value = values.atPose3(key) if kind == "x" else values.atPoint2(key) if kind == "l" else values.atVector(key)
        for i in range(6 if kind == "x" else len(value)):
            d = np.zeros(6 if kind == "x" else len(value))
            d[i] = eps
            errors = []
            for sign in (1.0, -1.0):
                moved = gtsam.Values(values)
                moved.update(key, value.retract(sign * d) if kind == "x" else value + sign * d)
                errors.append(factor.unwhitenedError(moved))
            columns.append((errors[0] - errors[1]) / (2 * eps))
    return np.column_stack(columns)


@pytest.mark.parametrize("trial", range(5))
def test_scaled_icp_and_range_bias_trunk_factors_match_central_differences(rng, trial):
    from gtsam.symbol_shorthand import D, S

    from slam.graph.factors import scaled_between_factor

    for _ in range(trial + 1):
        a, b, rel = _random_pose(rng), _random_pose(rng), _random_pose(rng)
    values = gtsam.Values()
    values.insert(X(0), a)
    values.insert(X(1), b)
    values.insert(S(0), np.array([1.0 + rng.normal(0, 0.01)]))
    values.insert(L(0), rng.normal(0, 5, 2))
    values.insert(D(0), np.array([rng.normal(0, 0.02)]))
    unit6, unit2 = gtsam.noiseModel.Unit.Create(6), gtsam.noiseModel.Unit.Create(2)
    origin = rng.normal(0, 10, 3)
    for factor in (scaled_between_factor(X(0), X(1), S(0), rel.matrix(), unit6),
                   scaled_between_factor(X(0), X(1), S(0), rel.matrix(), unit6, origin=origin),
                   trunk_factor(X(0), L(0), rng.normal(0, 4, 3), unit2, range_bias_key=D(0))):
        np.testing.assert_allclose(factor.linearize(values).jacobian()[0], _numerical_factor_jacobian(factor, values), atol=1e-6)
    # at scale 1 the scaled factor is gtsam's BetweenFactorPose3
    values.update(S(0), np.ones(1))
    plain = gtsam.BetweenFactorPose3(X(0), X(1), rel, unit6)
    np.testing.assert_allclose(scaled_between_factor(X(0), X(1), S(0), rel.matrix(), unit6).unwhitenedError(values),
                               plain.unwhitenedError(values), atol=1e-10)


def test_scaling_about_an_origin_continues_the_unscaled_measurement_there(rng):
    """A front-end pose at the scale's origin is measured the same at any scale; elsewhere the offset scales."""
    from gtsam.symbol_shorthand import S

    from slam.graph.factors import scaled_between_factor

    Z, T = _random_pose(rng), _random_pose(rng)
    unit6 = gtsam.noiseModel.Unit.Create(6)
    values = gtsam.Values()
    values.insert(X(0), Z)
    values.insert(X(1), Z.compose(T))
    values.insert(S(0), np.array([1.01]))
    at_origin = scaled_between_factor(X(0), X(1), S(0), T.matrix(), unit6, origin=T.translation())
    np.testing.assert_allclose(at_origin.unwhitenedError(values), np.zeros(6), atol=1e-12)
    shifted = T.matrix().copy()
    shifted[:3, 3] += np.array([0.0, 0.0, 10.0])  # a pose 10 m above the origin, measured at scale 1.01
    values.update(X(1), Z.compose(gtsam.Pose3(gtsam.Rot3(T.rotation().matrix()), T.translation() + [0, 0, 10.1])))
    factor = scaled_between_factor(X(0), X(1), S(0), shifted, unit6, origin=T.translation())
    np.testing.assert_allclose(factor.unwhitenedError(values), np.zeros(6), atol=1e-9)


def test_the_front_ends_drift_noise_holds_at_the_vehicle_not_at_the_map_origin(rng):
    """Z(k-1)^-1 Z(k) perturbed by a rotation at the vehicle, 20 m from the origin, whitens to its own size."""
    from slam.graph.config import GraphConfig
    from slam.graph.noise import NoiseModels

    config = GraphConfig()
    T_front = gtsam.Pose3(gtsam.Rot3.Yaw(0.7), np.array([20.0, -5.0, 1.0])).matrix()
    noise = NoiseModels(config).icp_drift(1.0, T_front)
    sigma_rad = config.icp_drift_sigma_rad_per_sqrt_m
    xi_vehicle = np.r_[0.0, 0.0, sigma_rad, 0.0, 0.0, 0.0]  # one sigma of yaw at the vehicle
    # the same motion seen from the map origin: Z' = Z T Exp(xi) T^-1
    delta = gtsam.Pose3(T_front).compose(gtsam.Pose3.Expmap(xi_vehicle)).compose(gtsam.Pose3(T_front).inverse())
    whitened = noise.whiten(gtsam.Pose3.Logmap(delta))
    assert np.linalg.norm(whitened) == pytest.approx(1.0, rel=1e-6)
    # a diagonal model at the origin would have taken the 6 cm swing of the vehicle for a 12-sigma drift
    origin_diag = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sigma_rad), np.full(3, config.icp_drift_sigma_m_per_sqrt_m)])
    assert np.linalg.norm(origin_diag.whiten(gtsam.Pose3.Logmap(delta))) > 10.0
