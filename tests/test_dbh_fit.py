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
