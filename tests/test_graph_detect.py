"""The DBH library's detector as the back end's trunk detector, on a synthetic plot."""

from __future__ import annotations

import numpy as np
import pytest

from dbh.synthetic import make_forest
from slam.graph.detect import make_dbh_detector
from treeslam.config import config_from_dict


def test_detections_are_axis_points_at_breast_height_with_radius_and_covariance():
    points, trees = make_forest(n_trees=12, size_m=16.0, seed=4, max_lean_deg=0.0, n_shrubs=5)
    centre = np.array([8.0, 8.0, 0.0])
    detect = make_dbh_detector(config_from_dict({}))
    found = detect(points - centre, 0.0)  # the plot around a vehicle at its centre
    truth = np.array([[t.x, t.y] for t in trees]) - centre[:2]
    assert len(found) >= 0.75 * len(trees)
    for d in found:
        distance = np.linalg.norm(truth - d.point_base[:2], axis=1)
        i = int(distance.argmin())
        assert distance[i] < 0.05
        assert abs(2 * d.radius - trees[i].dbh_m) < 0.03
        assert abs(d.height_above_ground - 1.3) < 0.05
        assert d.covariance_xy.shape == (2, 2) and np.all(np.linalg.eigvalsh(d.covariance_xy) >= 0)


def test_an_empty_or_tiny_cloud_gives_no_detections():
    detect = make_dbh_detector(config_from_dict({}))
    assert detect(np.zeros((0, 3)), 0.0) == []
    assert detect(np.random.default_rng(0).normal(size=(20, 3)), 0.0) == []


def test_band_candidates_hold_every_band_point_of_a_sloped_plot():
    """The pre-crop handed to ``detect_trunks`` loses no point of the band, and drops most of the cloud."""
    from dbh.ground import build_dtm
    from slam.graph.detect import band_candidates

    points, _ = make_forest(n_trees=12, size_m=16.0, seed=4, max_lean_deg=0.0, n_shrubs=5)
    points = points + np.c_[np.zeros((len(points), 2)), 0.15 * points[:, 0] - 0.05 * points[:, 1]]  # an 8.5 deg slope
    ground = build_dtm(points[::4])
    hag = ground.height_above_ground(points)
    in_band = points[(hag >= 1.0) & (hag <= 2.0)]
    kept = band_candidates(points, ground, 1.0, 2.0)
    kept_rows = {tuple(p) for p in kept.tolist()}
    assert all(tuple(p) in kept_rows for p in in_band.tolist())
    assert len(in_band) <= len(kept) < 0.3 * len(points)  # measured: 15 %


def _one_sided_trunk(radius: float, distance: float, noise_m: float, seed: int) -> np.ndarray:
    """A vertical trunk at (distance, 0) seen from the origin: only its facing half, plus flat ground (base frame, m)."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(np.pi / 2, 3 * np.pi / 2, 4000)  # the half of the stem that faces the origin
    z = rng.uniform(0.0, 3.0, len(angle))
    r = radius + rng.normal(0.0, noise_m, len(angle))
    stem = np.c_[distance + r * np.cos(angle), r * np.sin(angle), z]
    g = np.mgrid[-2:12:0.1, -6:6:0.1].reshape(2, -1).T
    ground = np.c_[g, rng.normal(0.0, 0.005, len(g))]
    return np.vstack([stem, ground])


def test_a_one_sided_arc_reports_its_quality_and_a_fit_sigma_larger_along_the_line_of_sight():
    detect = make_dbh_detector(config_from_dict({}))
    found = detect(_one_sided_trunk(0.12, 6.0, 0.003, seed=3), 0.0)
    assert len(found) == 1
    d = found[0]
    assert d.point_base[0] == pytest.approx(6.0, abs=0.02) and abs(d.point_base[1]) < 0.02
    assert 150.0 <= d.arc_deg <= 200.0  # half a stem
    assert d.n_points > 50
    assert 0.5 * 0.003 < d.rms_m < 2.0 * 0.003
    sigma_los, sigma_across = np.sqrt(np.diag(d.covariance_xy))  # the line of sight is the base's x here
    assert sigma_los > 1.5 * sigma_across  # a half arc places its centre worst along the line of sight
