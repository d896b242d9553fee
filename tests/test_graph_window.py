"""GraphBackend's window (``isam2.window_s``): old keyframe states are marginalised, loops still close, and the
final batch (``isam2.final_batch``, ``GraphBackend.smooth``) corrects the marginalised poses too."""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import X

import slam.graph.backend as backend_module
from slam.graph import GraphBackend, GraphConfig
from slam.graph.loop import LoopAttempt, LoopMatch
from slam.graph.synthetic import LIDAR_ONLY, loop_scenario, position_errors, run_scenario


def _run(scenario, **kwargs) -> GraphBackend:
    """The scenario through a back end with keyframes every 1 m unless told otherwise: the synthetic frames are 0.5 m
    apart, and with a keyframe at every frame (the 0.5 m default) the window's estimate keeps the marginalised poses
    within 0.21 m of full smoothing, short of the 0.3 m the final batch's test needs to see."""
    kwargs.setdefault("keyframe", dict(distance_m=1.0))
    backend = GraphBackend(GraphConfig(**kwargs), trunk_detector=scenario.detector())
    run_scenario(backend, scenario)
    return backend


def _live_poses(backend: GraphBackend) -> int:
    return sum(1 for k in range(len(backend.keyframes()[0])) if backend.isam.valueExists(X(k)))


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Position differences (m) of two pose sequences (N,4,4)."""
    return np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)


def _rms_error(poses: np.ndarray, truth: np.ndarray) -> float:
    """RMS position error (m) of poses (N,4,4) against the truth."""
    return float(np.sqrt(np.mean(position_errors(poses, truth) ** 2)))


@pytest.fixture(scope="module")
def short_window(drifting_loop):
    """The drifting loop with a 20 s window, its live trajectory (before ``smooth``), and full smoothing's."""
    windowed = _run(drifting_loop, isam2=dict(window_s=20.0, final_batch=True), **LIDAR_ONLY)
    live = windowed.trajectory()[1]
    full = _run(drifting_loop, isam2=dict(window_s=None), **LIDAR_ONLY)
    return windowed, live, full


def test_a_short_window_marginalises_old_states_and_the_loop_still_closes(drifting_loop, short_window):
    front_error = position_errors(drifting_loop.front, drifting_loop.truth)[-1]
    assert front_error > 3.0  # the front end alone leaves the loop open
    backend, live, _ = short_window
    stats = backend.stats()
    kf_stamps, kf_poses = backend.keyframes(live=True)
    assert stats["marginalisations"] >= 2
    assert stats["keyframes_marginalised"] > len(kf_stamps) // 2
    # what is left in ISAM2: the keyframes of the last window plus at most one quarter-window slot
    recent = np.count_nonzero(kf_stamps >= kf_stamps[-1] - 20.0 * 1.25 - 1e-9)
    assert _live_poses(backend) <= recent
    assert np.all(np.isfinite(kf_poses))
    # the start's poses were marginalised long before the revisit; the landmarks stayed, so it still closes
    assert stats["loop_closures"] >= 1
    errors = position_errors(live, drifting_loop.truth)
    assert errors[-1] < 0.3
    assert abs(len(backend.trees()) - len(drifting_loop.trunks_xy)) <= 2


