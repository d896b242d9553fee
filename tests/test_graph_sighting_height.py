"""Trunk sightings enter the graph at the base's height: their errors do not tilt the map through a lever arm."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from slam.graph import GraphBackend, GraphConfig
from slam.graph.landmarks import TrunkDetection
from slam.graph.synthetic import loop_scenario, run_scenario

BREAST_HEIGHT_ABOVE_BASE_M = 1.3
BIAS_M = 0.05


def _tilt_and_height_errors(axis_point_at_origin_height: bool) -> tuple[float, float]:
    """RMS roll/pitch error (rad) and RMS height error (m) of a lidar-only loop whose trunk sightings ahead of
    the vehicle are 5 cm too close (those behind are right): a bias that no shared range bias explains. The front
    end's roll and pitch are given as loosely as its translation, so that little else holds the tilt."""
    scenario = loop_scenario(laps=1.1, front_yaw_drift_deg_per_m=0.0, front_scale=1.0, detection_noise_m=0.005, seed=4)
    exact = scenario.detector()

    def detector(cloud, stamp):
        out = []
        for d in exact(cloud, stamp):
            xy = np.asarray(d.point_base[:2], float)
            if xy[0] > 0:  # ahead: too close along the line of sight
                xy = xy * (1.0 - BIAS_M / np.linalg.norm(xy))
            out.append(TrunkDetection(np.r_[xy, BREAST_HEIGHT_ABOVE_BASE_M], d.radius, d.covariance_xy,
                                      height_above_ground=1.3))
        return out

    config = GraphConfig(use_imu=False, use_wheel=False, use_loop_closure=False, estimate_trunk_range_bias=False,
                         estimate_icp_scale=False, landmark={"axis_point_at_origin_height": axis_point_at_origin_height})
    backend = GraphBackend(config, trunk_detector=detector)
    run_scenario(backend, scenario, frames=scenario.frames(information=np.diag([1e5, 1e5, 3e6, 2.5e4, 2.5e4, 1e4])))
    _, poses = backend.trajectory()
    tilt = [np.linalg.norm(Rotation.from_matrix(t[:3, :3].T @ p[:3, :3]).as_euler("xyz")[:2])
            for p, t in zip(poses, scenario.truth)]
    dz = poses[:, 2, 3] - scenario.truth[:, 2, 3]
    return float(np.sqrt(np.mean(np.square(tilt)))), float(np.sqrt(np.mean(dz**2)))


def test_biased_sightings_tilt_the_map_less_when_measured_at_the_base_height():
    """Measured: RMS tilt 12.1 mrad and height error 9.5 cm at the base's height, 23.0 mrad and 17.8 cm at breast
    height (1.3 m above the base: the sightings' lever arm on roll and pitch)."""
    tilt_on, dz_on = _tilt_and_height_errors(True)
    tilt_off, dz_off = _tilt_and_height_errors(False)
    assert tilt_off > 1.5 * tilt_on, (tilt_on, tilt_off)
    assert dz_off > 1.5 * dz_on, (dz_on, dz_off)
