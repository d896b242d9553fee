"""Husky-like skid-steer wheel odometry: forward speed and yaw rate, integrated in the plane.

Encoders overstate the distance when the wheels slip, and slip grows with the
terrain slope along the heading: ``v_meas = v (1 + slip_flat + slip_per_slope |slope|) + noise``.
The skid-steer yaw rate has a scale error (effective track width) and a
constant drift: ``w_meas = w (1 + scale_error) + drift + noise``. The pose is
dead-reckoned in 2D from the origin of the odometry frame (z = 0, roll = pitch = 0),
like the Husky's own wheel odometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sim.config import OdomModel
from slam.types import OdomSample


@dataclass
class OdomSeries:
    """All odometry readings of a run as arrays (times are run seconds)."""

    t: np.ndarray
    """Sample times (N,), seconds since the start of the run."""
    position: np.ndarray
    """Dead-reckoned base position in the odometry frame (N,3), metres."""
    yaw: np.ndarray
    """Dead-reckoned heading (N,), radians."""
    speed: np.ndarray
    """Measured forward speed (N,), m/s."""
    yaw_rate: np.ndarray
    """Measured yaw rate (N,), rad/s."""

    def sample(self, k: int, stamp_offset: float, frame_id: str = "odom", child_frame_id: str = "base_link") -> OdomSample:
        """The k-th reading as an ``OdomSample`` stamped ``stamp_offset + t[k]``."""
        return OdomSample(
            stamp=float(stamp_offset + self.t[k]),
            position=self.position[k].copy(),
            orientation_xyzw=Rotation.from_euler("z", self.yaw[k]).as_quat(),
            linear_velocity=np.array([self.speed[k], 0.0, 0.0]),
            angular_velocity=np.array([0.0, 0.0, self.yaw_rate[k]]),
            frame_id=frame_id,
            child_frame_id=child_frame_id,
        )


def simulate_odometry(trajectory, model: OdomModel, rng: np.random.Generator) -> OdomSeries:
    """Every odometry reading from t = 0 to the end of the trajectory (vectorised)."""
    dt = 1.0 / model.rate_hz
    t = np.arange(0.0, trajectory.duration + 0.5 * dt, dt)
    kin = trajectory.kinematics(t)
    R = kin.poses[:, :3, :3]
    v_body = np.einsum("nji,nj->ni", R, kin.velocity)
    forward = v_body[:, 0]
    horizontal = np.linalg.norm(kin.velocity[:, :2], axis=1)
    slope = np.abs(kin.velocity[:, 2]) / np.maximum(horizontal, 1e-6)
    slip = model.slip_flat + model.slip_per_slope * slope
    n = len(t)
    moving = np.abs(forward) > 1e-4  # a vehicle at rest reads zero: no noise from still wheels
    speed = np.where(moving, forward * (1 + slip) + model.speed_noise_m_s * rng.standard_normal(n), 0.0)
    yaw_rate_true = kin.angular_velocity[:, 2]
    yaw_rate = np.where(
        moving,
        yaw_rate_true * (1 + model.yaw_rate_scale_error) + model.yaw_drift_rad_s + model.yaw_rate_noise_rad_s * rng.standard_normal(n),
        0.0,
    )
    # dead reckoning: trapezoidal in yaw, midpoint heading for the position step
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (yaw_rate[1:] + yaw_rate[:-1]) * dt)])
    mid_yaw = 0.5 * (yaw[1:] + yaw[:-1])
    step = 0.5 * (speed[1:] + speed[:-1]) * dt
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([step * np.cos(mid_yaw), step * np.sin(mid_yaw)]), axis=0)])
    position = np.column_stack([xy, np.zeros(n)])
    return OdomSeries(t, position, yaw, speed, yaw_rate)
