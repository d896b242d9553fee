"""How much of the front end's relative pitch error the gyro lets into a keyframe step: the IMU factor's covariance.

One keyframe step of the constant-turn drive of ``test_graph_imu`` (exact readings, the IMU upside down and lever-armed),
an IMU factor and an ICP between factor whose relative rotation is 1 mrad off in pitch. Linear fusion gives the known
answer: the fused step is off by ``e * s_imu^2 / (s_imu^2 + s_icp^2)``, the two sigmas being the factors' own pitch
sigmas, so the graph must weigh the preintegrated rotation by ``imu.gyro_noise_density`` as the preintegration's
covariance says. The front end's relative pitch errors (0.44 mrad rms per keyframe step on the simulated maple loop)
pass into the graph's attitude by that fraction (docs/slam-graph.md, "Young site: the keyframe's common shift is the
deskew's wheel slip", paragraph "The gyro's weight").
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from slam.graph.config import GraphConfig
from slam.graph.imu import imu_factor
from slam.graph.noise import NoiseModels
from test_graph_imu import T_BASE_IMU, _buffer, base_pose, base_velocity
from treeslam.geometry import se3

T0, T1 = 0.5, 1.6  # s: a keyframe step of 1.1 s, 1.3 m at 1.2 m/s
PITCH_ERROR = 1e-3  # rad, the front end's relative pitch error
FOREST_INFORMATION = np.diag([5e7, 5e7, 3e6, 2.5e4, 2.5e4, 1e4])  # a forest scan's registration (slam.graph.synthetic)


def _fused_pitch_error(config: GraphConfig) -> tuple[float, float]:
    """(the fused step's pitch error, linear fusion's prediction), radians."""
    noise = NoiseModels(config)
    buffer = _buffer(400.0, 3.0)
    buffer.params = noise.imu_params(T_BASE_IMU)
    pim = buffer.integrate(T0, T1, gtsam.imuBias.ConstantBias()).measurements
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(base_pose(T0)), tight))
    graph.add(gtsam.PriorFactorVector(V(0), base_velocity(T0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), tight))  # the bias known
    graph.add(imu_factor(X(0), V(0), X(1), V(1), B(0), B(1), pim))
    rel = np.linalg.inv(base_pose(T0)) @ base_pose(T1) @ se3(Rotation.from_rotvec([0.0, PITCH_ERROR, 0.0]).as_matrix(), np.zeros(3))
    icp = noise.icp_between(FOREST_INFORMATION)
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(rel), icp))
    values.insert(X(0), gtsam.Pose3(base_pose(T0)))
    values.insert(V(0), base_velocity(T0))
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    values.insert(X(1), gtsam.Pose3(base_pose(T1)))
    values.insert(V(1), base_velocity(T1))
    values.insert(B(1), gtsam.imuBias.ConstantBias())
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    error = gtsam.Rot3.Logmap(gtsam.Rot3(base_pose(T1)[:3, :3].T @ result.atPose3(X(1)).rotation().matrix()))
    var_imu = pim.preintMeasCov()[1, 1]  # rotation first, in the body frame at T0 (the pitch axis: y)
    var_icp = np.linalg.inv(icp.information())[1, 1]  # Pose3 tangent: rotation first
    return float(error[1]), PITCH_ERROR * var_imu / (var_imu + var_icp)


def test_the_gyro_weight_passes_the_fused_share_of_the_front_ends_relative_pitch():
    """Measured: 5e-4 rad/s/sqrt(Hz) passes 6.2 % of the front end's pitch error on (fusion predicts 6.3 %), the default
    2e-3 50.5 % (51.3 %): a wrong covariance (a unit or an axis mixed up) would miss the prediction by far more than 5 %."""
    icp_tilt = {"icp_min_sigma_tilt_rad": 2e-3}  # the ICP factor's pitch floor these shares were measured with
    tight = GraphConfig.model_validate({"imu": {"gyro_noise_density": 5e-4}, **icp_tilt})
    error, predicted = _fused_pitch_error(tight)
    assert abs(error - predicted) < 0.05 * predicted
    assert 0.0 < error < 0.1 * PITCH_ERROR
    error_gyro_default, predicted_gyro_default = _fused_pitch_error(GraphConfig.model_validate(icp_tilt))
    assert GraphConfig().imu.gyro_noise_density == 2e-3
    assert abs(error_gyro_default - predicted_gyro_default) < 0.05 * predicted_gyro_default
    assert error_gyro_default > 0.4 * PITCH_ERROR
    # the shipped ICP tilt floor (0.25 mrad) trusts the front end's pitch: fusion still predicts the share
    error_default, predicted_default = _fused_pitch_error(GraphConfig())
    assert abs(error_default - predicted_default) < 0.05 * predicted_default
    assert error_default > error_gyro_default
