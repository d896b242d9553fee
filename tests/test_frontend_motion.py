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
