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
    partial: tuple = ()
    """With ``marks``: per mark stamp, the preintegrated rotation (3x3) and position (3,) m from ``t0`` to it (in the
    base frame at ``t0``, gravity left out, as ``deltaRij``/``deltaPij``); empty when there is no measurement."""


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
        return self._mean(self._accel, t0, t1)

    def mean_angular_rate(self, t0: float, t1: float) -> np.ndarray | None:
        """Mean gyro reading (3,) rad/s in the IMU frame over ``[t0, t1]``, None without samples."""
        return self._mean(self._gyro, t0, t1)

    def _mean(self, readings: list[np.ndarray], t0: float, t1: float) -> np.ndarray | None:
        lo = bisect.bisect_left(self._stamps, t0)
        hi = bisect.bisect_right(self._stamps, t1)
        return np.mean(np.asarray(readings[lo:hi]), axis=0) if hi > lo else None

    def integrate(self, t0: float, t1: float, bias: gtsam.imuBias.ConstantBias, marks=()) -> Preintegration:
        """Preintegrate ``[t0, t1]`` (s) with the bias estimate ``bias``, then drop samples no longer needed.

        ``marks``: stamps (s) inside ``(t0, t1)``, sorted, where the partial preintegration is kept too (the frames
        between two keyframes, see ``bridge_poses``); the pieces are split there.
        """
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
        marks = np.asarray(marks, float).reshape(-1)
        cuts = np.unique(np.r_[edges, marks[(marks > t0) & (marks < t1)]])  # the sample edges and the marks
        mid = 0.5 * (cuts[:-1] + cuts[1:])
        j = np.clip(np.searchsorted(t[:n], mid, side="right") - 1, 0, n - 1)  # the sample interval of each piece
        w = np.clip((mid - t[j]) / span[j], 0.0, 1.0)[:, None]
        alpha = (gyro[1:] - gyro[:-1]) / span[:, None]
        omega, force = to_base_frame(self.T_base_imu, (1 - w) * gyro[j] + w * gyro[j + 1],
                                     (1 - w) * accel[j] + w * accel[j + 1], alpha[j])
        is_mark = np.isin(cuts[1:], marks)
        partial = []
        for i, dt in enumerate(np.diff(cuts)):
            pim.integrateMeasurement(force[i], omega[i], float(dt))
            if is_mark[i]:
                partial.append((pim.deltaRij().matrix(), np.asarray(pim.deltaPij(), float)))
        self._drop_before(t1)
        return Preintegration(pim, "", last - first, tuple(partial))

    def _drop_before(self, t: float) -> None:
        """Forget samples before ``t`` but keep the one that holds at ``t``."""
        keep_from = max(bisect.bisect_right(self._stamps, t) - 1, 0)
        if keep_from:
            del self._stamps[:keep_from], self._gyro[:keep_from], self._accel[:keep_from]


def imu_factor(x0: int, v0: int, x1: int, v1: int, b0: int, b1: int, pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.CombinedImuFactor:
    """The CombinedImuFactor of one keyframe interval (pose, velocity and bias random walk)."""
    return gtsam.CombinedImuFactor(x0, v0, x1, v1, b0, b1, pim)


def bridge_poses(T0: np.ndarray, T1: np.ndarray, dR: np.ndarray, dp: np.ndarray, tau: np.ndarray, dR_T: np.ndarray,
                 dp_T: np.ndarray, T: np.ndarray, gravity: float) -> np.ndarray:
    """Poses (N,4,4) between two keyframe poses ``T0``, ``T1`` (N,4,4) from the IMU's motion between them.

    ``dR`` (N,3,3), ``dp`` (N,3) m: the preintegration from ``T0`` to each pose, ``tau`` (N,) s after it; ``dR_T``,
    ``dp_T``, ``T``: the same over the whole interval to ``T1``. The velocity at ``T0`` is the one that lands the
    preintegrated position on ``T1``; the rotation that the preintegration leaves between its end and ``T1`` is spread
    in proportion to ``tau / T``. Both ends are met exactly.
    """
    from scipy.spatial.transform import Rotation

    g = np.array([0.0, 0.0, -float(gravity)])
    R0, p0, R1, p1 = T0[:, :3, :3], T0[:, :3, 3], T1[:, :3, :3], T1[:, :3, 3]
    s = (tau / T)[:, None]
    v0T = p1 - p0 - 0.5 * g * (T**2)[:, None] - np.einsum("nij,nj->ni", R0, dp_T)  # the velocity at T0 times T
    out = np.zeros((len(tau), 4, 4))
    out[:, 3, 3] = 1.0
    out[:, :3, 3] = p0 + s * v0T + 0.5 * g * (tau**2)[:, None] + np.einsum("nij,nj->ni", R0, dp)
    left = np.einsum("nji,nkj,nkl->nil", dR_T, R0, R1)  # dR_T^T R0^T R1: what the preintegration misses at T1
    spread = Rotation.from_rotvec(s * Rotation.from_matrix(left).as_rotvec()).as_matrix()
    out[:, :3, :3] = np.einsum("nij,njk,nkl->nil", R0, dR, spread)
    return out


def predict(pim: gtsam.PreintegratedCombinedMeasurements, T_world_base: np.ndarray, velocity: np.ndarray,
            bias: gtsam.imuBias.ConstantBias) -> tuple[np.ndarray, np.ndarray]:
    """Propagate a base pose (4x4) and world velocity (3,) m/s through a preintegration."""
    state = pim.predict(gtsam.NavState(gtsam.Pose3(np.asarray(T_world_base, float)), np.asarray(velocity, float)), bias)
    return state.pose().matrix(), np.asarray(state.velocity())
