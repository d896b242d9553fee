"""Motion prior and deskewing: known motions integrate exactly; deskewing sharpens trunks at 1 m/s."""

from __future__ import annotations

import numpy as np
import pytest

from frontend_support import simulate_drive, truth_pose
from slam.deskew import deskew_scan
from slam.motion import MotionPrior
from slam.types import ImuSample, OdomSample
from treeslam.geometry import se3, transform_points


def _prior(with_imu=True, with_odom=True, speed=1.0, yaw_rate=0.3):
    prior = MotionPrior()
    for t in np.arange(0, 2, 0.005):
        if with_imu:
            prior.add_imu(ImuSample(t, np.array([0, 0, yaw_rate]), np.array([0, 0, 9.81])))
    for t in np.arange(0, 2, 0.02):
        if with_odom:
            prior.add_odom(OdomSample(t, np.zeros(3), np.array([0, 0, 0, 1.0]), np.array([speed, 0, 0]), np.array([0, 0, yaw_rate])))
    return prior


@pytest.mark.parametrize("with_imu", [True, False])
def test_arc_motion_integrates_to_the_closed_form(with_imu):
    prior = _prior(with_imu=with_imu)
    T = prior.relative_motion(0.5, 1.5)
    expected = truth_pose(np.array([1.0]), 1.0, 0.3)[0]
    expected[:3, 3] -= [-10.0, 0, 0]  # truth_pose starts at (-10, 0)
    np.testing.assert_allclose(T[:3, 3], expected[:3, 3], atol=2e-4)
    np.testing.assert_allclose(T[:3, :3], expected[:3, :3], atol=1e-6)
    assert prior.last_sources == ("imu" if with_imu else "odom", "odom")


def test_backwards_query_is_the_inverse():
    prior = _prior()
    np.testing.assert_allclose(prior.relative_motion(1.5, 0.5) @ prior.relative_motion(0.5, 1.5), np.eye(4), atol=1e-9)


def test_constant_velocity_model_when_sensors_are_missing():
    prior = MotionPrior()
    step = se3(np.eye(3), [0.1, 0.0, 0.0])
    prior.set_constant_velocity(step, 0.1)
    np.testing.assert_allclose(prior.relative_motion(10.0, 10.05)[:3, 3], [0.05, 0, 0], atol=1e-9)
    assert prior.last_sources == ("cv", "cv")


def _trunk_spread(points_world, stems):
    """RMS distance (m) of points near breast height to the nearest true trunk surface."""
    sel = (points_world[:, 2] > 0.5) & (points_world[:, 2] < 3.0)
    p = points_world[sel, :2]
    d = np.linalg.norm(p[:, None, :] - stems[None, :, :2], axis=2) - stems[None, :, 2]
    nearest = np.abs(d).min(axis=1)
    on_trunk = nearest < 0.3
    return float(np.sqrt(np.mean(nearest[on_trunk] ** 2)))


def test_deskewing_reduces_the_spread_of_points_on_trunk_surfaces_at_1_m_s():
    drive = simulate_drive(duration=0.6, speed=1.0, yaw_rate=0.2, range_noise=0.005)
    prior = MotionPrior()
    for m in drive.imu:
        prior.add_imu(m)
    for m in drive.odom:
        prior.add_odom(m)
    T_base_lidar = se3(np.eye(3), [0, 0, 0.9])
    scan = drive.scans[3]
    T_world_base = truth_pose(np.array([scan.stamp - 100.0]), 1.0, 0.2)[0]
    sharp = transform_points(T_world_base, deskew_scan(scan.points, scan.times, scan.stamp, prior, T_base_lidar).astype(float))
    skewed = transform_points(T_world_base @ T_base_lidar, scan.points.astype(float))
    spread_sharp, spread_skewed = _trunk_spread(sharp, drive.stems), _trunk_spread(skewed, drive.stems)
    # a sweep at 1 m/s smears trunks by up to 10 cm; deskewed they are as sharp as the 5 mm range noise
    assert spread_skewed > 0.02
    assert spread_sharp < 0.01
    assert spread_sharp < 0.3 * spread_skewed


def test_buffered_rates_interpolate_as_over_the_whole_buffer_and_survive_a_checkpoint():
    rng = np.random.default_rng(3)
    prior = MotionPrior()
    stamps = np.cumsum(rng.uniform(0.001, 0.009, 3000))  # 15 s at irregular steps: the 5 s buffer compacts and moves
    rates = rng.normal(0.0, 0.5, (len(stamps), 3))
    for t, w in zip(stamps, rates):
        prior.add_imu(ImuSample(float(t), w, np.array([0.0, 0.0, 9.81])))
    prior.add_imu(ImuSample(float(stamps[10]), np.ones(3), np.zeros(3)))  # out of order: ignored
    kept = stamps >= stamps[-1] - 5.0
    np.testing.assert_array_equal(prior.gyro.t, stamps[kept])
    for query in (rng.uniform(stamps[-1] - 6.0, stamps[-1] + 1.0, 400), np.array([stamps[-1]]), np.array([stamps[-1] - 4.0])):
        expected = np.column_stack([np.interp(query, stamps[kept], rates[kept, i]) for i in range(3)])
        np.testing.assert_array_equal(prior.gyro.at(query), expected)
    inner = stamps[(stamps > stamps[-1] - 1.0) & (stamps < stamps[-1] - 0.5)]
    np.testing.assert_array_equal(prior.gyro.stamps_between(stamps[-1] - 1.0, stamps[-1] - 0.5), inner)
    resumed = MotionPrior()
    resumed.restore(prior.state())
    t1 = float(stamps[-1])
    np.testing.assert_array_equal(resumed.relative_motion(t1 - 0.3, t1 - 0.2), prior.relative_motion(t1 - 0.3, t1 - 0.2))


def test_deskewed_points_equal_a_per_point_transform_by_their_time_bins_pose():
    from scipy.spatial.transform import Rotation

    from slam.deskew import TIME_BIN_S, deskew_points
    from treeslam.geometry import interpolate_poses

    rng = np.random.default_rng(4)
    grid = np.linspace(10.0, 10.1, 21)
    poses = np.stack([se3(Rotation.from_rotvec([0.01 * k, -0.02 * k, 0.3 * k / 20]).as_matrix(), [0.05 * k, 0.01 * k, 0.0])
                      for k in range(len(grid))])
    T_base_lidar = se3(Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix(), [0.1, 0.0, 0.9])
    points = rng.uniform(-20.0, 20.0, (5000, 3)).astype(np.float32)
    times = rng.uniform(10.0, 10.1, 5000)  # unsorted
    out = deskew_points(points, times, grid, poses, T_base_lidar)
    bins = np.floor((times - times.min()) / TIME_BIN_S)
    per_point = interpolate_poses(grid, poses, times.min() + (bins + 0.5) * TIME_BIN_S) @ T_base_lidar
    expected = np.einsum("nij,nj->ni", per_point[:, :3, :3], points.astype(float)) + per_point[:, :3, 3]
    assert out.dtype == np.float32 and out.shape == (5000, 3) and out.flags.c_contiguous
    np.testing.assert_allclose(out, expected, atol=2e-5)  # float32 arithmetic on 20 m coordinates
