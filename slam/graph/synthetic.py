"""Synthetic back-end scenarios: a ring of trunks, a loop drive, a drifting front end, ideal sensors.

Used by the back end's tests and ``bench/graph_perf.py`` to exercise the graph
without ray casting: the trunk detector reads the true trunks around the true
pose, the front end's poses drift by a yaw bias and a scale error, wheel
odometry drifts differently, the IMU is exact up to an optional bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from slam.frame import Frame
from slam.graph.landmarks import TrunkDetection
from slam.types import ImuSample, OdomSample
from treeslam.geometry import invert_se3, quat_from_se3, se3

GRAVITY = 9.81
LIDAR_ONLY = {"use_imu": False, "use_wheel": False}
"""``GraphConfig`` keywords for a graph of ICP and trunk factors only (the scenarios' IMU and wheels left out)."""


@dataclass
class Scenario:
    """Ground truth and sensor streams of one synthetic drive."""

    stamps: np.ndarray  # (N,) frame stamps, s
    truth: np.ndarray  # (N,4,4) true base poses
    front: np.ndarray  # (N,4,4) drifting front-end poses
    trunks_xy: np.ndarray  # (M,2) true trunk axes, m
    trunks_radius: np.ndarray  # (M,) m
    odom: list[OdomSample]
    imu: list[ImuSample]
    detection_range_m: float
    detection_noise_m: float
    seed: int

    def detector(self, wrong_every: int = 0, wrong_offset_m: float = 1.5, range_bias_m: float = 0.0,
                 radius_noise_m: float = 0.0):
        """A trunk detector that sees the true trunks near the true pose at a frame stamp (with noise).

        ``wrong_every > 0`` makes every n-th call add one phantom trunk ``wrong_offset_m`` beside a real one
        (injected wrong associations). ``range_bias_m > 0`` reports every radius that much too small and the
        axis that much too close along the line of sight, as a circle fitted to the one visible side does;
        ``radius_noise_m > 0`` adds a random error of that sigma to each sighting in the same way (radius and range
        together).
        """
        rng = np.random.default_rng(self.seed + 1)
        calls = {"n": 0}

        def detect(cloud_base: np.ndarray, stamp: float) -> list[TrunkDetection]:
            i = int(np.argmin(np.abs(self.stamps - stamp)))
            T = self.truth[i]
            local = (self.trunks_xy - T[:2, 3]) @ T[:2, :2]  # world -> base (planar drive)
            near = np.flatnonzero(np.linalg.norm(local, axis=1) < self.detection_range_m)
            out = []
            for j in near:
                short = range_bias_m + (rng.normal(0, radius_noise_m) if radius_noise_m else 0.0)
                xy = local[j] * (1.0 - short / np.linalg.norm(local[j])) + rng.normal(0, self.detection_noise_m, 2)
                out.append(TrunkDetection(np.array([xy[0], xy[1], 0.4]),
                                          float(self.trunks_radius[j] - short + rng.normal(0, 0.003)),
                                          np.eye(2) * self.detection_noise_m**2, height_above_ground=1.3))
            calls["n"] += 1
            if wrong_every and calls["n"] % wrong_every == 0 and out:
                fake = out[0]
                out.append(TrunkDetection(fake.point_base + np.array([wrong_offset_m, 0.0, 0.0]), fake.radius,
                                          fake.covariance_xy, 1.3))
            return out

        return detect

    def frames(self, information: np.ndarray | None = None, fail_every: int = 0) -> list[Frame]:
        """Front-end frames; ``fail_every > 0`` marks every n-th frame as an odometry fallback (no information)."""
        # like small_gicp on a forest scan: roll and pitch very well constrained, yaw well, translation less
        info = np.diag([5e7, 5e7, 3e6, 2.5e4, 2.5e4, 1e4]) if information is None else information
        out = []
        for i, (t, T) in enumerate(zip(self.stamps, self.front)):
            failed = fail_every and i % fail_every == fail_every - 1
            rel = np.eye(4) if i == 0 else invert_se3(self.front[i - 1]) @ T
            # the detector reads the truth; it only needs a non-empty dense cloud to be called
            out.append(Frame(float(t), T.copy(), None if failed else info, np.zeros((1, 3), np.float32), rel,
                             "odometry_fallback" if failed else "ok", "synthetic_failure" if failed else "",
                             detection_cloud_base=np.zeros((1, 3), np.float32)))
        return out


def _ring_trunks(rng, radius_m: float, n: int, gap_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Trunks in two rows either side of the circle path, none within ``gap_deg`` of its far side.

    The path at angle psi is (R sin psi, R (1 - cos psi)) around the centre (0, R).
    """
    limit = np.pi - np.radians(gap_deg) / 2
    psi = rng.uniform(-limit, limit, 2 * n)
    rho = radius_m + np.r_[rng.uniform(-5.0, -2.5, n), rng.uniform(2.5, 5.0, n)]
    xy = np.column_stack([rho * np.sin(psi), radius_m - rho * np.cos(psi)])
    return xy, rng.uniform(0.06, 0.25, 2 * n)


def _drift(truth: np.ndarray, yaw_per_m: float, scale: float) -> np.ndarray:
    """Integrate the true relative motions with a yaw bias per metre and a scale error."""
    out = [truth[0].copy()]
    for a, b in zip(truth[:-1], truth[1:]):
        rel = invert_se3(a) @ b
        step = np.linalg.norm(rel[:3, 3])
        rel[:3, 3] *= scale
        rel = rel @ se3(Rotation.from_euler("z", yaw_per_m * step).as_matrix(), np.zeros(3))
        out.append(out[-1] @ rel)
    return np.stack(out)


def loop_scenario(radius_m: float = 10.0, laps: float = 1.25, speed: float = 1.0, frame_hz: float = 2.0,
                  imu_hz: float = 100.0, odom_hz: float = 10.0, front_yaw_drift_deg_per_m: float = 0.15,
                  front_scale: float = 1.01, wheel_yaw_drift_deg_per_m: float = -0.2, wheel_scale: float = 0.99,
                  accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0), n_trunks: int = 40,
                  detection_range_m: float = 8.0, detection_noise_m: float = 0.02, stop_s: float = 0.0,
                  gap_deg: float = 0.0, seed: int = 3) -> Scenario:
    """A drive around a circle (``laps`` > 1 revisits the start) through a ring of trunks.

    ``stop_s`` > 0 stands still for that long half way round (a stopped vehicle); ``gap_deg`` > 0 leaves
    a treeless arc of that angle on the far side, where only the front end guides the graph.
    """
    rng = np.random.default_rng(seed)
    yaw_rate = speed / radius_m
    duration = laps * 2 * np.pi / yaw_rate
    t_stop = duration / 2

    def arc(t: np.ndarray) -> np.ndarray:
        """Arc length driven at time t (with an optional stop)."""
        moving = np.where(t < t_stop, t, np.where(t < t_stop + stop_s, t_stop, t - stop_s))
        return speed * moving

    def pose(t: np.ndarray) -> np.ndarray:
        yaw = arc(t) / radius_m
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
        T[:, 0, 3] = radius_m * np.sin(yaw)
        T[:, 1, 3] = radius_m * (1 - np.cos(yaw))
        T[:, 3, 3] = 1.0
        return T

    total = duration + stop_s
    stamps = np.arange(0.0, total, 1.0 / frame_hz)
    truth = pose(stamps)
    front = _drift(truth, np.radians(front_yaw_drift_deg_per_m), front_scale)
    odom_t = np.arange(0.0, total, 1.0 / odom_hz)
    odom_truth = pose(odom_t)
    odom_poses = _drift(odom_truth, np.radians(wheel_yaw_drift_deg_per_m), wheel_scale)
    moving = np.gradient(arc(odom_t), odom_t) > 1e-6
    odom = [OdomSample(float(t), P[:3, 3].copy(), quat_from_se3(P), np.array([speed * m, 0.0, 0.0]),
                       np.array([0.0, 0.0, yaw_rate * m])) for t, P, m in zip(odom_t, odom_poses, moving)]
    imu_t = np.arange(0.0, total, 1.0 / imu_hz)
    h = 1e-3
    pos = lambda t: pose(t)[:, :3, 3]
    accel_world = (pos(imu_t + h) - 2 * pos(imu_t) + pos(imu_t - h)) / h**2
    R = pose(imu_t)[:, :3, :3]
    specific = np.einsum("nji,nj->ni", R, accel_world + np.array([0.0, 0.0, GRAVITY])) + np.asarray(accel_bias)
    gyro_z = np.gradient(arc(imu_t), imu_t) / radius_m
    imu = [ImuSample(float(t), np.array([0.0, 0.0, w]), f) for t, w, f in zip(imu_t, gyro_z, specific)]
    trunks_xy, trunks_radius = _ring_trunks(rng, radius_m, n_trunks // 2, gap_deg)
    return Scenario(stamps, truth, front, trunks_xy, trunks_radius, odom, imu, detection_range_m, detection_noise_m, seed)


def run_scenario(backend, scenario: Scenario, frames: list[Frame] | None = None, use_imu: bool = True,
                 use_odom: bool = True, imu_gap: tuple[float, float] | None = None) -> None:
    """Feed a scenario's streams to a back end in time order (IMU and odometry up to each frame first)."""
    frames = scenario.frames() if frames is None else frames
    imu = [s for s in scenario.imu if not (imu_gap and imu_gap[0] < s.stamp < imu_gap[1])] if use_imu else []
    odom = scenario.odom if use_odom else []
    i_imu = i_odom = 0
    for frame in frames:
        while i_imu < len(imu) and imu[i_imu].stamp <= frame.stamp:
            backend.add_imu(imu[i_imu])
            i_imu += 1
        while i_odom < len(odom) and odom[i_odom].stamp <= frame.stamp:
            backend.add_odom(odom[i_odom])
            i_odom += 1
        backend.add_frame(frame)


def position_errors(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pose translation error (m) without alignment (both start at the same pose)."""
    return np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
