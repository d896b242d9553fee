"""Real TLS stems (shared/data/real-stems): the default method on real bark, branches and occlusion.

These scans have no tape DBH; the pine's reference is the agreement of independent circle fits at
z 1.25-1.35 m (about 25.3 cm, see the folder's README). The spruce and the lidR slice are robustness cases.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dbh.config import DbhConfig
from dbh.estimate import TreeBox, estimate_trees
from dbh.fit import fit_circle_hyper
from dbh.ground import GroundModel, build_dtm
from dbh.io import read_map
from dbh.segment import detect_trunks

STEMS = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-stems"
if not STEMS.is_dir():
    STEMS = Path("/work/shared/data/real-stems")
pytestmark = pytest.mark.skipif(not STEMS.is_dir(), reason="shared/data/real-stems is not available")


def whole_cloud_box(points):
    return [TreeBox(1, *(points.min(axis=0) - 0.01), *(points.max(axis=0) + 0.01))]


@pytest.fixture(scope="module")
def pine():
    return read_map(STEMS / "TreeLS_pine.laz").points


def test_pine_default_method_gives_25_3_cm(pine):
    result = estimate_trees(pine, whole_cloud_box(pine), GroundModel.flat_ground(0.0))[0]
    assert result.status == "ok"
    assert result.dbh_m == pytest.approx(0.253, abs=0.003)
    assert 0.0005 < result.dbh_sigma_m < 0.01
    # and the naive Hyper fit on the README's 10 cm slice agrees (the independent reference)
    thin = pine[(pine[:, 2] > 1.25) & (pine[:, 2] < 1.35)]
    assert 2 * fit_circle_hyper(thin[:, :2])[2] == pytest.approx(0.253, abs=0.002)


@pytest.mark.parametrize("axis,cylinder", [("A_LLS", "none"), ("A_N", "none"), ("A_LLS", "C_NLS"), ("A_N", "C_NLSN")])
def test_pine_every_method_agrees(pine, axis, cylinder):
    cfg = DbhConfig(axis=axis, cylinder=cylinder)
    result = estimate_trees(pine, whole_cloud_box(pine), GroundModel.flat_ground(0.0), cfg)[0]
    assert result.dbh_m == pytest.approx(0.253, abs=0.004)


def test_pine_is_detected_automatically(pine):
    detections = detect_trunks(pine, height_normalized=True)
    assert len(detections) == 1
    assert detections[0].dbh_m == pytest.approx(0.253, abs=0.01)


def test_spruce_with_branches_does_not_blow_up():
    """Whorls of branches at breast height: a naive fit says 1.5 m; ours refuses or stays plausible."""
    spruce = read_map(STEMS / "TreeLS_spruce.laz").points
    naive = 2 * fit_circle_hyper(spruce[(spruce[:, 2] > 1.0) & (spruce[:, 2] < 1.6)][:, :2])[2]
    assert naive > 1.0  # the case is hard, as the README says
    for cfg in (DbhConfig(), DbhConfig(axis="A_LLS", cylinder="C_NLSN"), DbhConfig(n_cyls=3, slice_thickness_m=0.4)):
        result = estimate_trees(spruce, whole_cloud_box(spruce), GroundModel.flat_ground(0.0), cfg)[0]
        assert result.status in ("ok", "fit_failed")
        if result.status == "ok":
            assert 0.05 < result.dbh_m < 0.6
        else:
            assert "disagree" in result.reason or "plausible" in result.reason
    for d in detect_trunks(spruce, height_normalized=True):
        assert d.dbh_m < 0.6


def test_lidr_slice_with_a_branch_ransac_rejects_it():
    points = read_map(STEMS / "lidR_dbh.laz").points
    naive = 2 * fit_circle_hyper(points[:, :2])[2]
    # breast height = the slice's middle, 10 cm thick, one cylinder: only RANSAC stands between the branch and the fit
    ground = GroundModel.flat_ground(float(points[:, 2].mean()) - 1.3)
    box = whole_cloud_box(points)
    one = estimate_trees(points, box, ground, DbhConfig(slice_thickness_m=0.1, n_cyls=1))[0]
    five = estimate_trees(points, box, ground, DbhConfig(slice_thickness_m=0.1))[0]
    assert naive > 0.5
    assert one.status == "ok" and 0.25 < one.dbh_m < 0.32
    assert five.status == "ok" and abs(five.dbh_m - one.dbh_m) < 0.01


def test_pine_plot_ground_and_trunks():
    """The 10 x 10 m plot is not height-normalised (z 49 to 69 m): the DTM must find the ground."""
    plot = read_map(STEMS / "TreeLS_pine_plot.laz").points
    ground = build_dtm(plot)
    heights = ground.height_above_ground(plot)
    assert np.percentile(heights, 1) > -0.3
    detections = detect_trunks(plot, ground)
    assert len(detections) >= 8
    dbh = np.array([d.dbh_m for d in detections])
    assert np.all((dbh > 0.05) & (dbh < 0.6))
