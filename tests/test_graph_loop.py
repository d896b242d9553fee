"""Constellation matching: true revisits found, false and ambiguous ones refused."""

from __future__ import annotations

import numpy as np

from slam.graph.config import LoopConfig
from slam.graph.loop import fit_rigid_2d, match_constellation, rotation_2d

CONFIG = LoopConfig()


def _forest(rng, n=80, size=30.0):
    xy = rng.uniform(0, size, (n, 2))
    radius = rng.uniform(0.08, 0.25, n)
    return xy, radius


def _drifted_view(rng, xy, radius, centre, yaw, shift, noise=0.03):
    near = np.flatnonzero(np.linalg.norm(xy - centre, axis=1) < 8.0)
    moved = (xy[near] - centre) @ rotation_2d(yaw).T + centre + shift + rng.normal(0, noise, (len(near), 2))
    return near, moved, radius[near] + rng.normal(0, 0.005, len(near))


def test_fit_rigid_2d_recovers_a_transform(rng):
    src = rng.normal(0, 5, (10, 2))
    dst = src @ rotation_2d(0.4).T + np.array([1.0, -2.0])
    yaw, t = fit_rigid_2d(src, dst)
    assert abs(yaw - 0.4) < 1e-12 and np.allclose(t, [1.0, -2.0])


def test_a_drifted_revisit_is_matched_to_the_right_trees(rng):
    xy, radius = _forest(rng)
    centre = np.array([15.0, 15.0])
    truth, current, current_r = _drifted_view(rng, xy, radius, centre, yaw=0.08, shift=np.array([1.5, -0.8]))
    attempt = match_constellation(current, current_r, xy, radius, CONFIG, 0.05, rng, anchor_xy=centre)
    assert attempt.match is not None, attempt.reason
    pairs = attempt.match.pairs
    assert len(pairs) >= 0.8 * len(truth)
    assert all(truth[c] == o for c, o in pairs)
    assert attempt.match.rms_m < 0.08


def test_a_view_of_another_forest_is_refused(rng):
    xy, radius = _forest(rng)
    other_xy, other_r = _forest(np.random.default_rng(7))
    _, current, current_r = _drifted_view(rng, other_xy, other_r, np.array([15.0, 15.0]), 0.0, np.zeros(2))
    attempt = match_constellation(current, current_r, xy, radius, CONFIG, 0.05, rng)
    assert attempt.match is None
    assert attempt.reason in {"too_few_inliers", "ambiguous", "residual_too_large"}


def test_a_regular_plantation_with_equal_stems_is_ambiguous_not_guessed(rng):
    gx, gy = np.meshgrid(np.arange(0, 30, 2.5), np.arange(0, 30, 2.5))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    radius = np.full(len(xy), 0.10)
    centre = np.array([15.0, 15.0])
    _, current, current_r = _drifted_view(rng, xy, radius, centre, 0.0, np.array([0.6, 0.3]), noise=0.02)
    attempt = match_constellation(current, current_r, xy, radius, CONFIG, 0.05, rng, anchor_xy=centre)
    assert attempt.match is None and attempt.reason == "ambiguous"


def test_too_few_trunks(rng):
    xy, radius = _forest(rng)
    attempt = match_constellation(xy[:2], radius[:2], xy, radius, CONFIG, 0.05, rng)
    assert attempt.match is None and attempt.reason == "too_few_trunks"
