"""Automatic trunk detection: precision and recall on a synthetic plot with shrubs, branches and leaning stems."""

from __future__ import annotations

import numpy as np
import pytest

from dbh.estimate import estimate_trees
from dbh.evaluate import match_trees
from dbh.ground import build_dtm
from dbh.segment import boxes_from_detections, detect_trunks
from dbh.synthetic import make_forest
from treeslam.errors import InputError


@pytest.fixture(scope="module")
def plot():
    points, trees = make_forest(n_trees=80, size_m=40.0, seed=11, max_lean_deg=15.0, n_shrubs=80, ground_density=30)
    return points, trees, build_dtm(points)


def breast_height_xy(trees):
    out = []
    for t in trees:
        shift = 1.5 * np.tan(np.radians(t.lean_deg))
        out.append([t.x + shift * np.cos(t.lean_azimuth), t.y + shift * np.sin(t.lean_azimuth)])
    return np.array(out)


def test_detection_precision_and_recall(plot):
    points, trees, ground = plot
    detections = detect_trunks(points, ground)
    truth_xy = breast_height_xy(trees)
    t_idx, d_idx = match_trees(np.array([d.center[:2] for d in detections]), truth_xy, 0.5)
    precision = len(t_idx) / len(detections)
    recall = len(t_idx) / len(trees)
    assert precision >= 0.95
    assert recall >= 0.9
    radius_error = np.array([2 * detections[j].radius_m - trees[i].dbh_m for i, j in zip(t_idx, d_idx)])
    assert np.median(np.abs(radius_error)) < 0.01
    offsets = np.linalg.norm(np.array([detections[j].center[:2] for j in d_idx]) - truth_xy[t_idx], axis=1)
    assert np.median(offsets) < 0.05
    for d in detections:
        assert abs(np.linalg.norm(d.axis) - 1) < 1e-9 and d.axis[2] > 0.9
        assert d.position_covariance.shape == (3, 3)
        assert np.all(np.linalg.eigvalsh(d.position_covariance) >= -1e-12)
        assert 0 <= d.quality <= 1 and d.radius_sigma_m > 0


def test_leaning_stems_get_their_axis(plot):
    points, trees, ground = plot
    detections = detect_trunks(points, ground)
    truth_xy = breast_height_xy(trees)
    t_idx, d_idx = match_trees(np.array([d.center[:2] for d in detections]), truth_xy, 0.5)
    lean_true = np.array([trees[i].lean_deg for i in t_idx])
    lean_found = np.array([np.degrees(np.arccos(detections[j].axis[2])) for j in d_idx])
    strong = lean_true > 8
    assert strong.sum() >= 5
    assert np.median(np.abs(lean_found[strong] - lean_true[strong])) < 3.0


def test_detected_trunks_feed_the_dbh_estimate(plot):
    points, trees, ground = plot
    boxes = boxes_from_detections(detect_trunks(points, ground))
    results = estimate_trees(points, boxes, ground)
    truth_xy = breast_height_xy(trees)
    t_idx, e_idx = match_trees(np.array([[r.x, r.y] for r in results]), truth_xy, 0.5)
    errors = np.array([results[j].dbh_m - trees[i].dbh_m for i, j in zip(t_idx, e_idx) if results[j].status == "ok"])
    assert len(errors) >= 0.9 * len(t_idx)
    assert np.sqrt(np.mean(errors**2)) < 0.01


def test_shrubs_alone_are_not_trunks(rng):
    xy = rng.uniform(0, 10, (20000, 2))
    ground = np.column_stack([xy, np.zeros(20000)])
    shrubs = []
    for c in rng.uniform(1, 9, (15, 2)):
        blob = c + rng.normal(0, 0.3, (400, 2))
        shrubs.append(np.column_stack([blob, rng.uniform(0.1, 2.0, 400)]))
    assert detect_trunks(np.concatenate([ground, *shrubs])) == []


def test_bad_input():
    with pytest.raises(InputError):
        detect_trunks(np.zeros((0, 3)))
    with pytest.raises(InputError):
        detect_trunks(np.zeros((10, 2)))
    assert detect_trunks(np.random.default_rng(0).uniform(0, 1, (50, 3)), height_normalized=True) == []
