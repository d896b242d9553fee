"""DBH fitting library: circle fits against independent references, cylinders against known shapes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dbh.fit import (
    circles_from_three_points,
    estimate_normals,
    fit_circle_hyper,
    fit_circle_pratt,
    fit_circle_taubin,
    fit_circles,
    fit_cylinder_batch,
    pad_groups,
    ransac_circles,
)

GANDER_GOLUB_STREBEL = np.array([(1, 7), (2, 6), (5, 8), (7, 7), (9, 5), (3, 7)], float)


def random_arc(rng, n, arc, radius, center, noise):
    theta = rng.uniform(0, arc, n) + rng.uniform(0, 2 * np.pi)
    return center + radius * np.column_stack([np.cos(theta), np.sin(theta)]) + rng.normal(0, noise, (n, 2))


def test_hyper_on_the_gander_golub_strebel_points():
    xc, yc, r = fit_circle_hyper(GANDER_GOLUB_STREBEL)
    assert xc == pytest.approx(4.615482, abs=1e-6)
    assert yc == pytest.approx(2.807354, abs=1e-6)
    assert r == pytest.approx(4.827575, abs=1e-6)


def test_hyper_agrees_with_circle_fit_hyperSVD_on_random_arcs(rng):
    from circle_fit import hyperSVD

    worst = 0.0
    for _ in range(100):
        n = int(rng.integers(8, 400))
        xy = random_arc(rng, n, rng.uniform(0.3, 2 * np.pi), rng.uniform(0.05, 3.0), rng.normal(0, 20, 2), rng.uniform(1e-3, 0.05))
        ours = np.array(fit_circle_hyper(xy))
        theirs = np.array(hyperSVD(xy)[:3], float)
        worst = max(worst, float(np.max(np.abs(ours - theirs))))
    assert worst < 1e-9


def test_batched_fits_equal_one_by_one_fits_with_padding(rng):
    sets = [random_arc(rng, int(rng.integers(5, 60)), 3.0, 0.2, rng.normal(0, 5, 2), 0.005) for _ in range(12)]
    values = np.concatenate(sets)
    group = np.repeat(np.arange(len(sets)), [len(s) for s in sets])
    padded, mask, _ = pad_groups(values, group, len(sets))
    for method, single in (("hyper", fit_circle_hyper), ("pratt", fit_circle_pratt), ("taubin", fit_circle_taubin)):
        batch = fit_circles(padded, mask, method)
        for i, s in enumerate(sets):
            np.testing.assert_allclose([*batch.center[i], batch.radius[i]], single(s), atol=1e-9)


def test_pratt_and_taubin_are_exact_on_noise_free_points_and_differ_from_hyper_on_noisy_ones():
    theta = np.linspace(0, 2.0, 30)
    xy = np.column_stack([3 + 0.4 * np.cos(theta), -2 + 0.4 * np.sin(theta)])
    for fit in (fit_circle_hyper, fit_circle_pratt, fit_circle_taubin):
        np.testing.assert_allclose(fit(xy), (3, -2, 0.4), atol=1e-9)
    hyper, pratt = fit_circle_hyper(GANDER_GOLUB_STREBEL), fit_circle_pratt(GANDER_GOLUB_STREBEL)
    assert abs(hyper[2] - pratt[2]) > 0.05  # Pratt's radius is biased up on this short noisy arc


def test_degenerate_sets_are_flagged_not_raised():
    line = np.column_stack([np.linspace(0, 1, 10), np.zeros(10)])
    two = np.array([[0.0, 0.0], [1.0, 1.0]])
    padded, mask, _ = pad_groups(np.concatenate([line, two]), np.r_[np.zeros(10, int), np.ones(2, int)], 2)
    fit = fit_circles(padded, mask, "hyper")
    assert not fit.ok[1]
    assert not fit.ok[0] or fit.radius[0] > 1e3  # a line is a circle of huge radius at best
    with pytest.raises(ValueError, match="unknown circle fit"):
        fit_circles(padded, mask, "kasa")


def test_three_point_circle_and_ransac_reject_a_branch(rng):
    c, r = circles_from_three_points(np.array([1.0, 0]), np.array([0, 1.0]), np.array([-1.0, 0]))
    np.testing.assert_allclose(c, [0, 0], atol=1e-12)
    assert r == pytest.approx(1.0)
    stem = random_arc(rng, 300, 4.0, 0.15, np.array([2.0, 3.0]), 0.003)
    branch = np.column_stack([np.linspace(2.2, 3.0, 150), np.full(150, 3.05)]) + rng.normal(0, 0.005, (150, 2))
    xy = np.concatenate([stem, branch])
    inliers = ransac_circles(xy[None], np.ones((1, len(xy)), bool), 0.01, 100, rng)[0]
    assert inliers[:300].mean() > 0.95
    assert inliers[300:].mean() < 0.1
    naive = fit_circle_hyper(xy)
    robust = fit_circle_hyper(xy[inliers])
    assert abs(robust[2] - 0.15) < 0.003
    assert abs(naive[2] - 0.15) > 0.03


def test_pca_normals_of_a_cylinder_are_radial(rng):
    theta = rng.uniform(0, 2 * np.pi, 2000)
    z = rng.uniform(0, 1, 2000)
    points = np.column_stack([0.3 * np.cos(theta), 0.3 * np.sin(theta), z])
    normals = estimate_normals(points, 20)
    radial = np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    assert np.median(np.abs(np.sum(normals * radial, axis=1))) > 0.99


def make_cylinder(rng, radius, arc_deg, tilt_deg, n=500, noise=0.005, height=0.6):
    theta = rng.uniform(0, np.radians(arc_deg), n)
    z = rng.uniform(-height / 2, height / 2, n)
    points = np.column_stack([radius * np.cos(theta), radius * np.sin(theta), z]) + rng.normal(0, noise, (n, 3))
    rotation = Rotation.from_rotvec([np.radians(tilt_deg), 0, 0]) * Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)])
    return rotation.apply(points) + np.array([3.0, 4.0, 1.3]), rotation.apply([0, 0, 1.0])


def fit_one(points, rng, axis, cylinder):
    normals = estimate_normals(points, 20)
    return fit_cylinder_batch(points[None], np.ones((1, len(points)), bool), normals[None], axis_method=axis,
                              cylinder_method=cylinder, nls_iterations=20, rng=rng)


@pytest.mark.parametrize("cylinder", ["C_NLS", "C_NLSN"])
@pytest.mark.parametrize("axis", ["A_N", "A_LLS"])
def test_cylinder_fits_recover_tilted_cylinders_within_2mm(rng, axis, cylinder):
    """Arcs of 180 to 360 degrees, tilt 0 to 15 degrees, sigma 5 mm, 500 points.

    |diameter error| < 2 mm on arcs of 270-360 degrees; on 180-degree arcs the
    Cramer-Rao bound alone is 1.05 mm (1 sigma), so there the limit is 3 mm
    (about 3 sigma); the RMS over all cases must stay under 1 mm.
    """
    errors = []
    for arc in (180, 270, 360):
        for tilt in (0, 5, 10, 15):
            points, true_axis = make_cylinder(rng, 0.15, arc, tilt)
            fit = fit_one(points, rng, axis, cylinder)
            assert fit.ok[0]
            error = 2 * fit.radius[0] - 0.30
            assert abs(error) < (0.003 if arc == 180 else 0.002), (arc, tilt, error)
            assert np.degrees(np.arccos(min(1.0, abs(fit.axis[0] @ true_axis)))) < 2.0
            errors.append(error)
    assert np.sqrt(np.mean(np.square(errors))) < 0.001


def cramer_rao_diameter(radius, arc_deg, n, sigma, height=0.6, grid=4096):
    """Cramer-Rao bound (1 sigma) of the diameter of a cylinder fitted to ``n`` points, metres.

    The points are uniform over an arc of ``arc_deg`` and over ``height`` along the axis, with
    Gaussian radial noise ``sigma``; the model has the fit's five parameters (axis tilt u, v, axis
    point s, t, radius r), whose residual derivatives at a point (theta, z) are
    ``(z cos, z sin, cos, sin, 1)`` (signs aside). Fisher information F = n / sigma^2 E[J J^T] with
    the expectation over theta by the midpoint rule and over z exactly (E z = 0, E z^2 = h^2 / 12);
    bound = 2 sqrt((F^-1)_rr). Tangential noise has no first-order effect on the residual.
    """
    theta = (np.arange(grid) + 0.5) / grid * np.radians(arc_deg)
    c, s = np.cos(theta), np.sin(theta)
    circle = np.stack([c, s, np.ones_like(c)])
    info = np.zeros((5, 5))
    info[:2, :2] = height**2 / 12.0 * (np.stack([c, s]) @ np.stack([c, s]).T) / grid
    info[2:, 2:] = circle @ circle.T / grid
    info *= n / sigma**2
    return 2.0 * np.sqrt(np.linalg.inv(info)[4, 4])


CRB_MM = {90: 4.60, 120: 2.49, 180: 1.03, 270: 0.51, 360: 0.45}
"""The bound of ``cramer_rao_diameter(0.15, arc, 500, 0.005)``, mm (docs/dbh-methods.md)."""


@pytest.mark.parametrize("arc", sorted(CRB_MM))
@pytest.mark.parametrize("axis", ["A_LLS", "A_N"])
def test_cylinder_fits_reach_the_cramer_rao_bound(rng, axis, arc):
    """C_NLS from either axis on 150 cylinders (r 15 cm, 500 points, sigma 5 mm, tilt 0-15 deg) per arc.

    The diameter's Cramer-Rao bound is 4.60 / 2.49 / 1.03 / 0.51 / 0.45 mm on 90 / 120 / 180 / 270 /
    360 degree arcs: no unbiased fit can hold a 90-120 degree arc to 2 mm (1 sigma). Ours is
    efficient (RMS error within 0.85-1.2x the bound), unbiased (|mean| < 1 mm, 2.6 standard errors
    of the mean at 90 degrees), under 2 mm RMS wherever the bound is under 2 mm, and its own standard
    error is honest (about 68 % of the errors within it). A_N starts vertical and needs the A_LLS
    restart (``restart_from_normals``) on tall tilted short arcs; at 90 degrees up to 3 % of its
    fits may still land in a wrong minimum (more than 5 bounds off) or be refused, which the RMS leaves out.
    """
    bound = cramer_rao_diameter(0.15, arc, 500, 0.005)
    assert 1000 * bound == pytest.approx(CRB_MM[arc], abs=0.01)
    trials = 150
    clouds = [make_cylinder(rng, 0.15, arc, rng.uniform(0, 15))[0] for _ in range(trials)]
    points = np.stack(clouds)
    normals = np.stack([estimate_normals(p, 20) for p in clouds]) if axis == "A_LLS" else None
    fit = fit_cylinder_batch(points, np.ones(points.shape[:2], bool), normals, axis_method=axis,
                             cylinder_method="C_NLS", nls_iterations=20, rng=rng, restart_from_normals=True)
    errors = 2 * fit.radius - 0.30
    wild = ~(np.abs(errors) <= 5 * bound)  # a wrong minimum, or a fit refused as implausible (NaN)
    assert wild.mean() <= (0.03 if (axis == "A_N" and arc == 90) else 0.0)
    errors, sigmas = errors[~wild], 2 * fit.radius_sigma[~wild]
    rms = np.sqrt(np.mean(errors**2))
    assert 0.85 * bound < rms < 1.2 * bound, (arc, rms, bound)
    assert abs(errors.mean()) < 0.001
    if bound < 0.002:
        assert rms < 0.002
    assert 0.58 < np.mean(np.abs(errors) < sigmas) < 0.78


def test_a_lls_axis_recovers_the_tilt_that_a_n_ignores(rng):
    points, true_axis = make_cylinder(rng, 0.2, 300, 12, n=1500, noise=0.002)
    normals = estimate_normals(points, 20)
    lls = fit_cylinder_batch(points[None], np.ones((1, 1500), bool), normals[None], axis_method="A_LLS", cylinder_method="none", rng=rng)
    vertical = fit_cylinder_batch(points[None], np.ones((1, 1500), bool), None, axis_method="A_N", cylinder_method="none", rng=rng)
    assert np.degrees(np.arccos(abs(lls.axis[0] @ true_axis))) < 2.0
    assert np.allclose(vertical.axis[0], [0, 0, 1])
    assert abs(2 * lls.radius[0] - 0.4) < 0.003


def ray_cast_cylinder(rng, n_sets, radius, sigma, n=600, distance=6.0):
    """Vertical cylinders (axis through the origin) hit by horizontal rays from a sensor ``distance`` m away on -x,
    range noise along each ray: points (n_sets, n, 3) and the sensor position of every point."""
    sensor = np.array([-distance, 0.0])
    half = np.arcsin(radius / distance)
    azimuth = rng.uniform(-half, half, (n_sets, n)) * 0.999
    dirs = np.stack([np.cos(azimuth), np.sin(azimuth)], axis=-1)
    b = dirs @ sensor
    hit = -b - np.sqrt(b * b - (sensor @ sensor - radius**2))
    xy = sensor + dirs * (hit + rng.normal(0.0, sigma, hit.shape))[..., None]
    points = np.concatenate([xy, rng.uniform(-0.3, 0.3, (n_sets, n, 1))], axis=-1)
    views = np.broadcast_to(np.array([-distance, 0.0, 0.0]), points.shape)
    return points, views


def test_range_noise_along_the_rays_thins_a_half_arc_and_the_correction_removes_it(rng):
    """Noise along the rays (tangential at the silhouette) makes the geometric fit of a half arc about 2 sigma^2 / r
    thin (-1.5 mm at r 15 cm, sigma 1 cm); the corrected score removes it, with the rays or from the arc alone."""
    radius, sigma = 0.15, 0.01
    points, views = ray_cast_cylinder(rng, 40, radius, sigma)
    mask = np.ones(points.shape[:2], bool)
    common = dict(cylinder_method="C_NLS", eps=0.03, nls_iterations=20)
    plain = fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(1), **common)
    rays = fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(1), noise_correction=True, viewpoints=views,
                              noise_sigma=sigma, **common)
    arc = fit_cylinder_batch(points, mask, None, rng=np.random.default_rng(1), noise_correction=True, **common)
    assert plain.ok.all() and rays.ok.all() and arc.ok.all()
    assert -2.2e-3 < np.mean(plain.radius - radius) < -0.9e-3
    assert abs(np.mean(rays.radius - radius)) < 0.4e-3
    assert abs(np.mean(arc.radius - radius)) < 0.4e-3
    # the correction moves each fit by about the bias, not by its noise
    assert np.std(rays.radius - plain.radius) < 0.5e-3


def test_arc_noise_factors_are_the_rays_of_a_one_sided_arc_and_vanish_all_around(rng):
    from dbh.fit import arc_noise_factors, ray_noise_factors

    points, views = ray_cast_cylinder(rng, 1, 0.15, 0.0, n=400, distance=50.0)
    mask = np.ones(points.shape[:2], bool)
    vertical, origin = np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3))
    arc = arc_noise_factors(points, mask, vertical, origin, min_gap=np.radians(60))
    ray = ray_noise_factors(points, mask, views)
    cov_arc = np.einsum("kbmi,kbmj->bmij", arc, arc)
    cov_ray = np.einsum("kbmi,kbmj->bmij", ray, ray)
    assert np.abs(cov_arc - cov_ray).max() < 0.03
    # a stem seen all around, or from two opposite sides (two similar gaps at the flanks): no arc, no correction
    theta = rng.uniform(0, 2 * np.pi, 400)
    ring = np.column_stack([0.15 * np.cos(theta), 0.15 * np.sin(theta), np.zeros(400)])[None]
    assert not arc_noise_factors(ring, mask, vertical, origin, min_gap=np.radians(60)).any()
    both = np.concatenate([points[:, :200], points[:, :200] * np.array([-1.0, 1.0, 1.0])], axis=1)
    assert not arc_noise_factors(both, mask, vertical, origin, min_gap=np.radians(60)).any()


def test_range_noise_is_estimated_from_residuals_truncated_at_eps(rng):
    from dbh.fit import estimate_range_noise, ray_noise_factors

    points, views = ray_cast_cylinder(rng, 20, 0.15, 0.02, n=1000)
    radial = np.linalg.norm(points[..., :2], axis=-1) - 0.15
    kept = np.abs(radial) < 0.02  # what RANSAC with eps = sigma keeps around the true cylinder
    factors = ray_noise_factors(points, kept, views)
    sigma = estimate_range_noise(points, kept, np.tile([0.0, 0.0, 1.0], (20, 1)), np.zeros((20, 3)), np.full(20, 0.15),
                                 factors, 0.02)
    assert np.median(sigma) == pytest.approx(0.02, rel=0.1)
    assert np.sqrt(np.mean(radial[kept] ** 2)) < 0.7 * 0.02  # the truncated residuals alone would say much less


@pytest.mark.parametrize("method", ["hyper", "pratt", "taubin"])
def test_integer_weights_fit_the_circle_of_the_replicated_points(rng, method):
    """A point of weight k counts as k points: the weighted algebraic fit equals the fit on the points repeated."""
    xy = random_arc(rng, 60, 2.5, 0.12, np.array([0.3, -0.2]), 0.01)
    weights = rng.integers(1, 6, len(xy)).astype(float)
    weighted = fit_circles(xy[None], None, method, weights[None])
    repeated = fit_circles(np.repeat(xy, weights.astype(int), axis=0)[None], None, method)
    unweighted = fit_circles(xy[None], None, method)
    np.testing.assert_allclose(weighted.center, repeated.center, atol=1e-10)
    np.testing.assert_allclose(weighted.radius, repeated.radius, atol=1e-10)
    assert abs(weighted.radius[0] - unweighted.radius[0]) > 1e-5  # the weights do change the fit
    ones = fit_circles(xy[None], None, method, np.ones((1, len(xy))))
    np.testing.assert_allclose(ones.radius, unweighted.radius, atol=1e-12)


def test_integer_weights_fit_the_cylinder_of_the_replicated_points(rng):
    """The weighted C_NLS cylinder (and its covariance) equals the one fitted to the points repeated by their weights."""
    from dbh.fit import fit_cylinders_nls

    theta = rng.uniform(0, 2.0, 300)
    points = np.column_stack([0.15 * np.cos(theta), 0.15 * np.sin(theta), rng.uniform(-0.3, 0.3, 300)])
    points += rng.normal(0, 0.01, points.shape)
    weights = rng.integers(1, 5, len(points)).astype(float)
    start = (np.array([[0.02, 0.0, 1.0]]), np.array([[0.01, 0.01, 0.0]]), np.array([0.13]))
    weighted = fit_cylinders_nls(points[None], np.ones((1, len(points)), bool), *start, iterations=30, weights=weights[None])
    many = np.repeat(points, weights.astype(int), axis=0)
    repeated = fit_cylinders_nls(many[None], np.ones((1, len(many)), bool), *start, iterations=30)
    for a, b in zip(weighted, repeated):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
