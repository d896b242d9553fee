"""Vehicle paths and the terrain-following trajectory of the simulated Husky.

A path is a closed, smooth curve in the ground plane (a periodic cubic spline
through a Gaussian-smoothed polyline, so curvature is continuous). The vehicle
drives it at a cruise speed with smooth cosine ramps from and to rest; its
height and its roll and pitch follow the smooth part of the terrain. Poses are
analytic functions of time; velocities, accelerations and angular velocities
come from central differences of those functions (step 1 ms, error O(h^2)).

Time ``t`` here is seconds since the start of the run (0 .. duration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from treeslam.errors import ConfigError

BASE_HEIGHT_M = 0.15
"""Height of the base frame above the terrain (Husky axle height), metres."""
RAMP_S = 2.0
"""Time to accelerate from rest to cruise speed (and to stop at the end), seconds."""
SMOOTHING_SIGMA_M = 1.5
"""Gaussian smoothing of the waypoint polyline along its length, metres (rounds the corners)."""
DIFF_STEP_S = 1e-3
"""Central-difference step for velocities, accelerations and angular velocities, seconds."""


def path_inset_m(width: float, height: float) -> float:
    """Distance of the loop from the site's edges, metres: trees grow on both sides of the trail."""
    return float(np.clip(0.1 * min(width, height), 3.0, 6.0))


def _waypoints(kind: str, width: float, height: float) -> np.ndarray:
    m = path_inset_m(width, height)
    a, b, c, d = (m, m), (width - m, m), (width - m, height - m), (m, height - m)
    bottom_mid, top_mid = (width / 2, m), (width / 2, height - m)
    if kind == "loop":
        seq = [bottom_mid, b, c, d, a, bottom_mid]
    elif kind == "exhaustive":
        # right half, down the middle, left half, down the middle again: the loop plus two crossings
        seq = [bottom_mid, b, c, top_mid, bottom_mid, a, d, top_mid, bottom_mid]
    else:
        raise ConfigError(f"unknown trajectory {kind!r}; choose loop or exhaustive")
    return np.asarray(seq, float)


