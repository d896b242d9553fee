"""IMU preintegration between keyframes: buffered samples, gap checks, CombinedImuFactor.

Samples are held zero-order (each reading applies until the next one) and
integrated over exactly ``[t0, t1]``; the base-to-IMU extrinsic lives in the
preintegration parameters (``body_P_sensor``), so states stay in the base frame.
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


class ImuBuffer:
    """Time-ordered IMU samples waiting to be preintegrated between keyframes."""

    def __init__(self, params: gtsam.PreintegrationCombinedParams, max_gap_s: float):
        self.params = params
        self.max_gap_s = float(max_gap_s)
        self._stamps: list[float] = []
        self._gyro: list[np.ndarray] = []
        self._accel: list[np.ndarray] = []
        self.out_of_order = 0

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
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        for i, dt in zip(range(first, last), np.diff(edges)):
            if dt > 0:
                pim.integrateMeasurement(self._accel[i], self._gyro[i], float(dt))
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
