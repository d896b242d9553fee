"""GraphBackend's window (``isam2.window_s``): old keyframe states are marginalised, loops still close."""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam.graph import GraphBackend, GraphConfig
from slam.graph.synthetic import LIDAR_ONLY, loop_scenario, position_errors, run_scenario


def _run(scenario, **kwargs) -> GraphBackend:
    backend = GraphBackend(GraphConfig(**kwargs), trunk_detector=scenario.detector())
    run_scenario(backend, scenario)
    return backend


def _live_poses(backend: GraphBackend) -> int:
    return sum(1 for k in range(len(backend.keyframes()[0])) if backend.isam.valueExists(X(k)))


def test_a_short_window_marginalises_old_states_and_the_loop_still_closes(drifting_loop):
    front_error = position_errors(drifting_loop.front, drifting_loop.truth)[-1]
    assert front_error > 3.0  # the front end alone leaves the loop open
    backend = _run(drifting_loop, isam2=dict(window_s=20.0), **LIDAR_ONLY)
    stats = backend.stats()
    kf_stamps, kf_poses = backend.keyframes()
    assert stats["marginalisations"] >= 2
    assert stats["keyframes_marginalised"] > len(kf_stamps) // 2
    # what is left in ISAM2: the keyframes of the last window plus at most one quarter-window slot
    recent = np.count_nonzero(kf_stamps >= kf_stamps[-1] - 20.0 * 1.25 - 1e-9)
    assert _live_poses(backend) <= recent
    assert np.all(np.isfinite(kf_poses))
    # the start's poses were marginalised long before the revisit; the landmarks stayed, so it still closes
    assert stats["loop_closures"] >= 1
    errors = position_errors(backend.trajectory()[1], drifting_loop.truth)
    assert errors[-1] < 0.3
    assert abs(len(backend.trees()) - len(drifting_loop.trunks_xy)) <= 2


def test_a_window_longer_than_the_run_gives_the_full_smoothing_result(drifting_loop):
    windowed = _run(drifting_loop, isam2=dict(window_s=120.0), **LIDAR_ONLY)
    full = _run(drifting_loop, isam2=dict(window_s=None), **LIDAR_ONLY)
    assert windowed.stats().get("marginalisations", 0) == 0
    difference = windowed.trajectory()[1][:, :3, 3] - full.trajectory()[1][:, :3, 3]
    assert np.max(np.linalg.norm(difference, axis=1)) < 1e-3


class _Recorder:
    """Stands in for a back end: records each ``add_*`` call ``run_scenario`` makes, as (method name, item)."""

    def __init__(self):
        self.events: list[tuple[str, object]] = []

    def __getattr__(self, name: str):
        return lambda item: self.events.append((name, item))


def _events(scenario):
    """The scenario's IMU, odometry and frames in the order ``run_scenario`` feeds them."""
    recorder = _Recorder()
    run_scenario(recorder, scenario)
    return recorder.events


def _feed(backend, events):
    for name, item in events:
        getattr(backend, name)(item)


def test_a_checkpoint_taken_after_marginalisation_restores_and_continues_identically():
    scenario = loop_scenario(laps=1.0, front_yaw_drift_deg_per_m=0.2, accel_bias=(0.03, -0.02, 0.0), seed=7)
    config = GraphConfig(isam2=dict(window_s=15.0))
    events = _events(scenario)
    cut = int(0.7 * len(events))

    def detector(cloud, stamp):  # its noise depends on the call only, not on how many calls came before
        return scenario.detector()(cloud, stamp)

    original = GraphBackend(config, trunk_detector=detector)
    _feed(original, events[:cut])
    assert original.stats()["marginalisations"] >= 1
    state = original.state()
    restored = GraphBackend(config, trunk_detector=detector)
    restored.restore(state)  # replays the inputs and checks the keyframe poses (1e-6 m)
    assert restored.stats()["keyframes_marginalised"] == original.stats()["keyframes_marginalised"]
    _feed(original, events[cut:])
    _feed(restored, events[cut:])
    a, b = original.trajectory()[1], restored.trajectory()[1]
    assert a.shape == b.shape == (len(scenario.stamps), 4, 4)
    assert np.max(np.abs(a - b)) < 1e-6
