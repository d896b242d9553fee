"""Config section ``sim``: forest site, trajectory and sensor models of the simulator.

Defaults follow the paper's platform (Clearpath Husky, Velodyne HDL-32E, Xsens
MTi-30) and the issue's numbers. Physical limits are checked by pydantic, so a
bad value is a one-line ``ConfigError``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from treeslam.config_base import StrictModel

SITE_PRESETS = ("young", "mixed", "mature", "maple", "maple-leafoff")
"""Forest presets mirroring the paper's four sites (maple in two seasons)."""
TRAJECTORIES = ("loop", "exhaustive")
"""``loop``: once around the site; ``exhaustive``: the loop plus two crossings of the middle."""


class LidarModel(StrictModel):
    """Velodyne HDL-32E: 32 lasers from -30.67 to +10.67 degrees, spinning clockwise."""

    rate_hz: float = Field(10.0, ge=5.0, le=20.0)
    """Rotation rate, Hz (one scan per turn)."""
    azimuth_step_deg: float = Field(0.16, ge=0.05, le=1.0)
    """Azimuth between two firings, degrees (0.16 gives 2250 firings x 32 lasers = 72k rays)."""
    min_range_m: float = Field(1.0, ge=0.0, le=5.0)
    """Closest return the sensor reports, metres."""
    max_range_m: float = Field(100.0, gt=5.0, le=200.0)
    """Farthest return, metres."""
    range_sigma_m: float = Field(0.02, ge=0.0, le=0.5)
    """Standard deviation of the range noise, metres."""
    dropout_probability: float = Field(0.02, ge=0.0, lt=1.0)
    """Chance that a return that hit something is lost anyway (doubles at grazing incidence)."""


class ImuModel(StrictModel):
    """Xsens MTi-30 class MEMS IMU (datasheet noise densities and in-run bias stability)."""

    rate_hz: float = Field(200.0, ge=50.0, le=1000.0)
    """Output rate, Hz."""
    gyro_noise_density: float = Field(1.75e-4, ge=0.0, le=0.1)
    """Gyroscope white noise, rad/s/sqrt(Hz) (0.01 deg/s/sqrt(Hz))."""
    accel_noise_density: float = Field(5.9e-4, ge=0.0, le=1.0)
    """Accelerometer white noise, m/s^2/sqrt(Hz) (60 ug/sqrt(Hz))."""
    gyro_bias_random_walk: float = Field(2.0e-5, ge=0.0, le=0.1)
    """Gyroscope bias random walk, rad/s^2/sqrt(Hz)."""
    accel_bias_random_walk: float = Field(1.0e-4, ge=0.0, le=1.0)
    """Accelerometer bias random walk, m/s^3/sqrt(Hz)."""
    gyro_bias_sigma: float = Field(1.0e-3, ge=0.0, le=0.1)
    """Standard deviation of the turn-on gyroscope bias, rad/s."""
    accel_bias_sigma: float = Field(0.02, ge=0.0, le=1.0)
    """Standard deviation of the turn-on accelerometer bias, m/s^2."""


class OdomModel(StrictModel):
    """Husky-like skid-steer wheel odometry, integrated in the plane."""

    rate_hz: float = Field(50.0, ge=20.0, le=50.0)
    """Output rate, Hz."""
    slip_flat: float = Field(0.02, ge=0.0, le=0.5)
    """Wheel slip on flat ground: encoders overstate distance by this fraction."""
    slip_per_slope: float = Field(0.5, ge=0.0, le=5.0)
    """Extra slip per unit of terrain slope along the heading (rise over run)."""
    yaw_rate_scale_error: float = Field(0.04, ge=-0.5, le=0.5)
    """Relative error of the skid-steer yaw rate (effective track width error)."""
    yaw_drift_rad_s: float = Field(0.003, ge=-0.1, le=0.1)
    """Constant yaw-rate bias, rad/s (0.003 rad/s = 10 degrees per minute)."""
    speed_noise_m_s: float = Field(0.01, ge=0.0, le=0.5)
    """White noise on the forward speed, m/s."""
    yaw_rate_noise_rad_s: float = Field(0.005, ge=0.0, le=0.5)
    """White noise on the yaw rate, rad/s."""


class SimConfig(StrictModel):
    """Simulator parameters: which forest, how the vehicle drives it, and the sensor models."""

    site: str = "mature"
    """Forest preset: young, mixed, mature, maple or maple-leafoff."""
    trajectory: Literal["loop", "exhaustive"] = "loop"
    """Vehicle path: once around the site (loop) or the loop plus crossings (exhaustive)."""
    speed_m_s: float = Field(0.5, ge=0.1, le=2.0)
    """Cruise speed of the vehicle, m/s (the paper drove 0.5 to 1 m/s)."""
    seed: int = Field(1, ge=0)
    """Seed of the site, the sensor noise and everything else random."""
    duration_s: float | None = Field(None, gt=0.0, le=7200.0)
    """Length of the run, seconds; None drives the whole path once (loop closes)."""
    start_stamp_s: float = Field(1_700_000_000.0, ge=0.0)
    """ROS time of the first sample, seconds (simulated time starts here)."""
    lidar: LidarModel = LidarModel()
    imu: ImuModel = ImuModel()
    odom: OdomModel = OdomModel()

    @field_validator("site")
    @classmethod
    def _known_site(cls, value: str) -> str:
        if value not in SITE_PRESETS:
            raise ValueError(f"unknown site preset {value!r}; choose one of {', '.join(SITE_PRESETS)}")
        return value
