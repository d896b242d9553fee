"""Pose refinement on the map's stems (``slam.stem_alignment``): Jacobian, a known smooth pose error removed, the
true poses left alone, and too little to fit leaves the poses as they are."""

from __future__ import annotations

import numpy as np
import pytest

from slam.stem_alignment import StemModel, _Problem, align_on_stems, ray_range_error


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = x, y
    return T


def _scene(range_sigma_m: float, seed: int = 1):
    """A 20 s drive past 32 stems (radii 6-15 cm) at 1 m/s, scans at 10 Hz that each see the stems within 12 m on
    their near side with range noise along the rays; the estimated poses carry a smooth error (5 / 4 mm, 1 mrad)."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(-2, 22, 3.0), np.array([-6, -3, 3, 6.0]))
    centers = np.column_stack([gx.ravel(), gy.ravel()]) + rng.normal(0, 0.3, (gx.size, 2))
    radii = rng.uniform(0.06, 0.15, len(centers))
    stamps = np.arange(0, 20, 0.1)
    truth = {float(t): _pose(t, 0.3 * np.sin(t / 5), 0.06 * np.cos(t / 5)) for t in stamps}
    estimated = {}
    for t, T in truth.items():
        ex, ey, eyaw = 0.005 * np.sin(2 * np.pi * t / 8), 0.004 * np.cos(2 * np.pi * t / 6), 0.001 * np.sin(2 * np.pi * t / 10)
        P = T.copy()
        P[:3, :3] = _pose(0, 0, eyaw)[:3, :3] @ T[:3, :3]
        P[:2, 3] += [ex, ey]
        estimated[t] = P
    clouds = []
    for t, T in truth.items():
        points = []
        for c, r in zip(centers, radii):
            v = c - T[:2, 3]
            if np.linalg.norm(v) > 12:
                continue
            angle = np.arctan2(-v[1], -v[0]) + rng.uniform(-1.2, 1.2, 60)
            p = np.column_stack([c[0] + r * np.cos(angle), c[1] + r * np.sin(angle), rng.uniform(0.9, 1.7, 60)])
            ray = p[:, :2] - T[:2, 3]
            p[:, :2] += ray / np.linalg.norm(ray, axis=1)[:, None] * rng.normal(0, range_sigma_m, (60, 1))
            points.append(p)
        world = np.concatenate(points)
        clouds.append((t, (world - T[:3, 3]) @ T[:3, :3]))
    stems = StemModel(centers + rng.normal(0, 0.005, centers.shape), np.full(len(centers), 1.3),
                      np.zeros((len(centers), 2)), radii + rng.normal(0, 0.005, len(radii)))
    return truth, estimated, clouds, stems, radii


def _relative_error_mm(poses: dict, truth: dict) -> float:
    """RMS horizontal position error after removing its mean (the fit's gauge), mm."""
    e = np.array([poses[t][:2, 3] - truth[t][:2, 3] for t in truth])
    return 1000 * float(np.sqrt(np.mean(np.sum((e - e.mean(axis=0)) ** 2, axis=1))))


def test_jacobian_matches_numerical_differentiation():
    rng = np.random.default_rng(0)
    n = 60
    stems = StemModel(np.array([[3.0, 0.5], [0.0, 4.0], [-3, -2.0]]), np.full(3, 1.3), rng.normal(0, 0.05, (3, 2)),
                      np.array([0.1, 0.15, 0.08]))
    stem = rng.integers(0, 3, n)
    sensor = rng.normal(0, 0.3, (n, 2))
    base = sensor + rng.normal(0, 0.2, (n, 2))
    c = stems.center_xy[stem]
    d = (c - sensor) / np.linalg.norm(c - sensor, axis=1)[:, None]
    angle = np.arctan2(-d[:, 1], -d[:, 0]) + rng.uniform(-0.5, 0.5, n)
    xy = c + stems.radius[stem][:, None] * np.column_stack([np.cos(angle), np.sin(angle)]) + rng.normal(0, 0.01, (n, 2))
    problem = _Problem(xy, rng.uniform(0.9, 1.7, n), base, sensor, rng.integers(0, 4, n), rng.uniform(0, 1, n), stem,
                       rng.uniform(1, 5, n), 5, stems, (0.02, 0.02, 0.002), (0.002, 0.002, 0.0005), 0.003)
    x = problem.initial() + rng.normal(0, 0.01, problem.n_params)
    analytic = problem.jacobian(x).toarray()
    numeric = np.zeros_like(analytic)
    h = 1e-7
    for k in range(problem.n_params):
        step = np.zeros(problem.n_params)
        step[k] = h
        numeric[:, k] = (problem.residuals(x + step) - problem.residuals(x - step)) / (2 * h)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-4 * np.abs(numeric).max())