def test_the_final_batch_moves_the_marginalised_poses_to_the_full_smoothing_result(drifting_loop, short_window):
    backend, live, full_backend = short_window
    full = full_backend.trajectory()[1]
    marginalised = np.asarray(backend._frame_kf) < backend.stats()["keyframes_marginalised"]
    assert marginalised.mean() > 0.5
    # in the window's estimate the poses that left it before the loop closed stay where the drift had put them
    assert _distances(live[marginalised], full[marginalised]).max() > 0.3
    assert backend.smooth()
    smoothed = backend.trajectory()[1]
    assert _distances(smoothed[marginalised], live[marginalised]).max() > 0.3  # the batch moved them
    # to full smoothing's result (the graphs differ a little: associations made from different estimates)
    assert _distances(smoothed, full).max() < 0.03
    truth = drifting_loop.truth
    assert _rms_error(smoothed, truth) < 0.5 * _rms_error(live, truth)
    assert _rms_error(smoothed, truth) < _rms_error(full, truth) + 0.01
    stats = backend.stats()
    assert stats["final_batch_factors"] > 0 and stats["final_batch_error_after"] < stats["final_batch_error_before"]
    assert _distances(backend.keyframes()[1], backend.keyframes(live=True)[1]).max() > 0.3
    # the trees come from the batch's landmarks: each is near a true trunk
    xy = np.array([[t.x, t.y] for t in backend.trees()])
    assert np.median(np.linalg.norm(xy[:, None] - drifting_loop.trunks_xy[None], axis=2).min(1)) < 0.05


def test_without_the_final_batch_the_marginalised_poses_stay(drifting_loop, short_window):
    _, live, _ = short_window
    backend = _run(drifting_loop, isam2=dict(window_s=20.0, final_batch=False), **LIDAR_ONLY)
    assert not backend.smooth()
    np.testing.assert_array_equal(backend.trajectory()[1], live)
    assert GraphConfig().isam2.final_batch  # on by default (docs/slam-graph.md, "The final batch, now on")


def test_a_window_longer_than_the_run_gives_the_full_smoothing_result(drifting_loop, short_window):
    windowed = _run(drifting_loop, isam2=dict(window_s=120.0, final_batch=True), **LIDAR_ONLY)
    full = short_window[2]
    assert windowed.stats().get("marginalisations", 0) == 0
    before = windowed.trajectory()[1]
    assert not windowed.smooth()  # nothing was marginalised: no batch, the results stay
    np.testing.assert_array_equal(windowed.trajectory()[1], before)
    assert np.max(_distances(before, full.trajectory()[1])) < 1e-3


def test_a_false_loop_closure_does_not_bend_the_final_batch(drifting_loop, short_window, monkeypatch):
    """The first constellation attempt pairs every new trunk with the old trunk a few places along: all wrong."""
    reference = short_window[0]
    assert reference.smooth()
    real = backend_module.match_constellation
    injected = {"done": False}

    def wrong_match(current_xy, current_r, old_xy, old_r, *args, **kwargs):
        if injected["done"] or len(current_xy) < 5 or len(old_xy) < len(current_xy) + 3:
            return real(current_xy, current_r, old_xy, old_r, *args, **kwargs)
        injected["done"] = True
        far = np.argsort(np.linalg.norm(old_xy - current_xy.mean(0), axis=1))[::-1]  # the farthest old trunks
        pairs = [(c, int(far[c])) for c in range(len(current_xy))]
        return LoopAttempt(LoopMatch(0.0, np.zeros(2), pairs, 0.0, 0), "", len(pairs))

    monkeypatch.setattr(backend_module, "match_constellation", wrong_match)
    injected_backend = _run(drifting_loop, isam2=dict(window_s=20.0, final_batch=True), **LIDAR_ONLY)
    assert injected["done"] and injected_backend.stats()["marginalisations"] >= 2
    assert injected_backend.smooth()
    ref_poses, inj_poses = reference.trajectory()[1], injected_backend.trajectory()[1]
    first_pass = slice(0, len(ref_poses) // 2)
    assert _distances(ref_poses[first_pass], inj_poses[first_pass]).max() < 0.3
    assert _rms_error(inj_poses, drifting_loop.truth) < 2 * _rms_error(ref_poses, drifting_loop.truth) + 0.1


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
    config = GraphConfig(isam2=dict(window_s=15.0, final_batch=True))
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
    # the replay gave the final batch its factors and marginalised states back: the same final result
    assert original.smooth() and restored.smooth()
    a, b = original.trajectory()[1], restored.trajectory()[1]
    assert np.max(np.abs(a - b)) < 1e-6
