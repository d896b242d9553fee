"""Tape correction (dbh.bark): synthetic stems with a known bark relief and a known tape DBH."""

from __future__ import annotations

import numpy as np
import pytest

from dbh.bark import (
    RELIEF_WINDOW_SHELLS,
    TABLE_RELATIVE_SD,
    TABLE_RIDGES,
    TAPE_EXCESS_TABLE,
    bark_relief,
    hull_perimeter,
    relief_profile,
    relief_transfer,
    shrink_relief,
    simulate_tape_excess,
    tape_excess,
    truncation_gain,
)
from dbh.config import DbhConfig
from dbh.estimate import TreeSlices, fit_slices

RADIUS_M = 0.15
RIDGES = 32
RANGE_NOISE_M = 0.018
"""Along the rays; rays hit the stem evenly across its width: radial sd 14.7 mm, tangential 10.4 mm."""


def rough_stems(rng, n_stems: int, relief_sd: float, n_points: int = 6000):
    """Vertical stems of radius RADIUS_M, 5 m apart, with a relief linear in angle between RIDGES N(0, relief_sd^2)
    values, constant along the 0.6 m slice at breast height 1.3 m; seen from all around, range noise along
    the rays. Returns TreeSlices, each stem's tape DBH (convex hull perimeter / pi) and its excess over the
    diameter of the relief's mean circle, metres."""
    values = rng.normal(0.0, relief_sd, (n_stems, RIDGES))
    theta = rng.uniform(0, 2 * np.pi, (n_stems, n_points))
    z = 1.3 + rng.uniform(-0.3, 0.3, (n_stems, n_points))
    relief = np.stack([relief_profile(values[i : i + 1], theta[i])[0] for i in range(n_stems)])
    sin_incidence = rng.uniform(-1, 1, (n_stems, n_points))
    eps = rng.normal(0.0, RANGE_NOISE_M, (n_stems, n_points))
    rad = RADIUS_M + relief + eps * np.sqrt(1 - sin_incidence**2)
    ang = theta + eps * sin_incidence / RADIUS_M
    x0 = 5.0 * np.arange(n_stems)[:, None]
    pts = np.stack([x0 + rad * np.cos(ang), rad * np.sin(ang), z], axis=-1).reshape(-1, 3)
    index = np.repeat(np.arange(n_stems), n_points)
    fine = 2 * np.pi * (np.arange(RIDGES * 16) + 0.5) / (RIDGES * 16)
    profile = relief_profile(values, fine)
    tape = hull_perimeter(RADIUS_M + profile, fine) / np.pi
    slices = TreeSlices(np.arange(1, n_stems + 1), np.column_stack([x0[:, 0], np.zeros(n_stems)]), np.zeros(n_stems),
                        np.full(n_stems, 1.3), pts, index, 0.6, [""] * n_stems, [""] * n_stems)
    return slices, tape, tape - 2 * (RADIUS_M + profile.mean(axis=1))


def test_hull_perimeter_of_a_circle_and_of_a_star():
    theta = 2 * np.pi * np.arange(720) / 720
    assert hull_perimeter(np.full((1, 720), 0.2), theta)[0] == pytest.approx(2 * np.pi * 0.2, rel=1e-4)
    # a star with deep notches: its hull is the regular pentagon of its tips
    star = np.where(np.arange(10) % 2 == 0, 1.0, 0.3)[None]
    tips = 2 * np.pi * np.arange(10) / 10
    assert hull_perimeter(star, tips)[0] == pytest.approx(10 * np.sin(np.pi / 5), rel=1e-3)


def test_the_excess_table_is_the_monte_carlo():
    k, s = list(TABLE_RIDGES).index(32), list(TABLE_RELATIVE_SD).index(0.03)
    assert simulate_tape_excess(0.03, 32, samples=150, seed=5) == pytest.approx(TAPE_EXCESS_TABLE[k, s], rel=0.08)
    assert np.all(np.diff(TAPE_EXCESS_TABLE, axis=1) > -1e-4)  # a rougher bark, a longer tape


def test_relief_estimate_of_known_bark(rng):
    slices, _, _ = rough_stems(rng, 30, 0.005)
    cfg = DbhConfig(tape_correction=False)
    res = fit_slices(slices, cfg)
    centers = np.array([[r.x, r.y, 1.3] for r in res])
    axes = np.array([r.axis for r in res])
    radii = np.array([r.dbh_m / 2 for r in res])
    radial_sd = RANGE_NOISE_M * np.sqrt(2 / 3)
    var, noise, share = bark_relief(slices.points, slices.tree_index, centers, axes, radii, np.full(30, 2.0 * radial_sd), rng)
    assert np.all(share > 0.9)
    blur = RANGE_NOISE_M / np.sqrt(3) / RADIUS_M
    expected = relief_transfer(RIDGES, blur) * truncation_gain(2.0) ** 2 * 0.005**2
    # the mean of 30 stems: the model within 25 % (its truncation gain is a Gaussian's, the radial part of noise
    # along rays spread evenly across the stem is a scale mixture whose +-2 sd window cuts less: +19 % measured)
    assert var.mean() == pytest.approx(expected, rel=0.25)
    assert np.sqrt(np.mean(noise) / 30) < 0.05 * expected
    # the stated noise: about the scatter of smooth stems' estimates
    smooth, _, _ = rough_stems(rng, 30, 0.0, n_points=2000)
    res = fit_slices(smooth, cfg)
    var0, noise0, _ = bark_relief(smooth.points, smooth.tree_index, np.array([[r.x, r.y, 1.3] for r in res]),
                                  np.array([r.axis for r in res]), np.array([r.dbh_m / 2 for r in res]),
                                  np.full(30, 2.0 * radial_sd), rng)
    assert np.std(var0) == pytest.approx(np.sqrt(np.mean(noise0)), rel=0.4)
    assert abs(np.mean(var0)) < 3 * np.sqrt(np.mean(noise0) / 30)


