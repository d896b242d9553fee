"""IMU preintegration against a synthetic constant-turn motion with a lever-armed, rotated IMU."""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from slam.graph.config import GraphConfig
from slam.graph.imu import ImuBuffer, predict
from slam.graph.noise import NoiseModels
from slam.types import ImuSample
from treeslam.geometry import se3, se3_from_xyz_rpy

GRAVITY = 9.81
SPEED = 1.2  # m/s
YAW_RATE = 0.25  # rad/s
CLIMB = 0.1  # m/s, the vehicle climbs a ramp while turning
T_BASE_IMU = se3_from_xyz_rpy([0.3, -0.1, 0.2], np.radians([180.0, 0.0, 90.0]))  # upside-down, turned IMU


def base_pose(t: float) -> np.ndarray:
    """Base frame in the world: a helix (circle of radius SPEED/YAW_RATE, climbing)."""
    radius = SPEED / YAW_RATE
    yaw = YAW_RATE * t
    return se3(Rotation.from_euler("z", yaw).as_matrix(),
               [radius * np.sin(yaw), radius * (1 - np.cos(yaw)), CLIMB * t])


def base_velocity(t: float) -> np.ndarray:
    yaw = YAW_RATE * t
    return np.array([SPEED * np.cos(yaw), SPEED * np.sin(yaw), CLIMB])


def imu_reading(t: float, h: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Exact gyro (rad/s) and specific force (m/s^2) in the IMU frame at time t."""
    T_world_imu = base_pose(t) @ T_BASE_IMU
    R = T_world_imu[:3, :3]
    omega_world = np.array([0.0, 0.0, YAW_RATE])
    position = lambda s: (base_pose(s) @ T_BASE_IMU)[:3, 3]
    accel_world = (position(t + h) - 2 * position(t) + position(t - h)) / h**2
    return R.T @ omega_world, R.T @ (accel_world + np.array([0.0, 0.0, GRAVITY]))


def _buffer(rate_hz: float, t_end: float, gap: tuple[float, float] | None = None) -> ImuBuffer:
    params = NoiseModels(GraphConfig()).imu_params(T_BASE_IMU)
    buffer = ImuBuffer(params, max_gap_s=GraphConfig().imu.max_gap_s)
    for t in np.arange(0.0, t_end + 1e-9, 1.0 / rate_hz):
        if gap and gap[0] < t < gap[1]:
            continue
        gyro, accel = imu_reading(t)
        buffer.add(ImuSample(stamp=float(t), angular_velocity=gyro, linear_acceleration=accel))
    return buffer


def test_preintegration_predicts_the_constant_turn_pose_and_velocity():
    buffer = _buffer(400.0, 3.0)
    t0, t1 = 0.5, 2.5
    result = buffer.integrate(t0, t1, gtsam.imuBias.ConstantBias())
    assert result.measurements is not None and result.reason == ""
    pose, velocity = predict(result.measurements, base_pose(t0), base_velocity(t0), gtsam.imuBias.ConstantBias())
    truth = base_pose(t1)
    # 2 s at 1.2 m/s on a 4.8 m radius: zero-order hold at 400 Hz leaves ~mm
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.01
    angle = np.linalg.norm(Rotation.from_matrix(pose[:3, :3].T @ truth[:3, :3]).as_rotvec())
    assert angle < np.radians(0.1)
    assert np.linalg.norm(velocity - base_velocity(t1)) < 0.01


def test_wrong_extrinsic_sign_gives_a_wrong_prediction():
    """The extrinsic matters: an IMU mounted upside down but declared upright predicts nonsense."""
    buffer = _buffer(400.0, 3.0)
    buffer.params = NoiseModels(GraphConfig()).imu_params(np.eye(4))
    result = buffer.integrate(0.5, 2.5, gtsam.imuBias.ConstantBias())
    pose, _ = predict(result.measurements, base_pose(0.5), base_velocity(0.5), gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(pose[:3, 3] - base_pose(2.5)[:3, 3]) > 1.0


def test_an_imu_gap_is_reported_and_the_buffer_recovers():
    buffer = _buffer(200.0, 4.0, gap=(1.0, 1.5))
    gap = buffer.integrate(0.5, 2.0, gtsam.imuBias.ConstantBias())
    assert gap.measurements is None and gap.reason == "imu_gap"
    after = buffer.integrate(2.0, 3.5, gtsam.imuBias.ConstantBias())
    assert after.measurements is not None
    pose, _ = predict(after.measurements, base_pose(2.0), base_velocity(2.0), gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(pose[:3, 3] - base_pose(3.5)[:3, 3]) < 0.01


def test_no_samples_and_bad_samples():
    params = NoiseModels(GraphConfig()).imu_params(np.eye(4))
    buffer = ImuBuffer(params, max_gap_s=0.1)
    assert buffer.integrate(0.0, 1.0, gtsam.imuBias.ConstantBias()).reason == "no_imu"
    assert buffer.add(ImuSample(1.0, np.zeros(3), np.array([0, 0, 9.81])))
    assert not buffer.add(ImuSample(0.5, np.zeros(3), np.array([0, 0, 9.81])))  # out of order
    assert not buffer.add(ImuSample(2.0, np.array([np.nan, 0, 0]), np.array([0, 0, 9.81])))
    assert buffer.out_of_order == 2
