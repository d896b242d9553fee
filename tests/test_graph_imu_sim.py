"""IMU preintegration against the simulator's IMU on a real site trajectory (terrain slopes included)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.imu import simulate_imu
from sim.run import Simulation, make_config
from slam.graph.config import GraphConfig
from slam.graph.imu import ImuBuffer, predict
from slam.graph.noise import NoiseModels
from slam.types import ImuSample


@pytest.fixture(scope="module")
def simulation():
    return Simulation(make_config(site="mature", trajectory="loop", duration_s=40.0, seed=2))


def _errors(simulation, imu, T_base_imu, t0, t1, bias):
    params = NoiseModels(GraphConfig()).imu_params(T_base_imu)
    buffer = ImuBuffer(params, max_gap_s=0.05)
    for k in range(len(imu.t)):
        buffer.add(ImuSample(float(imu.t[k]), imu.angular_velocity[k], imu.linear_acceleration[k]))
    pre = buffer.integrate(t0, t1, bias)
    assert pre.measurements is not None, pre.reason
    T0 = simulation.trajectory.poses(np.array([t0]))[0]
    v0 = simulation.trajectory.kinematics(np.array([t0])).velocity[0]
    pose, velocity = predict(pre.measurements, T0, v0, bias)
    T1 = simulation.trajectory.poses(np.array([t1]))[0]
    angle = np.linalg.norm(Rotation.from_matrix(pose[:3, :3].T @ T1[:3, :3]).as_rotvec())
    v1 = simulation.trajectory.kinematics(np.array([t1])).velocity[0]
    return np.linalg.norm(pose[:3, 3] - T1[:3, 3]), angle, np.linalg.norm(velocity - v1)


def test_noise_free_simulated_imu_preintegrates_to_the_true_motion(simulation):
    model = simulation.config.sim.imu.model_copy(update=dict(
        gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_random_walk=0.0, accel_bias_random_walk=0.0,
        gyro_bias_sigma=0.0, accel_bias_sigma=0.0))
    T_base_imu = simulation.config.sensors.imu.matrix()
    imu = simulate_imu(simulation.trajectory, model, T_base_imu, np.random.default_rng(0))
    dt_position, angle, dv = _errors(simulation, imu, T_base_imu, 10.0, 12.0, gtsam.imuBias.ConstantBias())
    assert dt_position < 0.01 and angle < np.radians(0.1) and dv < 0.02


def test_the_true_bias_removes_the_simulated_bias_drift(simulation):
    T_base_imu = simulation.config.sensors.imu.matrix()
    model = simulation.config.sim.imu.model_copy(update=dict(accel_bias_sigma=0.1, gyro_bias_sigma=0.005))
    imu = simulate_imu(simulation.trajectory, model, T_base_imu, np.random.default_rng(4))
    k = int(np.searchsorted(imu.t, 10.0))
    true_bias = gtsam.imuBias.ConstantBias(imu.accel_bias[k], imu.gyro_bias[k])
    biased = _errors(simulation, imu, T_base_imu, 10.0, 14.0, gtsam.imuBias.ConstantBias())
    corrected = _errors(simulation, imu, T_base_imu, 10.0, 14.0, true_bias)
    assert biased[0] > 0.2  # 0.1 m/s^2 over 4 s: ~0.8 m if uncorrected
    assert corrected[0] < 0.05 and corrected[1] < np.radians(0.2)


def test_the_lever_arm_is_moved_to_the_base_on_rolling_terrain():
    """Young site (30 % slope, rolling): noise-free IMU 0.2 m above the base, 1 s keyframe intervals.

    GTSAM's ``body_P_sensor`` leaves out the lever arm's angular-acceleration term (3-7 mm/s of base velocity
    error per second here); ``ImuBuffer`` moves the readings to the base itself.
    """
    simulation = Simulation(make_config(site="young", trajectory="loop", duration_s=40.0, seed=1))
    model = simulation.config.sim.imu.model_copy(update=dict(
        gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_random_walk=0.0, accel_bias_random_walk=0.0,
        gyro_bias_sigma=0.0, accel_bias_sigma=0.0))
    T_base_imu = simulation.config.sensors.imu.matrix()
    assert np.linalg.norm(T_base_imu[:3, 3]) > 0.1
    imu = simulate_imu(simulation.trajectory, model, T_base_imu, np.random.default_rng(0))
    errors = np.array([_errors(simulation, imu, T_base_imu, t0, t0 + 1.0, gtsam.imuBias.ConstantBias())
                       for t0 in np.arange(5.0, 35.0, 1.0)])
    position, angle, velocity = np.sqrt(np.mean(errors ** 2, axis=0))
    assert velocity < 0.002 and position < 0.0015 and angle < 1e-5
