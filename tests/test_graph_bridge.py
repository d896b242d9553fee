"""Frame poses between two keyframes from the IMU: partial preintegrations at the frames' stamps, and the bridge
between the two keyframe poses (``slam.graph.imu.bridge_poses``), against an analytic climbing turn."""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from test_graph_imu import GRAVITY, _buffer, base_pose

from slam.graph.imu import bridge_poses

T0, T1 = 0.5, 1.5  # s: two keyframes one second apart
FRAMES = np.arange(0.6, 1.45, 0.1)  # s: the frames between them (10 Hz)


def _bridge(poses_at: callable, bias=None) -> tuple[np.ndarray, object]:
    """Bridged poses at FRAMES between ``poses_at(T0)`` and ``poses_at(T1)``, from a 400 Hz exact IMU."""
    pre = _buffer(400.0, 2.0).integrate(T0, T1, bias or gtsam.imuBias.ConstantBias(), FRAMES)
    n = len(FRAMES)
    dR = np.stack([r for r, _ in pre.partial])
    dp = np.stack([p for _, p in pre.partial])
    whole_R = np.repeat(pre.measurements.deltaRij().matrix()[None], n, 0)
    whole_p = np.repeat(np.asarray(pre.measurements.deltaPij())[None], n, 0)
    out = bridge_poses(np.repeat(poses_at(T0)[None], n, 0), np.repeat(poses_at(T1)[None], n, 0), dR, dp, FRAMES - T0,
                       whole_R, whole_p, np.full(n, T1 - T0), GRAVITY)
    return out, pre


def test_marks_keep_the_whole_interval_and_give_one_partial_per_frame():
    plain = _buffer(400.0, 2.0).integrate(T0, T1, gtsam.imuBias.ConstantBias())
    _, marked = _bridge(base_pose)
    assert len(marked.partial) == len(FRAMES)
    # splitting the pieces at the frames leaves the interval's preintegration as it was (to rounding)
    np.testing.assert_allclose(np.asarray(marked.measurements.deltaPij()), np.asarray(plain.measurements.deltaPij()), atol=1e-9)
    np.testing.assert_allclose(marked.measurements.deltaRij().matrix(), plain.measurements.deltaRij().matrix(), atol=1e-9)


def test_bridge_between_true_keyframes_recovers_the_frames_poses():
    """Measured: 0.012 mm and 0 rad at worst on this exact IMU (the front end's frame-to-frame jitter on the young
    loop is about 5 mm)."""
    bridged, _ = _bridge(base_pose)
    truth = np.stack([base_pose(t) for t in FRAMES])
    position = np.linalg.norm(bridged[:, :3, 3] - truth[:, :3, 3], axis=1)
    angle = np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", truth[:, :3, :3], bridged[:, :3, :3])).as_rotvec(), axis=1)
    assert position.max() < 1e-4, position
    assert angle.max() < 1e-6, angle


def test_bridge_meets_both_keyframes_and_spreads_their_error():
    """Keyframe poses 2 cm and 4 mrad off the truth at the far end: the bridge starts at the first, ends at the second,
    and in between stays within the end errors (it does not overshoot)."""
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.004]).as_matrix()
    offset[:3, 3] = [0.02, -0.01, 0.0]

    def shifted(t):
        return base_pose(t) @ offset if t == T1 else base_pose(t)

    n = 3
    pre = _buffer(400.0, 2.0).integrate(T0, T1, gtsam.imuBias.ConstantBias(), [T0 + 1e-6, 1.0, T1 - 1e-6])
    dR = np.stack([r for r, _ in pre.partial])
    dp = np.stack([p for _, p in pre.partial])
    ends = bridge_poses(np.repeat(shifted(T0)[None], n, 0), np.repeat(shifted(T1)[None], n, 0), dR, dp,
                        np.array([1e-6, 0.5, 1.0 - 1e-6]), np.repeat(pre.measurements.deltaRij().matrix()[None], n, 0),
                        np.repeat(np.asarray(pre.measurements.deltaPij())[None], n, 0), np.full(n, T1 - T0), GRAVITY)
    np.testing.assert_allclose(ends[0], shifted(T0), atol=1e-5)
    np.testing.assert_allclose(ends[2], shifted(T1), atol=1e-5)
    middle_error = np.linalg.norm(ends[1][:3, 3] - base_pose(1.0)[:3, 3])
    assert middle_error < np.linalg.norm(shifted(T1)[:3, 3] - base_pose(T1)[:3, 3]) + 1e-3, middle_error


def _frame_errors(frames_from_imu: bool) -> tuple[float, float, int]:
    """A 10 Hz synthetic drive whose front end jitters 1 cm from frame to frame (white, on top of its drift), with the
    IMU and trunk landmarks: the RMS position error (m) of the frames between two keyframes less the keyframes' own
    errors interpolated to them, the RMS error of the keyframes, and how many frames were measured."""
    from dataclasses import replace

    from slam.graph import GraphBackend, GraphConfig
    from slam.graph.synthetic import loop_scenario, run_scenario

    scenario = loop_scenario(laps=0.4, frame_hz=10.0, detection_noise_m=0.005, seed=5)
    rng = np.random.default_rng(7)
    frames = []
    for frame in scenario.frames():
        T = frame.T_world_base.copy()
        T[:3, 3] += rng.normal(0.0, 0.01 / np.sqrt(3), 3)
        frames.append(replace(frame, T_world_base=T))
    backend = GraphBackend(GraphConfig(frames_from_imu=frames_from_imu, use_loop_closure=False),
                           trunk_detector=scenario.detector())
    run_scenario(backend, scenario, frames=frames)
    stamps, poses = backend.trajectory()
    kf_stamps = backend.keyframes()[0]
    error = poses[:, :3, 3] - scenario.truth[:, :3, 3]
    kf = np.flatnonzero(np.isin(stamps, kf_stamps))
    k = np.searchsorted(stamps[kf], stamps, side="right") - 1  # each frame's keyframe
    inside = (k < len(kf) - 1) & ~np.isin(stamps, kf_stamps)
    k = k[inside]
    s = ((stamps[inside] - stamps[kf[k]]) / (stamps[kf[k + 1]] - stamps[kf[k]]))[:, None]
    residual = error[inside] - ((1 - s) * error[kf[k]] + s * error[kf[k + 1]])
    return (float(np.sqrt(np.mean(np.sum(residual**2, 1)))), float(np.sqrt(np.mean(np.sum(error[kf] ** 2, 1)))),
            int(inside.sum()))


def test_frames_between_keyframes_follow_the_imu_not_the_front_ends_jitter():
    """Measured: 0.39 mm from the IMU against 12.7 mm from the front end's motion (218 frames; the keyframes are 2.1 cm
    off the truth both ways: the same graph)."""
    bridged, kf_bridged, n = _frame_errors(True)
    front, kf_front, _ = _frame_errors(False)
    assert n > 100
    assert abs(kf_bridged - kf_front) < 1e-6  # the same graph: only the frames between keyframes move
    assert bridged < 1e-3 and bridged < 0.1 * front, (bridged, front)
