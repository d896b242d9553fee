"""Every noise model of the back end, built in one place from ``GraphConfig``.

GTSAM's Pose3 tangent order is (rotation rx, ry, rz, translation tx, ty, tz);
every 6-vector and 6x6 matrix here uses it.
"""

from __future__ import annotations

import gtsam
import numpy as np

from slam.graph.config import GraphConfig


def pose3_from_matrix(T: np.ndarray) -> gtsam.Pose3:
    """A gtsam Pose3 from a 4x4 numpy pose."""
    return gtsam.Pose3(np.asarray(T, float))


def slope_angle(T_world_base: np.ndarray) -> float:
    """Tilt of the base frame's z axis from the world vertical, radians."""
    return float(np.arccos(np.clip(np.asarray(T_world_base)[2, 2], -1.0, 1.0)))


class NoiseModels:
    """Factory of the gtsam noise models and IMU parameters used by ``GraphBackend``."""

    def __init__(self, config: GraphConfig):
        self.config = config

    # --- priors on the first keyframe ---
    def prior_pose(self) -> gtsam.noiseModel.Base:
        """The first keyframe anchors the map frame: a tight prior."""
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3]))

    def prior_velocity(self) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Isotropic.Sigma(3, self.config.imu.initial_velocity_sigma)

    def prior_bias(self) -> gtsam.noiseModel.Base:
        imu = self.config.imu
        return gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, imu.initial_bias_accel_sigma), np.full(3, imu.initial_bias_gyro_sigma)]
        )

    # --- between factors on poses ---
    def wheel_between(self, T_prev_curr: np.ndarray, slope_rad: float = 0.0, dt: float = 0.0) -> gtsam.noiseModel.Base:
        """Skid-steer odometry noise for one keyframe step ``T_prev_curr`` (4x4, in the previous base frame).

        Sigmas grow with the distance travelled, the angle turned and (yaw) the
        time ``dt`` (s); translation sigmas grow with the slope, where tracks slip.
        """
        w = self.config.wheel
        distance = float(np.linalg.norm(T_prev_curr[:3, 3]))
        yaw = abs(float(np.arctan2(T_prev_curr[1, 0], T_prev_curr[0, 0])))
        slip = 1.0 + w.slope_slip_gain * float(np.tan(min(abs(slope_rad), np.radians(60.0))))
        trans = np.array([w.forward_sigma_per_m, w.lateral_sigma_per_m, w.vertical_sigma_per_m]) * distance * slip
        roll_pitch = w.roll_pitch_sigma_per_m * distance
        yaw_sigma = w.yaw_sigma_per_rad * yaw + w.yaw_sigma_per_m * distance + w.yaw_sigma_per_s * max(dt, 0.0)
        rot = np.array([roll_pitch, roll_pitch, yaw_sigma])
        sigmas = np.r_[np.maximum(rot, w.floor_sigma_rad), np.maximum(trans, w.floor_sigma_m)]
        return gtsam.noiseModel.Diagonal.Sigmas(sigmas)

    def icp_between(self, information: np.ndarray) -> gtsam.noiseModel.Base:
        """The front end's registration information (6x6, GTSAM order), scaled, plus a sigma floor: the noise of a
        keyframe's scan-to-map pose (``icp_factor: drift``) or of a keyframe step (``between``).

        ICP Hessians are overconfident: the information is scaled by
        ``icp_information_scale`` and the floor covariance
        ``diag(icp_min_sigma_tilt_rad^2 x2, icp_min_sigma_rad^2, icp_min_sigma_m^2 x3)`` (roll, pitch, yaw, then
        translation, in the keyframe's base frame) is added.
        A degenerate direction (a corridor) keeps a tiny information.
        """
        c = self.config
        info = np.asarray(information, float)
        info = 0.5 * (info + info.T) * c.icp_information_scale
        vals, vecs = np.linalg.eigh(info)
        covariance = (vecs / np.clip(vals, 1e-6, None)) @ vecs.T
        floor = np.r_[c.icp_min_sigma_tilt_rad, c.icp_min_sigma_tilt_rad, c.icp_min_sigma_rad, np.full(3, c.icp_min_sigma_m)] ** 2
        return gtsam.noiseModel.Gaussian.Covariance(covariance + np.diag(floor))

    def icp_drift(self, distance_m: float, T_front: np.ndarray) -> gtsam.noiseModel.Base:
        """Random walk of the front end's map frame ``Z`` over one keyframe step of ``distance_m`` metres.

        The sigmas hold at the vehicle (the front end's pose ``T_front``, 4x4): the error of ``Z(k-1)^-1 Z(k)``
        lives at the map origin, so its covariance is the vehicle's moved by the adjoint of ``T_front``
        (a diagonal at the origin would turn a small rotation into a drift growing with the distance from it).
        """
        c = self.config
        root = float(np.sqrt(max(distance_m, 0.0)))
        rot = max(c.icp_drift_sigma_rad_per_sqrt_m * root, 0.2 * c.icp_drift_floor_m)
        trans = max(c.icp_drift_sigma_m_per_sqrt_m * root, c.icp_drift_floor_m)
        adjoint = pose3_from_matrix(T_front).AdjointMap()
        covariance = adjoint @ np.diag(np.r_[np.full(3, rot), np.full(3, trans)] ** 2) @ adjoint.T
        return gtsam.noiseModel.Gaussian.Covariance(0.5 * (covariance + covariance.T))

    def prior_icp_scale(self) -> gtsam.noiseModel.Base:
        """Prior on the ICP translation scale (a 1-vector around 1)."""
        return gtsam.noiseModel.Isotropic.Sigma(1, self.config.icp_scale_sigma)

    def prior_trunk_range_bias(self) -> gtsam.noiseModel.Base:
        """Prior on the trunk detector's range bias (a 1-vector, m, around ``trunk_range_bias_prior_m``)."""
        return gtsam.noiseModel.Isotropic.Sigma(1, self.config.trunk_range_bias_sigma_m)

    def fallback_between(self) -> gtsam.noiseModel.Base:
        """A weak link that keeps the graph connected when no sensor constrains a keyframe step."""
        return gtsam.noiseModel.Isotropic.Sigma(6, self.config.fallback_sigma_m)

    def stationary_between(self) -> gtsam.noiseModel.Base:
        """Zero motion of a standing vehicle (wheel odometry reads no motion)."""
        w = self.config.wheel
        return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, w.floor_sigma_rad), np.full(3, w.floor_sigma_m)])

    # --- landmarks ---
    def robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """Wrap a Gaussian model in the configured robust kernel (landmark and loop factors)."""
        k = self.config.robust_width
        if self.config.robust_kernel == "huber":
            kernel = gtsam.noiseModel.mEstimator.Huber.Create(k)
        else:
            kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
        return gtsam.noiseModel.Robust.Create(kernel, base)

    def landmark_covariance(self, covariance_xy: np.ndarray | None, point_base: np.ndarray | None = None) -> np.ndarray:
        """A detection's 2x2 position covariance (m^2) plus the configured floor.

        The floor is ``sigma_xy_m`` along the line of sight to ``point_base`` (the axis in the base frame, m)
        and ``sigma_tangential_m`` across it; isotropic ``sigma_xy_m`` without a point.
        """
        lm = self.config.landmark
        floor = np.eye(2) * lm.sigma_xy_m**2
        if point_base is not None and np.linalg.norm(np.asarray(point_base, float)[:2]) > 1e-6:
            u = np.asarray(point_base, float)[:2] / np.linalg.norm(np.asarray(point_base, float)[:2])
            floor = lm.sigma_xy_m**2 * np.outer(u, u) + lm.sigma_tangential_m**2 * (np.eye(2) - np.outer(u, u))
        if covariance_xy is None:
            return floor
        cov = np.asarray(covariance_xy, float)[:2, :2]
        return 0.5 * (cov + cov.T) + floor

    def landmark(self, covariance_xy_world: np.ndarray) -> gtsam.noiseModel.Base:
        """Robust noise of one trunk observation, from its 2x2 covariance in the world plane (m^2)."""
        return self.robust(gtsam.noiseModel.Gaussian.Covariance(np.asarray(covariance_xy_world, float)))

    def landmark_prior(self) -> gtsam.noiseModel.Base:
        """A weak prior on a new landmark (keeps a landmark seen from one keyframe well posed)."""
        return gtsam.noiseModel.Isotropic.Sigma(2, 10.0)

    # --- IMU ---
    def imu_params(self, T_base_imu: np.ndarray) -> gtsam.PreintegrationCombinedParams:
        """Preintegration parameters: z-up gravity, the config's noise densities, the base-to-IMU extrinsic."""
        imu = self.config.imu
        params = gtsam.PreintegrationCombinedParams.MakeSharedU(imu.gravity)
        params.setAccelerometerCovariance(np.eye(3) * imu.accel_noise_density**2)
        params.setGyroscopeCovariance(np.eye(3) * imu.gyro_noise_density**2)
        params.setIntegrationCovariance(np.eye(3) * imu.integration_sigma**2)
        params.setBiasAccCovariance(np.eye(3) * imu.accel_bias_random_walk**2)
        params.setBiasOmegaCovariance(np.eye(3) * imu.gyro_bias_random_walk**2)
        params.setBodyPSensor(pose3_from_matrix(T_base_imu))
        return params

    def bias_between(self, dt: float) -> gtsam.noiseModel.Base:
        """Bias random walk over ``dt`` seconds (used when an IMU factor had to be skipped)."""
        imu = self.config.imu
        dt = max(dt, 1e-3)
        return gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, imu.accel_bias_random_walk), np.full(3, imu.gyro_bias_random_walk)] * np.sqrt(dt)
            + np.r_[np.full(3, 1e-4), np.full(3, 1e-5)]
        )

    def velocity_between(self, dt: float) -> gtsam.noiseModel.Base:
        """A loose link between velocities when no IMU factor ties them (a vehicle accelerates < 2 m/s^2)."""
        return gtsam.noiseModel.Isotropic.Sigma(3, 2.0 * max(dt, 0.1))
