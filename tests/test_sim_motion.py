"""Trajectories, the IMU and the wheel odometry against the ground truth they are made from."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.imu import GRAVITY_M_S2
from sim.run import Simulation, make_config
from sim.trajectory import BASE_HEIGHT_M
from treeslam.geometry import invert_se3

QUIET_IMU = {"gyro_noise_density": 0.0, "accel_noise_density": 0.0, "gyro_bias_random_walk": 0.0,
             "accel_bias_random_walk": 0.0, "gyro_bias_sigma": 0.0, "accel_bias_sigma": 0.0}
QUIET_ODOM = {"slip_flat": 0.0, "slip_per_slope": 0.0, "yaw_rate_scale_error": 0.0, "yaw_drift_rad_s": 0.0,
              "speed_noise_m_s": 0.0, "yaw_rate_noise_rad_s": 0.0}


@pytest.fixture(scope="module")
def young_noisy():
    return Simulation(make_config(site="young", duration_s=20.0, speed_m_s=1.0, seed=5))


@pytest.fixture(scope="module")
def young_quiet(young_noisy):
    return Simulation(make_config(site="young", duration_s=20.0, speed_m_s=1.0, seed=5, imu=QUIET_IMU, odom=QUIET_ODOM),
                      forest=young_noisy.forest)


def _integrate(imu, k0, k1, gyro_bias=None, accel_bias=None):
    """Strapdown integration of IMU readings k0..k1 from the true state at k0 (trapezoidal)."""
    R = imu.poses[k0, :3, :3].copy()
    p = imu.poses[k0, :3, 3].copy()
    v = imu.velocity[k0].copy()
    g = np.array([0.0, 0.0, -GRAVITY_M_S2])
    w = imu.angular_velocity - (0 if gyro_bias is None else gyro_bias)
    a = imu.linear_acceleration - (0 if accel_bias is None else accel_bias)
    dt = imu.t[1] - imu.t[0]
    for k in range(k0, k1):
        R_next = R @ Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * dt).as_matrix()
        acc = 0.5 * (R @ a[k] + R_next @ a[k + 1]) + g
        p = p + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        R = R_next
    return R, p


def _rotation_error_deg(Ra, Rb):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(Ra.T @ Rb).as_rotvec()))


def test_noise_free_imu_integrates_to_the_true_trajectory(young_quiet):
    imu = young_quiet.imu
    k0, k1 = 400, 1400  # 5 s while driving and turning on a 30 % slope
    R, p = _integrate(imu, k0, k1)
    assert np.linalg.norm(p - imu.poses[k1, :3, 3]) < 1e-3
    assert _rotation_error_deg(R, imu.poses[k1, :3, :3]) < 1e-3


def test_imu_at_rest_reads_gravity_in_its_own_frame(young_quiet):
    imu = young_quiet.imu
    expected = imu.poses[0, :3, :3].T @ np.array([0.0, 0.0, GRAVITY_M_S2])
    assert np.allclose(imu.linear_acceleration[0], expected, atol=1e-3)  # one-sided difference at t = 0
    assert np.allclose(imu.angular_velocity[0], 0.0, atol=1e-6)
    assert abs(expected[2]) < GRAVITY_M_S2 - 0.01  # the vehicle stands on a slope: gravity is not on z alone


def test_noisy_imu_drifts_within_its_noise_once_the_true_bias_is_removed(young_noisy):
    imu = young_noisy.imu
    k0, k1 = 400, 1400
    R, p = _integrate(imu, k0, k1, imu.gyro_bias, imu.accel_bias)
    T = (k1 - k0) / 200.0
    m = young_noisy.config.sim.imu
    # 3 sigma: velocity random walk integrated twice, plus gravity leaking through the angle random walk
    bound = 3 * (m.accel_noise_density * T**1.5 / np.sqrt(3) + GRAVITY_M_S2 * m.gyro_noise_density * T**2.5 / np.sqrt(20))
    err = np.linalg.norm(p - imu.poses[k1, :3, 3])
    assert err < bound
    assert _rotation_error_deg(R, imu.poses[k1, :3, :3]) < np.degrees(3 * m.gyro_noise_density * np.sqrt(T)) * 1.8
    # ignoring the bias makes it drift by metres-ish: the bias is really there
    _, p_biased = _integrate(imu, k0, k1)
    assert np.linalg.norm(p_biased - imu.poses[k1, :3, 3]) > 5 * err


def test_imu_noise_has_the_datasheet_density(young_noisy, young_quiet):
    m = young_noisy.config.sim.imu
    gyro_noise = young_noisy.imu.angular_velocity - young_noisy.imu.gyro_bias - young_quiet.imu.angular_velocity
    accel_noise = young_noisy.imu.linear_acceleration - young_noisy.imu.accel_bias - young_quiet.imu.linear_acceleration
    assert np.std(gyro_noise) == pytest.approx(m.gyro_noise_density * np.sqrt(m.rate_hz), rel=0.05)
    assert np.std(accel_noise) == pytest.approx(m.accel_noise_density * np.sqrt(m.rate_hz), rel=0.05)


def test_loop_closes_follows_the_terrain_and_keeps_its_speed():
    sim = Simulation(make_config(site="mature", speed_m_s=0.8, seed=1))
    traj = sim.trajectory
    t = np.linspace(0.0, traj.duration, 4000)
    kin = traj.kinematics(t)
    start, end = kin.poses[0], kin.poses[-1]
    assert np.linalg.norm(end[:3, 3] - start[:3, 3]) < 0.05  # one full lap: back at the start
    assert _rotation_error_deg(start[:3, :3], end[:3, :3]) < 1.0
    speed = np.linalg.norm(kin.velocity, axis=1)
    assert speed[0] < 1e-6 and speed[-1] < 1e-6
    assert 0.79 < np.percentile(speed, 50) < 0.83 and speed.max() < 0.8 * 1.06  # slope adds a little vertical speed
    z_smooth, _ = sim.forest.terrain.smooth_height_and_gradient(kin.poses[:, 0, 3], kin.poses[:, 1, 3])
    assert np.allclose(kin.poses[:, 2, 3] - z_smooth, BASE_HEIGHT_M)
    rpy = Rotation.from_matrix(kin.poses[:, :3, :3]).as_euler("xyz", degrees=True)
    assert np.std(rpy[:, 0]) > 1.0 and np.std(rpy[:, 1]) > 1.0  # 10 % incline plus irregular ground
    assert np.max(np.linalg.norm(kin.acceleration, axis=1)) < 1.5  # smooth curvature: no spikes
    xy = kin.poses[:, :2, 3]
    stems = np.array([[tr.x, tr.y, tr.dbh_m] for tr in sim.forest.trees])
    gap = np.min(np.hypot(xy[:, None, 0] - stems[None, :, 0], xy[:, None, 1] - stems[None, :, 1]) - stems[None, :, 2] / 2)
    assert gap > 1.0


def test_exhaustive_adds_crossings_through_the_middle():
    loop = Simulation(make_config(site="mature", trajectory="loop", seed=1))
    exhaustive = Simulation(make_config(site="mature", trajectory="exhaustive", seed=1), forest=loop.forest)
    assert exhaustive.trajectory.path.length > loop.trajectory.path.length + 50
    xy = exhaustive.trajectory.poses(np.linspace(0, exhaustive.duration, 3000))[:, :2, 3]
    centre = np.array([15.0, 20.0])
    assert np.min(np.linalg.norm(xy - centre, axis=1)) < 1.0
    loop_xy = loop.trajectory.poses(np.linspace(0, loop.duration, 3000))[:, :2, 3]
    assert np.min(np.linalg.norm(loop_xy - centre, axis=1)) > 8.0
    kin = exhaustive.trajectory.kinematics(np.linspace(0, exhaustive.duration, 6000))
    assert np.max(np.linalg.norm(kin.acceleration, axis=1)) < 1.5  # T-junctions are rounded too
    assert np.linalg.norm(kin.poses[-1, :3, 3] - kin.poses[0, :3, 3]) < 0.05  # it closes as well
    stems = np.array([[tr.x, tr.y, tr.dbh_m] for tr in loop.forest.trees])
    gap = np.min(np.hypot(xy[:, None, 0] - stems[None, :, 0], xy[:, None, 1] - stems[None, :, 1]) - stems[None, :, 2] / 2)
    assert gap > 1.0


def _planar_truth_in_odom_frame(sim):
    poses = sim.trajectory.poses(sim.odom.t)
    rel = invert_se3(poses[0]) @ poses
    return rel[:, :2, 3], np.unwrap(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))


def test_quiet_odometry_dead_reckons_the_true_planar_motion():
    sim = Simulation(make_config(site="mixed", duration_s=20.0, speed_m_s=1.0, seed=2, odom=QUIET_ODOM))
    xy, yaw = _planar_truth_in_odom_frame(sim)
    assert np.max(np.linalg.norm(sim.odom.position[:, :2] - xy, axis=1)) < 0.05
    assert np.max(np.abs(np.unwrap(sim.odom.yaw) - yaw)) < np.radians(1.0)
    sample = sim.odom.sample(10, sim.start_stamp)
    assert sample.stamp == pytest.approx(sim.start_stamp + 10 / 50) and sample.position[2] == 0.0


def test_odometry_yaw_drift_and_slip_growing_with_slope(young_quiet):
    drift = 0.01
    drifting = Simulation(make_config(site="young", duration_s=20.0, speed_m_s=1.0, seed=5,
                                      odom={**QUIET_ODOM, "yaw_drift_rad_s": drift}), forest=young_quiet.forest)
    _, yaw = _planar_truth_in_odom_frame(drifting)
    moving_time = np.sum(drifting.odom.speed != 0) / drifting.config.sim.odom.rate_hz
    assert np.unwrap(drifting.odom.yaw)[-1] - yaw[-1] == pytest.approx(drift * moving_time, rel=0.05)

    def overstatement(site, forest=None):
        sim = Simulation(make_config(site=site, duration_s=20.0, speed_m_s=1.0, seed=5, odom={"speed_noise_m_s": 0.0}), forest=forest)
        true_length = np.sum(np.linalg.norm(np.diff(sim.trajectory.poses(sim.odom.t)[:, :3, 3], axis=0), axis=1))
        return np.sum(sim.odom.speed) / sim.config.sim.odom.rate_hz / true_length - 1.0

    flat, steep = overstatement("mixed"), overstatement("young", young_quiet.forest)
    assert flat == pytest.approx(0.02, abs=0.015)  # slip_flat on (nearly) flat ground
    assert steep > flat + 0.03  # 30 % slope: much more slip
