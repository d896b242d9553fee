"""Xsens MTi-30 class IMU: exact specific force and angular rate, plus white noise and bias random walks.

The true signals come from the trajectory's kinematics at the IMU's mount:
``accel = R_world_imu^T (a_world - g_world)`` (so a level IMU at rest reads
+9.81 m/s^2 on z, the ``ImuSample`` convention) and the angular velocity in
the IMU frame. Noise is discrete white noise (density x sqrt(rate)) and a bias
that starts at a random turn-on value and random-walks (density x sqrt(dt)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.config import ImuModel
from slam.types import ImuSample

GRAVITY_M_S2 = 9.80665
"""Standard gravity; the world z axis points up, gravity is (0, 0, -9.80665)."""


@dataclass
class ImuSeries:
    """All IMU samples of a run as arrays (times are run seconds, not ROS stamps)."""

    t: np.ndarray
    """Sample times (N,), seconds since the start of the run."""
    angular_velocity: np.ndarray
    """Measured angular rate (N,3), rad/s, IMU frame."""
    linear_acceleration: np.ndarray
    """Measured specific force (N,3), m/s^2, IMU frame."""
    gyro_bias: np.ndarray
    """True gyroscope bias (N,3), rad/s."""
    accel_bias: np.ndarray
    """True accelerometer bias (N,3), m/s^2."""
    poses: np.ndarray
    """True T_world_imu (N,4,4)."""
    velocity: np.ndarray
    """True world velocity of the IMU (N,3), m/s."""

    def sample(self, k: int, stamp_offset: float, frame_id: str = "imu_link") -> ImuSample:
        """The k-th reading as an ``ImuSample`` stamped ``stamp_offset + t[k]``."""
        return ImuSample(
            stamp=float(stamp_offset + self.t[k]),
            angular_velocity=self.angular_velocity[k].copy(),
            linear_acceleration=self.linear_acceleration[k].copy(),
            orientation_xyzw=None,
            frame_id=frame_id,
        )


def simulate_imu(trajectory, model: ImuModel, T_base_imu: np.ndarray, rng: np.random.Generator) -> ImuSeries:
    """Every IMU reading from t = 0 to the end of the trajectory (vectorised)."""
    dt = 1.0 / model.rate_hz
    t = np.arange(0.0, trajectory.duration + 0.5 * dt, dt)
    kin = trajectory.kinematics(t, T_base_imu)
    R = kin.poses[:, :3, :3]
    specific_world = kin.acceleration - np.array([0.0, 0.0, -GRAVITY_M_S2])
    true_accel = np.einsum("nji,nj->ni", R, specific_world)  # R^T f
    n = len(t)
    gyro_bias = model.gyro_bias_sigma * rng.standard_normal(3) + np.cumsum(
        model.gyro_bias_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    accel_bias = model.accel_bias_sigma * rng.standard_normal(3) + np.cumsum(
        model.accel_bias_random_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
    gyro = kin.angular_velocity + gyro_bias + model.gyro_noise_density * np.sqrt(model.rate_hz) * rng.standard_normal((n, 3))
    accel = true_accel + accel_bias + model.accel_noise_density * np.sqrt(model.rate_hz) * rng.standard_normal((n, 3))
    return ImuSeries(t, gyro, accel, gyro_bias, accel_bias, kin.poses, kin.velocity)