@pytest.mark.parametrize("relief_sd", [0.0, 0.005])
def test_corrected_dbh_is_the_tape(relief_sd):
    rng = np.random.default_rng(3)
    slices, tape, excess = rough_stems(rng, 30, relief_sd)
    off = np.array([r.dbh_m for r in fit_slices(slices, DbhConfig(tape_correction=False))])
    res = fit_slices(slices, DbhConfig(tape_correction=True, bark_visibility=1.0))
    on = np.array([r.dbh_m for r in res])
    added = on - off
    assert np.all(added >= 0)
    assert np.all([r.extra["tape_excess_m"] == pytest.approx(a) for r, a in zip(res, added)])
    if relief_sd == 0:
        assert np.mean(added) < 0.0005  # a smooth stem: under 0.05 cm added
        assert abs(np.mean(on - tape)) < 0.001
    else:
        assert np.mean(excess) > 0.005  # 5 mm of relief on 32 ridges: the tape is 0.5 cm longer than the mean circle
        assert np.mean(added) == pytest.approx(np.mean(excess), rel=0.2)
        assert np.mean(off - tape) < -0.005
        assert abs(np.mean(on - tape)) < 0.0015  # within 0.15 cm of the tape on average (0.07 cm is the fit's own)


def test_shrinkage_pulls_noisy_values_to_the_stand_mean():
    v = np.array([1.0, -1.0, 3.0, 1.0, np.nan]) * 1e-6
    s2 = np.full(5, (2e-6) ** 2)
    out = shrink_relief(v, s2)
    assert np.isnan(out[-1]) and np.all(out[:-1] >= 0)
    mean = 1e-6 * 1.0 / (1.0 + 1.0)  # the stand mean 1e-6 and its standard error 1e-6: shrunk by 1 / (1 + 1)
    assert np.allclose(out[:-1], mean)  # the noise is above the robust spread of the values: every stem gets the mean
    assert np.allclose(shrink_relief(v, np.full(5, 1e-20))[:-1], [1e-6, 0, 3e-6, 1e-6])  # exact values: kept, clipped
    # a stand mean that is not measurably positive gives (almost) nothing, a single stem is shrunk the same way
    assert shrink_relief(np.array([0.2e-6, -0.1e-6, 0.1e-6]), np.full(3, 1e-12)).max() < 0.02e-6
    assert shrink_relief(np.array([1e-6]), np.array([1e-12]))[0] == pytest.approx(0.5e-6)


def test_a_one_off_excess_is_capped_at_the_stands_upper_quartile():
    from dbh.bark import STAND_EXCESS_QUANTILE, stand_capped

    # a stand of smooth stems and one that shows 1 cm (a stem the map blurred): it gets what the stand gets, none
    out = stand_capped(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, np.nan]))
    assert np.isnan(out[-1]) and np.all(out[:-1] == 0.0)
    # a rough-barked stand keeps its excess; only its top quarter is brought down to the quartile
    rough = np.linspace(0.002, 0.010, 9)
    capped = stand_capped(rough)
    assert STAND_EXCESS_QUANTILE == 0.75
    assert np.allclose(capped[:7], rough[:7]) and np.allclose(capped[7:], np.quantile(rough, 0.75))
    assert np.isnan(stand_capped(np.array([np.nan]))[0])


def test_excess_is_zero_without_relief_and_grows_with_it():
    r = np.full(4, RADIUS_M)
    ex = tape_excess(np.array([-1e-6, 0.0, 1e-6, 4e-6]), r, np.full(4, 0.015), 1.0)
    assert ex[0] == 0 and ex[1] == 0 and 0 < ex[2] < ex[3] < 0.02
    assert np.isnan(tape_excess(np.array([np.nan]), r[:1], r[:1], 1.0)[0])
    assert RELIEF_WINDOW_SHELLS > 1


def test_the_key_is_in_the_config():
    assert DbhConfig().tape_correction is True  # on: capped at the stand's upper quartile, smooth stands get none
    assert 0 < DbhConfig().bark_visibility <= 1
    with pytest.raises(ValueError):
        DbhConfig(bark_visibility=0.0)