def path_polyline(kind: str, width: float, height: float, spacing_m: float = 0.25) -> np.ndarray:
    """Closed smooth path (N,2) metres, points ``spacing_m`` apart, first point not repeated at the end."""
    way = _waypoints(kind, width, height)
    fine = 0.05
    seg = np.diff(way, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    pieces = [way[i] + np.outer(np.arange(0, seg_len[i], fine) / seg_len[i], seg[i]) for i in range(len(seg))]
    dense = np.concatenate(pieces)
    dense = gaussian_filter1d(dense, SMOOTHING_SIGMA_M / fine, axis=0, mode="wrap")
    closed = np.vstack([dense, dense[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    n = max(int(round(s[-1] / spacing_m)), 8)
    s_new = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(s_new, s, closed[:, 0]), np.interp(s_new, s, closed[:, 1])])


class Path2D:
    """A closed path as a periodic cubic spline of arc length (C2: continuous curvature)."""

    def __init__(self, polyline: np.ndarray):
        closed = np.vstack([polyline, polyline[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        self.length = float(s[-1])
        """Length of one lap, metres."""
        self.spline = CubicSpline(s, closed, bc_type="periodic")
        self.tangent_spline = self.spline.derivative()

    def point(self, s: np.ndarray) -> np.ndarray:
        """Positions (N,2) at arc lengths ``s`` (metres, wrapped around the loop)."""
        return self.spline(np.mod(s, self.length))

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """Unit tangents (N,2) at arc lengths ``s``."""
        d = self.tangent_spline(np.mod(s, self.length))
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


@dataclass
class Kinematics:
    """A sensor's motion at sample times: world-frame pose, velocity, acceleration and body angular rate."""

    poses: np.ndarray
    """T_world_sensor (N,4,4)."""
    velocity: np.ndarray
    """Velocity of the sensor origin in the world frame (N,3), m/s."""
    acceleration: np.ndarray
    """Acceleration of the sensor origin in the world frame (N,3), m/s^2."""
    angular_velocity: np.ndarray
    """Angular velocity in the sensor frame (N,3), rad/s."""


class Trajectory:
    """The vehicle's base frame in the world as an analytic function of time (s since the start)."""

    def __init__(self, path: Path2D, terrain, speed_m_s: float, duration_s: float | None = None):
        if speed_m_s <= 0:
            raise ConfigError(f"speed must be > 0 m/s, got {speed_m_s}")
        self.path = path
        self.terrain = terrain
        self.speed = float(speed_m_s)
        self.duration = float(duration_s) if duration_s is not None else path.length / self.speed + RAMP_S
        """Length of the run, seconds (default: exactly one lap, ramps included)."""
        if self.duration <= 0:
            raise ConfigError(f"duration must be > 0 s, got {self.duration}")
        self.ramp = min(RAMP_S, self.duration / 2)

    def distance(self, t: np.ndarray) -> np.ndarray:
        """Distance driven (m) at times ``t`` (s): rest, cosine ramp up, cruise, cosine ramp down, rest."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        v, T, D = self.speed, self.ramp, self.duration
        total = v * (D - T)
        up = 0.5 * v * (t - T / np.pi * np.sin(np.pi * t / T))
        cruise = 0.5 * v * T + v * (t - T)
        u = D - t
        down = total - 0.5 * v * (u - T / np.pi * np.sin(np.pi * u / T))
        return np.where(t < T, up, np.where(t > D - T, down, cruise))

    def poses(self, t: np.ndarray) -> np.ndarray:
        """T_world_base (N,4,4) at times ``t`` (s): on the path, on the smooth terrain, aligned with its normal."""
        s = self.distance(np.atleast_1d(t))
        xy = self.path.point(s)
        tangent = self.path.tangent(s)
        z, grad = self.terrain.smooth_height_and_gradient(xy[:, 0], xy[:, 1])
        normal = np.column_stack([-grad[:, 0], -grad[:, 1], np.ones(len(s))])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        heading = np.column_stack([tangent, np.zeros(len(s))])
        x_axis = heading - np.sum(heading * normal, axis=1, keepdims=True) * normal
        x_axis /= np.linalg.norm(x_axis, axis=1, keepdims=True)
        y_axis = np.cross(normal, x_axis)
        T = np.zeros((len(s), 4, 4))
        T[:, :3, 0], T[:, :3, 1], T[:, :3, 2] = x_axis, y_axis, normal
        T[:, :2, 3] = xy
        T[:, 2, 3] = z + BASE_HEIGHT_M
        T[:, 3, 3] = 1.0
        return T

    def sensor_poses(self, t: np.ndarray, T_base_sensor: np.ndarray | None = None) -> np.ndarray:
        """T_world_sensor (N,4,4) at times ``t`` for a sensor mounted at ``T_base_sensor``."""
        T = self.poses(t)
        return T if T_base_sensor is None else T @ T_base_sensor

    def kinematics(self, t: np.ndarray, T_base_sensor: np.ndarray | None = None) -> Kinematics:
        """Pose, velocity, acceleration (world) and angular velocity (sensor frame) of a mounted sensor."""
        t = np.atleast_1d(np.asarray(t, float))
        h = DIFF_STEP_S
        before = self.sensor_poses(t - h, T_base_sensor)
        now = self.sensor_poses(t, T_base_sensor)
        after = self.sensor_poses(t + h, T_base_sensor)
        p0, p1, p2 = before[:, :3, 3], now[:, :3, 3], after[:, :3, 3]
        velocity = (p2 - p0) / (2 * h)
        acceleration = (p2 - 2 * p1 + p0) / (h * h)
        relative = np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3])
        omega = Rotation.from_matrix(relative).as_rotvec() / (2 * h)
        return Kinematics(now, velocity, acceleration, omega)
