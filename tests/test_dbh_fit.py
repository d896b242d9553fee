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


@pytest.mark.parametrize("arc", [90, 120])
def test_cylinder_fits_on_short_arcs_are_unbiased_and_within_their_own_sigma(rng, arc):
    """On 90-120 degree arcs the Cramer-Rao bound of the diameter is 2.5-4.7 mm for 500 points at 5 mm,
    so one fit cannot be held to 2 mm: the mean over 20 stems must be (A_LLS + C_NLS), and each error
    must stay within 4 of the fit's own standard errors."""
    errors, sigmas = [], []
    for _ in range(20):
        points, _ = make_cylinder(rng, 0.15, arc, rng.uniform(0, 15))
        fit = fit_one(points, rng, "A_LLS", "C_NLS")
        errors.append(2 * fit.radius[0] - 0.30)
        sigmas.append(2 * fit.radius_sigma[0])
    errors, sigmas = np.array(errors), np.array(sigmas)
    assert abs(errors.mean()) < 0.002
    assert np.all(np.abs(errors) < 4 * sigmas)
    assert 0.5 < np.mean(np.abs(errors) < sigmas) <= 1.0


def test_a_lls_axis_recovers_the_tilt_that_a_n_ignores(rng):
    points, true_axis = make_cylinder(rng, 0.2, 300, 12, n=1500, noise=0.002)
    normals = estimate_normals(points, 20)
    lls = fit_cylinder_batch(points[None], np.ones((1, 1500), bool), normals[None], axis_method="A_LLS", cylinder_method="none", rng=rng)
    vertical = fit_cylinder_batch(points[None], np.ones((1, 1500), bool), None, axis_method="A_N", cylinder_method="none", rng=rng)
    assert np.degrees(np.arccos(abs(lls.axis[0] @ true_axis))) < 2.0
    assert np.allclose(vertical.axis[0], [0, 0, 1])
    assert abs(2 * lls.radius[0] - 0.4) < 0.003
