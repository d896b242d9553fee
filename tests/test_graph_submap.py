"""The keyframe's local cloud for trunk detection: its earlier frames placed by the IMU (``landmark.submap_from_imu``),
not by the front end's jittering motion (``GraphBackend._submap_poses``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from slam.graph import GraphBackend, GraphConfig
from slam.graph.landmarks import TrunkDetection
from slam.graph.synthetic import loop_scenario, run_scenario

JITTER_M = 0.01
"""The front end's white frame-to-frame position jitter (rms over the 3 axes, m)."""


def _submap_spread(submap_from_imu: bool) -> tuple[float, int]:
    """A 10 Hz synthetic drive whose front end jitters 1 cm; every frame's cloud holds one point per trunk in range,
    on its axis, in the frame's true base frame. Every frame of a keyframe's local cloud then puts a trunk's point at
    the same place when the frames are placed right: the RMS distance (m) of the points of one trunk from their mean,
    over every trunk of every keyframe's local cloud, and the number of trunks measured."""
    scenario = loop_scenario(laps=0.4, frame_hz=10.0, detection_noise_m=0.005, seed=5)
    rng = np.random.default_rng(7)
    frames = []
    for frame, T in zip(scenario.frames(), scenario.truth):
        local = (scenario.trunks_xy - T[:2, 3]) @ T[:2, :2]  # the trunks in the true base frame (planar drive)
        near = local[np.linalg.norm(local, axis=1) < scenario.detection_range_m]
        cloud = np.c_[near, np.full(len(near), 0.4)]
        T_front = frame.T_world_base.copy()
        T_front[:3, 3] += rng.normal(0.0, JITTER_M / np.sqrt(3), 3)
        frames.append(replace(frame, T_world_base=T_front, detection_cloud_base=cloud))
    spreads: list[np.ndarray] = []

    def detect(cloud: np.ndarray, stamp: float) -> list[TrunkDetection]:
        """One detection per cluster of points (trunks stand metres apart), and the cluster's spread recorded."""
        pairs = cKDTree(cloud[:, :2]).sparse_distance_matrix(cKDTree(cloud[:, :2]), 0.3)
        n, label = connected_components(pairs, directed=False)
        out = []
        for c in range(n):
            points = cloud[label == c]
            mean = points.mean(axis=0)
            if len(points) >= 3:
                spreads.append(np.linalg.norm(points[:, :2] - mean[:2], axis=1))
            out.append(TrunkDetection(mean, 0.15, np.eye(2) * 1e-4, height_above_ground=1.3))
        return out

    config = GraphConfig(use_loop_closure=False)
    config = config.model_copy(update={"landmark": config.landmark.model_copy(update={"submap_from_imu": submap_from_imu})})
    run_scenario(GraphBackend(config, trunk_detector=detect), scenario, frames=frames)
    every = np.concatenate(spreads)
    return float(np.sqrt(np.mean(every**2))), len(spreads)


def test_the_local_cloud_follows_the_imu_not_the_front_ends_jitter():
    """Measured: 2.4 mm from the IMU against 6.8 mm from the front end's motion (216 trunk clusters each). What is
    left with the IMU is the keyframe's own guess (the previous keyframe times the front end's jittering motion), which
    the bridge ends on: the frames 0.1-0.4 s before the keyframe take 10-40 % of its error."""
    imu, n = _submap_spread(True)
    front, n_front = _submap_spread(False)
    assert n > 150 and n_front > 150, (n, n_front)
    assert front > 0.5 * JITTER_M, front  # the front end's jitter does misplace the earlier frames
    assert imu < 0.5 * front, (imu, front)
