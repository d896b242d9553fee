"""dbh_sigma_m is honest: it covers the true errors as a standard deviation should (bench/dbh_sigma.py for the figures)."""

from __future__ import annotations

import numpy as np
import pytest

from dbh.config import DbhConfig
from dbh.estimate import TreeBox, estimate_trees
from dbh.fit import roundness_sensitivity
from dbh.ground import GroundModel, build_dtm
from dbh.synthetic import stem_points


@pytest.fixture(scope="module")
def short_drive():
    """A 20 s truth-pose drive through the young site at 1 m/s (seed 3: neither the calibration nor the benchmark's held-out seed)."""
    from dbh.evaluate import min_observation_distance
    from sim import truth_map

    tm = truth_map("young", "loop", speed=1.0, seed=3, duration=20.0, scan_stride=4)
    trees = tm.trees_array()
    distance = min_observation_distance(np.column_stack([trees["x_bh"], trees["y_bh"]]), tm.poses[:, :3, 3])
    trees = trees[(distance <= 10.0) & (trees["dbh_m"] >= 0.10)]
    return tm.points.astype(float), trees


def test_sigma_covers_the_errors_on_a_simulated_truth_pose_map(short_drive):
    """About 68 % of |error| within 1 sigma and 95 % within 2 sigma (Gaussian: 68.3 % / 95.4 %).

    48 trees, most seen from one side. Today 87 % / 98 % (46 ok trees; the fit's range-noise correction took the
    one-sided bias from -0.68 to -0.14 cm here, and bench/dbh_sigma.py's pooled 30 s drives now sit at 64-68 % /
    94 %); 75 % / 98 % without that correction; the sigma before issue 3's fix gave 60 % / 90 % here (and
    37 % / 70 % over the 30 s drives of bench/dbh_sigma.py), which the 2-sigma bound rejects. On 46 trees one
    standard deviation of the 1-sigma share is 7 points: the band is 68 % -2 / +3 of them.
    """
    points, trees = short_drive
    half = trees["dbh_m"] / 2 + 0.25
    boxes = [TreeBox(int(t["tree_id"]), t["x_bh"] - h, t["y_bh"] - h, t["z_ground"] - 1.0, t["x_bh"] + h, t["y_bh"] + h,
                     t["z_ground"] + 4.0) for t, h in zip(trees, half)]
    results = estimate_trees(points, boxes, build_dtm(points), DbhConfig())
    ok = np.array([r.status == "ok" for r in results])
    assert ok.sum() >= 40
    z = np.abs(np.array([r.dbh_m for r in results]) - trees["dbh_m"])[ok] / np.array([r.dbh_sigma_m for r in results])[ok]
    assert 0.55 <= np.mean(z <= 1.0) <= 0.90
    assert np.mean(z <= 2.0) >= 0.93


def test_roundness_sensitivity_vanishes_all_around_and_matches_an_oval_stem_on_an_arc(rng):
    """Linearised sensitivity of the radius to ovality (n = 2) against real C_NLS fits of oval stems."""
    from dbh.fit import fit_cylinder_batch

    def arc_points(arc_deg, n=600):
        theta = rng.uniform(0, np.radians(arc_deg), n)
        return theta, rng.uniform(-0.3, 0.3, n)

    vertical, origin = np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3))
    for arc_deg, expected in ((360, 0.0), (180, 1.0), (90, 1.8)):
        theta, z = arc_points(arc_deg)
        cloud = np.column_stack([0.15 * np.cos(theta), 0.15 * np.sin(theta), z])[None]
        sens = roundness_sensitivity(cloud, np.ones((1, len(z)), bool), vertical, origin, harmonics=(2,))[0]
        assert sens == pytest.approx(expected, abs=0.1)
        # 100 oval stems (3 % ovality, random orientation) fitted over that arc
        errors = []
        for _ in range(100):
            phi = rng.uniform(0, np.pi)
            r = 0.15 * (1 + 0.03 * np.cos(2 * (theta - phi)))
            oval = np.column_stack([r * np.cos(theta), r * np.sin(theta), z])[None]
            fit = fit_cylinder_batch(oval, np.ones((1, len(z)), bool), None, cylinder_method="C_NLS", rng=rng)
            errors.append(fit.radius[0] / 0.15 - 1.0)
        assert np.sqrt(np.mean(np.square(errors))) / 0.03 == pytest.approx(sens, abs=0.1 + 0.1 * sens)


def test_a_doubled_stem_gets_a_sigma_that_covers_its_error(rng):
    """A stem mapped twice, 4 cm apart (a misregistered second pass from the same side): its thick
    shell widens sigma to cover its error; the sharp stem's sigma stays small."""
    box = [TreeBox(1, -1.0, -1.0, -1.0, 1.0, 1.0, 4.0)]
    ground = GroundModel.flat_ground(0.0)
    # exact cylinders, 5 mm noise (a sharp shell of about 5 mm): no out-of-roundness, a 6 mm sensor floor
    config = DbhConfig(out_of_roundness=0.0, surface_noise_m=0.006)
    sharp = stem_points(rng, np.zeros(3), 0.30, 0.0, 0.0, 3000, 200, 0.005, (0.9, 1.7))
    second = stem_points(rng, np.array([0.03, 0.03, 0.0]), 0.30, 0.0, 0.0, 3000, 200, 0.005, (0.9, 1.7))
    one = estimate_trees(sharp, box, ground, config)[0]
    two = estimate_trees(np.concatenate([sharp, second]), box, ground, config)[0]
    assert one.status == two.status == "ok"
    assert abs(one.dbh_m - 0.30) < 2 * one.dbh_sigma_m < 0.006
    assert two.dbh_sigma_m > 2 * one.dbh_sigma_m
    assert abs(two.dbh_m - 0.30) < 2 * two.dbh_sigma_m