def test_ray_range_error_is_the_range_noise():
    """A return 7 mm beyond where its ray meets the circle reads +7 mm, whatever its incidence."""
    sensor = np.zeros((3, 2))
    centre = np.array([[5.0, 0.0]] * 3)
    across = np.array([0.0, 0.05, -0.08])
    hit = 5.0 - np.sqrt(0.1**2 - across**2)
    u = np.column_stack([hit, across]) / np.hypot(hit, across)[:, None]
    points = u * (np.hypot(hit, across) + 0.007)[:, None]
    error, closest, _ = ray_range_error(points, sensor, centre, np.full(3, 0.1))
    np.testing.assert_allclose(error, 0.007, atol=2e-4)
    np.testing.assert_allclose(closest, -5.0 * u[:, 1], atol=1e-9)  # the ray's closest approach to the axis, signed


@pytest.mark.parametrize("range_sigma_m, at_most_mm", [(0.005, 1.2), (0.02, 2.0)])
def test_a_smooth_pose_error_is_removed(range_sigma_m, at_most_mm):
    truth, estimated, clouds, stems, radii = _scene(range_sigma_m)
    before = _relative_error_mm(estimated, truth)
    result = align_on_stems(clouds, estimated, stems)
    assert result.stats["applied"] and result.stats["stems"] == len(radii)
    assert before > 4.0
    assert _relative_error_mm(result.poses_by_stamp, truth) < at_most_mm
    assert np.sqrt(np.mean((result.stems.radius - radii) ** 2)) < 0.0025  # the stems' radii come out within 2.5 mm


def test_the_true_poses_stay():
    truth, _, clouds, stems, _ = _scene(0.02, seed=2)
    result = align_on_stems(clouds, truth, stems)
    assert _relative_error_mm(result.poses_by_stamp, truth) < 1.0


def test_too_few_stems_leave_the_poses_as_they_are():
    truth, estimated, clouds, stems, _ = _scene(0.005)
    two = StemModel(stems.center_xy[:2], stems.breast_z[:2], stems.lean[:2], stems.radius[:2])
    result = align_on_stems(clouds, estimated, two)
    assert not result.stats["applied"]
    assert all(np.array_equal(result.poses_by_stamp[t], estimated[t]) for t in estimated)


def test_the_point_gates_choose_fewer_points_and_still_reduce_the_error():
    """``gate_m`` and ``max_incidence_deg`` (the benchmarks' variants) narrow the points the fit uses: on 2 cm of range
    noise a 2.5 cm gate keeps fewer than 90 % of the 4 cm gate's points, a 20 degree cone fewer than 35 degrees', and
    each still removes more than 30 % of the smooth pose error (the 2.5 cm gate cuts this noise unevenly)."""
    truth, estimated, clouds, stems, _ = _scene(0.02)
    before = _relative_error_mm(estimated, truth)
    default = align_on_stems(clouds, estimated, stems, max_points_per_stem=10**6)
    for narrower in ({"gate_m": 0.025}, {"max_incidence_deg": 20.0}):
        result = align_on_stems(clouds, estimated, stems, max_points_per_stem=10**6, **narrower)
        assert result.stats["applied"] and result.stats["points"] < 0.9 * default.stats["points"], (narrower, result.stats)
        assert _relative_error_mm(result.poses_by_stamp, truth) < 0.7 * before, narrower  # 2.5 cm: 4.5 -> 2.7 mm
