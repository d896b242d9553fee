"""Without IMU factors the map is still levelled by the accelerometer: the trunk factor takes the map's (x, y) plane for
the level one that the stems were detected in, and a front end whose odometry frame starts tilted on a slope must not
tilt the map."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from slam.graph import GraphBackend, GraphConfig
from slam.graph.synthetic import loop_scenario, position_errors, run_scenario
from treeslam.geometry import se3

TILT_DEG = 10.0  # the front end's odometry frame, pitched as on a slope where it started


def _errors(use_imu_factors: bool) -> np.ndarray:
    scenario = loop_scenario(laps=0.6, front_yaw_drift_deg_per_m=0.0, front_scale=1.0, detection_noise_m=0.005, seed=6)
    tilt = se3(Rotation.from_euler("y", TILT_DEG, degrees=True).as_matrix(), np.zeros(3))
    frames = [replace(f, T_world_base=tilt @ f.T_world_base) for f in scenario.frames()]
    config = GraphConfig(use_imu=use_imu_factors, use_wheel=False, use_loop_closure=False)
    backend = GraphBackend(config, trunk_detector=scenario.detector())
    run_scenario(backend, scenario, frames=frames)  # the IMU samples are fed either way
    _, poses = backend.trajectory()
    return position_errors(poses, scenario.truth)


def test_a_tilted_front_end_gives_a_level_map_without_imu_factors():
    """Measured: max position error 1.17 cm without IMU factors, 1.17 cm with them (the accelerometer's up, less the
    turning vehicle's centripetal acceleration, 10 mrad here; on the simulated young loop without IMU factors the map
    in the front end's tilted odometry frame gave an APE of 89 cm, levelled 1.1 cm)."""
    without = _errors(False)
    with_imu = _errors(True)
    assert without.max() < 0.02, without.max()
    assert with_imu.max() < 0.02, with_imu.max()
