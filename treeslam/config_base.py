"""Config building blocks shared by every section: the strict base model and sensor setup."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class Extrinsic(StrictModel):
    """Pose of a sensor in the vehicle's base frame."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Sensor origin in the base frame, metres."""
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Roll, pitch, yaw of the sensor in the base frame, degrees."""

    def matrix(self) -> np.ndarray:
        """``T_base_sensor`` as a 4x4 matrix."""
        from treeslam.geometry import se3_from_xyz_rpy

        return se3_from_xyz_rpy(self.xyz, np.radians(self.rpy_deg))


class Topics(StrictModel):
    """ROS topic names of the three sensor streams."""

    lidar: str = "/velodyne_points"
    imu: str = "/imu/data"
    odom: str = "/odometry/wheel"


class SensorConfig(StrictModel):
    """Topics, frames and extrinsics shared by the simulator, the bag reader and the service."""

    topics: Topics = Topics()
    base_frame: str = "base_link"
    lidar_frame: str = "velodyne"
    imu_frame: str = "imu_link"
    lidar: Extrinsic = Extrinsic(xyz=(0.0, 0.0, 0.9))
    """Lidar in the base frame (a Husky with a mast: 0.9 m above the base)."""
    imu: Extrinsic = Extrinsic(xyz=(0.0, 0.0, 0.2))
    """IMU in the base frame."""
    use_tf_static: bool = True
    """Take extrinsics from a bag's /tf_static when it has them (they override the two above)."""
