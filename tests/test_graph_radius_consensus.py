"""Trunk sightings corrected by their landmark's consensus radius (``slam.graph.landmark.radius_consensus``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from slam.graph import GraphBackend, GraphConfig
from slam.graph.synthetic import loop_scenario, run_scenario

RADIUS_NOISE_M = 0.02
"""Per sighting, radius and centre range err together by this sigma (a circle fitted to one side of a stem)."""


def _sighting_errors(gain: float) -> np.ndarray:
    """Per sighting after a landmark's first (m): its axis point placed with the TRUE keyframe pose against the true
    trunk, so that only the sighting's own error (and its correction) counts, not the graph's poses."""
    scenario = loop_scenario(laps=1.25, detection_noise_m=0.005, seed=3)
    backend = GraphBackend(GraphConfig.model_validate({"landmark": {"radius_consensus": gain}}),
                           trunk_detector=scenario.detector(radius_noise_m=RADIUS_NOISE_M))
    run_scenario(backend, scenario)
    trunks = cKDTree(scenario.trunks_xy)
    errors = []
    for lm in backend.landmarks.confirmed():
        true_xy = scenario.trunks_xy[trunks.query(lm.xy)[1]]
        for obs in lm.observations[1:]:  # a first sighting has no consensus yet
            T = scenario.truth[int(np.argmin(np.abs(scenario.stamps - backend._kf_stamps[obs.keyframe])))]
            errors.append(np.linalg.norm(T[:2, :2] @ obs.point_base[:2] + T[:2, 3] - true_xy))
    return np.array(errors)


def test_the_consensus_radius_removes_part_of_the_one_sided_range_error():
    rms = {gain: float(np.sqrt(np.mean(_sighting_errors(gain) ** 2))) for gain in (0.0, 0.5)}
    assert rms[0.0] > 0.8 * RADIUS_NOISE_M  # the sightings carry the radius-range error (22 mm rms measured)
    assert rms[0.5] < 0.8 * rms[0.0]  # 16.6 mm measured: half of each sighting's shortfall put back


def test_the_default_shares_half_of_the_shortfall():
    assert GraphConfig().landmark.radius_consensus == 0.5
