"""Plain typed sensor messages: what every transport (bag, Zenoh) decodes into.

Frames: a Scan is in the lidar frame, an ImuSample in the IMU frame, an
OdomSample gives the base frame in the odometry frame. Times are seconds
(ROS time as a float), lengths metres, angles radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, slots=True)
class Scan:
    """One lidar sweep with per-point times.

    ``points`` (N,3) float32 metres in the lidar frame, finite rows only;
    ``times`` (N,) float32 seconds relative to ``stamp`` (may be negative when
    the driver stamps the end of the sweep); ``intensity`` (N,) float32 and
    ``ring`` (N,) uint16 may be empty arrays when the cloud lacks them.
    ``stamp`` is the scan's reference time: deskewing moves every point to it,
    and the pose reported for the scan is the pose at ``stamp``.
    """

    stamp: float
    points: np.ndarray
    times: np.ndarray
    intensity: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    ring: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint16))
    frame_id: str = "velodyne"

    def __len__(self) -> int:
        return len(self.points)

    @property
    def t_start(self) -> float:
        """Absolute time (s) of the earliest point."""
        return self.stamp + float(self.times.min()) if len(self.times) else self.stamp

    @property
    def t_end(self) -> float:
        """Absolute time (s) of the latest point."""
        return self.stamp + float(self.times.max()) if len(self.times) else self.stamp


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading in the IMU frame.

    ``angular_velocity`` (3,) rad/s; ``linear_acceleration`` (3,) m/s^2 is the
    specific force, so a level IMU at rest reads about (0, 0, +9.81);
    ``orientation_xyzw`` is the driver's attitude estimate when it gives one.
    """

    stamp: float
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray
    orientation_xyzw: np.ndarray | None = None
    frame_id: str = "imu_link"


@dataclass(frozen=True, slots=True)
class OdomSample:
    """One wheel-odometry reading: the base frame in the odometry frame.

    ``position`` (3,) metres and ``orientation_xyzw`` (4,) in the odometry
    frame; ``linear_velocity`` (3,) m/s and ``angular_velocity`` (3,) rad/s in
    the base frame (ROS nav_msgs/Odometry twist convention).
    """

    stamp: float
    position: np.ndarray
    orientation_xyzw: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    frame_id: str = "odom"
    child_frame_id: str = "base_link"


@dataclass(frozen=True, slots=True)
class TreeRecord:
    """One tree as the pipeline currently knows it: what the service publishes and trees.csv lists.

    ``x, y`` metres in the map frame at breast height, ``z_ground`` metres
    (terrain under the stem), ``dbh_m`` and ``dbh_sigma_m`` metres, ``status``
    one of ``ok, too_few_points, fit_failed, outside_map, tentative``;
    ``n_observations`` how many scans/keyframes saw it; ``updated_at`` the
    stamp (s) of the scan that last changed it. ``tree_id`` is stable for the
    life of a map (across service restarts too).
    """

    tree_id: int
    x: float
    y: float
    z_ground: float
    dbh_m: float
    dbh_sigma_m: float
    status: str
    n_observations: int = 0
    updated_at: float = 0.0
