"""The DBH library's detector as the back end's trunk detector, on a synthetic plot."""

from __future__ import annotations

import numpy as np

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
