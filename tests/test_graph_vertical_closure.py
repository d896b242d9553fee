"""Loop closure in height (``loop.vertical_closure``): the trunk factors are 2D, so a front end that climbs goes
through a revisit unseen; the ground under the revisited trunks closes the loop in z too, and trunks that disagree
about the ground give no factor."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X
from test_graph_factors import _numerical_factor_jacobian, _random_pose

from slam.graph import GraphBackend, GraphConfig
from slam.graph.factors import height_difference_factor
from slam.graph.landmarks import TrunkDetection
from slam.graph.synthetic import LIDAR_ONLY, loop_scenario, run_scenario

CLIMB_PER_M = 0.004
"""The front end's height drift, metres per metre driven (a 4 mrad pitch error): 31 cm over the 78 m drive."""


@pytest.fixture(scope="module")
def climbing_loop():
    """The drifting loop of ``conftest.drifting_loop`` whose front end also climbs ``CLIMB_PER_M``."""
    scenario = loop_scenario(front_yaw_drift_deg_per_m=0.3, detection_noise_m=0.03, gap_deg=150.0, n_trunks=40, seed=3)
    steps = np.linalg.norm(np.diff(scenario.truth[:, :3, 3], axis=0), axis=1)
    scenario.front[:, 2, 3] += CLIMB_PER_M * np.r_[0.0, np.cumsum(steps)]
    return scenario


def _run(scenario, detector=None, **loop) -> GraphBackend:
    backend = GraphBackend(GraphConfig(loop=loop, **LIDAR_ONLY), trunk_detector=detector or scenario.detector())
    run_scenario(backend, scenario)
    return backend


def _height_errors(backend: GraphBackend, scenario) -> np.ndarray:
    _, poses = backend.trajectory()
    return poses[:, 2, 3] - scenario.truth[:, 2, 3]


def test_the_revisited_trunks_close_the_loop_in_height(climbing_loop):
    front_error = climbing_loop.front[-1, 2, 3] - climbing_loop.truth[-1, 2, 3]
    assert front_error > 0.3
    flat = _run(climbing_loop, vertical_closure=False)
    closed = _run(climbing_loop, vertical_closure=True)
    # in the plane both close (trunk factors); in height only the ground under the revisited trunks does
    assert flat.stats()["loop_closures"] >= 1 and closed.stats()["loop_closures"] >= 1
    assert abs(_height_errors(flat, climbing_loop)[-1]) > 0.25
    assert closed.stats()["loop_vertical_factors"] >= 5
    assert abs(_height_errors(closed, climbing_loop)[-1]) < 0.05
    assert np.sqrt(np.mean(_height_errors(closed, climbing_loop) ** 2)) < 0.6 * np.sqrt(
        np.mean(_height_errors(flat, climbing_loop) ** 2))


def test_trunks_that_disagree_about_the_ground_give_no_height_factor(climbing_loop):
    """Each sighting's height above the ground is off by 0.3 m rms: the revisited trunks' offsets scatter."""
    rng = np.random.default_rng(11)
    detect = climbing_loop.detector()

    def noisy_ground(cloud, stamp):
        return [TrunkDetection(d.point_base, d.radius, d.covariance_xy, d.height_above_ground + rng.normal(0, 0.3))
                for d in detect(cloud, stamp)]

    backend = _run(climbing_loop, detector=noisy_ground, vertical_closure=True)
    assert backend.stats().get("loop_vertical_factors", 0) == 0
    assert backend.skipped_factors()["loop:vertical_trunks_disagree"] >= 5


def test_no_revisit_no_height_factor():
    """Half a lap: no trunk is seen again after the gap."""
    scenario = loop_scenario(laps=0.5, seed=5)
    backend = _run(scenario, vertical_closure=True)
    assert backend.stats().get("loop_vertical_factors", 0) == 0


@pytest.mark.parametrize("trial", range(3))
def test_height_difference_factor_jacobians_match_central_differences(rng, trial):
    for _ in range(trial + 1):
        a, b = _random_pose(rng), _random_pose(rng)
    values = gtsam.Values()
    values.insert(X(0), a)
    values.insert(X(1), b)
    unit = gtsam.noiseModel.Unit.Create(1)
    delta = float(rng.normal(0, 0.3))
    between, frozen = height_difference_factor(X(0), X(1), delta, unit), height_difference_factor(None, X(1), delta, unit, z_a=1.5)
    for factor in (between, frozen):
        np.testing.assert_allclose(factor.linearize(values).jacobian()[0], _numerical_factor_jacobian(factor, values), atol=1e-6)
    # the known answer: the world heights' difference minus the measured one
    assert between.unwhitenedError(values)[0] == pytest.approx(b.translation()[2] - a.translation()[2] - delta, abs=1e-12)
    assert frozen.unwhitenedError(values)[0] == pytest.approx(b.translation()[2] - 1.5 - delta, abs=1e-12)
