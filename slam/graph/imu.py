"""IMU preintegration between keyframes: buffered samples, gap checks, CombinedImuFactor.

Samples are interpolated linearly to the middle of each piece between
consecutive samples (held after the last one) and integrated over exactly
``[t0, t1]``. The base-to-IMU extrinsic comes with the preintegration
parameters (``body_P_sensor``), but the readings are moved to the base frame
here, lever arm included, and integrated with an identity ``body_P_sensor``:
GTSAM's own correction leaves out the angular-acceleration (Euler) term of the
lever arm, which on rolling terrain puts the base velocity 3-7 mm/s off per
second with the simulated IMU 0.2 m above the base (noise-free; the lever arm
done here: < 1.3 mm/s). States stay in the base frame; the bias is in the base
frame's axes.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import gtsam
import numpy as np

from slam.types import ImuSample


@dataclass(frozen=True)
class Preintegration:
    """The outcome of integrating one keyframe interval: a measurement, or why there is none."""

    measurements: gtsam.PreintegratedCombinedMeasurements | None
    reason: str = ""
    """Empty when ``measurements`` is set; ``no_imu`` or ``imu_gap`` otherwise."""
    n_samples: int = 0


def base_frame_params(params: gtsam.PreintegrationCombinedParams) -> gtsam.PreintegrationCombinedParams:
    """A copy of ``params`` with an identity ``body_P_sensor`` (for readings already moved to the base frame)."""
    out = gtsam.PreintegrationCombinedParams(np.asarray(params.n_gravity, float))
    out.setAccelerometerCovariance(params.getAccelerometerCovariance())
    out.setGyroscopeCovariance(params.getGyroscopeCovariance())
    out.setIntegrationCovariance(params.getIntegrationCovariance())
    out.setBiasAccCovariance(params.getBiasAccCovariance())
    out.setBiasOmegaCovariance(params.getBiasOmegaCovariance())
    return out


def to_base_frame(T_base_imu: np.ndarray, gyro: np.ndarray, accel: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """IMU readings (N,3) rad/s and m/s^2 moved to the base frame: rotated, and the specific force less the lever
    arm's Euler and centripetal terms (``alpha``: the angular acceleration (N,3) in the IMU frame, rad/s^2)."""
    R, r = np.asarray(T_base_imu, float)[:3, :3], np.asarray(T_base_imu, float)[:3, 3]
    w, a = gyro @ R.T, alpha @ R.T
    f = accel @ R.T - np.cross(a, r) - np.cross(w, np.cross(w, r))
    return w, f


class ImuBuffer:
    """Time-ordered IMU samples waiting to be preintegrated between keyframes."""

    def __init__(self, params: gtsam.PreintegrationCombinedParams, max_gap_s: float):
        self.params = params
        self.max_gap_s = float(max_gap_s)
        self._stamps: list[float] = []
        self._gyro: list[np.ndarray] = []
        self._accel: list[np.ndarray] = []
        self.out_of_order = 0

    @property
    def params(self) -> gtsam.PreintegrationCombinedParams:
        """The preintegration parameters, ``body_P_sensor`` = the base-to-IMU extrinsic."""
        return self._params

    @params.setter
    def params(self, params: gtsam.PreintegrationCombinedParams) -> None:
        self._params = params
        self.T_base_imu = params.getBodyPSensor().matrix()
        self._base_params = base_frame_params(params)

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, sample: ImuSample) -> bool:
        """Buffer one sample; out-of-order, duplicate or non-finite samples are dropped (returns False)."""
        gyro = np.asarray(sample.angular_velocity, float).reshape(3)
        accel = np.asarray(sample.linear_acceleration, float).reshape(3)
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel)) and np.isfinite(sample.stamp)):
            self.out_of_order += 1
            return False
        if self._stamps and sample.stamp <= self._stamps[-1]:
            self.out_of_order += 1
            return False
        self._stamps.append(float(sample.stamp))
        self._gyro.append(gyro)
        self._accel.append(accel)
        return True

    def mean_specific_force(self, t0: float, t1: float) -> np.ndarray | None:
        """Mean accelerometer reading (3,) m/s^2 in the IMU frame over ``[t0, t1]``, None without samples."""
        lo = bisect.bisect_left(self._stamps, t0)
        hi = bisect.bisect_right(self._stamps, t1)
        if hi <= lo:
            return None
        return np.mean(np.asarray(self._accel[lo:hi]), axis=0)

    def integrate(self, t0: float, t1: float, bias: gtsam.imuBias.ConstantBias) -> Preintegration:
        """Preintegrate ``[t0, t1]`` (s) with the bias estimate ``bias``, then drop samples no longer needed."""
        stamps = self._stamps
        if not stamps or stamps[-1] < t0 or t1 <= t0:
            self._drop_before(t1)
            return Preintegration(None, "no_imu")
        first = max(bisect.bisect_right(stamps, t0) - 1, 0)
        last = bisect.bisect_left(stamps, t1)  # samples [first, last) hold over [t0, t1]
        inner = np.asarray(stamps[first:last], float)
        edges = np.r_[t0, np.clip(inner[1:], t0, t1), t1]
        if stamps[first] > t0 + self.max_gap_s or np.max(np.diff(edges)) > self.max_gap_s:
            self._drop_before(t1)
            return Preintegration(None, "imu_gap", last - first)
        pim = gtsam.PreintegratedCombinedMeasurements(self._base_params, bias)
        if last <= first:
            self._drop_before(t1)
            return Preintegration(pim, "", 0)
        # each piece [edges[j], edges[j+1]] lies between samples i = first + j and i + 1 (held after the last one)
        nxt = min(last + 1, len(stamps))
        t = np.asarray(stamps[first:nxt], float)
        gyro, accel = np.asarray(self._gyro[first:nxt]), np.asarray(self._accel[first:nxt])
        n = last - first
        if len(t) == n:  # no sample after the interval yet: hold the last one
            t, gyro, accel = np.r_[t, t[-1] + 1.0], np.vstack([gyro, gyro[-1]]), np.vstack([accel, accel[-1]])
        span = np.diff(t)
        mid = 0.5 * (edges[:-1] + edges[1:])
        w = np.clip((mid - t[:n]) / span, 0.0, 1.0)[:, None]
        alpha = (gyro[1:] - gyro[:-1]) / span[:, None]
        omega, force = to_base_frame(self.T_base_imu, (1 - w) * gyro[:-1] + w * gyro[1:],
                                     (1 - w) * accel[:-1] + w * accel[1:], alpha)
        for j, dt in enumerate(np.diff(edges)):
            if dt > 0:
                pim.integrateMeasurement(force[j], omega[j], float(dt))
        self._drop_before(t1)
        return Preintegration(pim, "", last - first)

    def _drop_before(self, t: float) -> None:
        """Forget samples before ``t`` but keep the one that holds at ``t``."""
        keep_from = max(bisect.bisect_right(self._stamps, t) - 1, 0)
        if keep_from:
            del self._stamps[:keep_from], self._gyro[:keep_from], self._accel[:keep_from]


def imu_factor(x0: int, v0: int, x1: int, v1: int, b0: int, b1: int, pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactor:
    """The CombinedImuFactor of one keyframe interval (pose, velocity and bias random walk)."""
    return gtsam.CombinedImuFactor(x0, v0, x1, v1, b0, b1, pim)


def predict(pim: gtsam.PreintegratedCombinedMeasurements, T_world_base: np.ndarray, velocity: np.ndarray,
            bias: gtsam.imuBias.ConstantBias) -> tuple[np.ndarray, np.ndarray]:
    """Propagate a base pose (4x4) and world velocity (3,) m/s through a preintegration."""
    state = pim.predict(gtsam.NavState(gtsam.Pose3(np.asarray(T_world_base, float)), np.asarray(velocity, float)), bias)
    return state.pose().matrix(), np.asarray(state.velocity())
