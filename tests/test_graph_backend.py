"""GraphBackend on synthetic drives: loop closure through trunks, false closures, bad input."""

from __future__ import annotations

import numpy as np
import pytest

import slam.graph.backend as backend_module
from slam.frame import Extrinsics, Frame
from slam.graph import GraphBackend, GraphConfig
from slam.graph.loop import LoopAttempt, LoopMatch
from slam.graph.synthetic import LIDAR_ONLY, loop_scenario, position_errors, run_scenario
from treeslam.geometry import se3_from_xyz_rpy


def _run(scenario, detector=None, extrinsics=None, **kwargs):
    run_kwargs = {k: kwargs.pop(k) for k in ("use_imu_stream", "use_odom_stream", "imu_gap", "frames") if k in kwargs}
    backend = GraphBackend(GraphConfig(**kwargs), extrinsics=extrinsics,
                           trunk_detector=detector or scenario.detector())
    run_scenario(backend, scenario, frames=run_kwargs.get("frames"), use_imu=run_kwargs.get("use_imu_stream", True),
                 use_odom=run_kwargs.get("use_odom_stream", True), imu_gap=run_kwargs.get("imu_gap"))
    stamps, poses = backend.trajectory()
    assert len(stamps) == len(scenario.stamps)
    return backend, position_errors(poses, scenario.truth)


def test_trunk_landmarks_close_the_loop_that_icp_alone_leaves_open(drifting_loop):
    front_error = position_errors(drifting_loop.front, drifting_loop.truth)[-1]
    assert front_error > 3.0  # icp-only baseline: the loop stays open
    closed, closed_error = _run(drifting_loop, **LIDAR_ONLY)
    open_, open_error = _run(drifting_loop, use_loop_closure=False, **LIDAR_ONLY)
    assert closed.stats()["loop_closures"] >= 1
    assert closed_error[-1] < 0.2
    assert open_error[-1] > 1.0  # landmarks without loop closure reduce the drift but do not close
    n_true = len(drifting_loop.trunks_xy)
    # the closed map has one landmark per trunk; the open one doubles the revisited stems
    assert abs(len(closed.trees()) - n_true) <= 2
    assert len(open_.trees()) >= n_true + 10
    ids = [t.tree_id for t in closed.trees()]
    assert len(set(ids)) == len(ids)
    assert all(t.n_observations >= 3 for t in closed.trees())


def test_trees_are_where_the_trunks_are_after_closure(drifting_loop):
    backend, _ = _run(drifting_loop, **LIDAR_ONLY)
    trees = backend.trees()
    xy = np.array([[t.x, t.y] for t in trees])
    d = np.linalg.norm(xy[:, None] - drifting_loop.trunks_xy[None], axis=2).min(1)
    assert np.median(d) < 0.3
    radius = np.array([t.dbh_m / 2 for t in trees])
    nearest = np.linalg.norm(xy[:, None] - drifting_loop.trunks_xy[None], axis=2).argmin(1)
    assert np.median(np.abs(radius - drifting_loop.trunks_radius[nearest])) < 0.01


def test_an_injected_false_loop_closure_does_not_bend_the_map(drifting_loop, monkeypatch):
    """The first constellation attempt is forced to 'match' every new trunk to a wrong old one."""
    reference, reference_error = _run(drifting_loop, **LIDAR_ONLY)
    real = backend_module.match_constellation
    injected = {"done": False}

    def wrong_match(current_xy, current_r, old_xy, old_r, *args, **kwargs):
        if injected["done"] or len(current_xy) < 5:
            return real(current_xy, current_r, old_xy, old_r, *args, **kwargs)
        injected["done"] = True
        d = np.linalg.norm(current_xy[:, None] - old_xy[None], axis=2)
        farthest = d.argmax(1)  # the most wrong old trunk for each new one
        pairs = sorted({int(o): int(c) for c, o in enumerate(farthest)}.items())
        return LoopAttempt(LoopMatch(0.0, np.zeros(2), [(c, o) for o, c in pairs], 0.0, 0), "", len(pairs))

    monkeypatch.setattr(backend_module, "match_constellation", wrong_match)
    injected_backend, injected_error = _run(drifting_loop, **LIDAR_ONLY)
    assert injected["done"]
    # the wrong merges are several metres off: the robust kernel leaves them without pull
    _, ref_poses = reference.trajectory()
    _, inj_poses = injected_backend.trajectory()
    first_pass = slice(0, len(ref_poses) // 2)
    assert np.max(np.linalg.norm(ref_poses[first_pass, :3, 3] - inj_poses[first_pass, :3, 3], axis=1)) < 0.3
    assert np.sqrt(np.mean(injected_error**2)) < 2 * np.sqrt(np.mean(reference_error**2)) + 0.1


def test_phantom_trunks_are_pruned_and_do_not_bend_the_map(drifting_loop):
    """Every third keyframe the detector adds a trunk 1.5 m beside a real one: wrong associations."""
    backend, error = _run(drifting_loop, detector=drifting_loop.detector(wrong_every=3), **LIDAR_ONLY)
    assert error[-1] < 0.25
    assert backend.stats()["landmarks_pruned"] >= 5
    assert len(backend.trees()) <= len(drifting_loop.trunks_xy) + 3


@pytest.fixture(scope="module")
def short_loop():
    return loop_scenario(laps=0.5, front_yaw_drift_deg_per_m=0.3, accel_bias=(0.05, -0.03, 0.0), seed=5)


def test_imu_gap_is_skipped_and_reported(short_loop):
    backend, error = _run(short_loop, imu_gap=(8.0, 11.0))
    skipped = backend.skipped_factors()
    assert skipped.get("imu:imu_gap", 0) >= 1
    assert error.max() < 0.25 * position_errors(short_loop.front, short_loop.truth).max()


def test_no_imu_and_no_odometry_streams_degrade_to_lidar_and_trunks(short_loop):
    backend, error = _run(short_loop, use_imu_stream=False, use_odom_stream=False)
    skipped = backend.skipped_factors()
    keyframes = backend.stats()["keyframes"]
    assert skipped["imu:no_imu"] == keyframes - 1
    assert skipped["wheel:no_odom"] == keyframes - 1
    front_error = position_errors(short_loop.front, short_loop.truth)
    assert error.max() < 0.6 * front_error.max()  # trunks still beat the front end alone
    _, full_error = _run(short_loop)
    assert full_error.max() <= error.max() + 0.02  # and IMU + wheels do not hurt when they are there


def test_no_sensor_at_all_keeps_the_graph_connected(short_loop):
    frames = short_loop.frames(fail_every=1)  # every registration failed
    backend, _ = _run(short_loop, frames=frames, use_imu_stream=False, use_odom_stream=False, use_landmarks=False)
    skipped = backend.skipped_factors()
    assert skipped["step:unconstrained_fallback_link"] == backend.stats()["keyframes"] - 1
    _, poses = backend.trajectory()
    np.testing.assert_allclose(poses, short_loop.front, atol=1e-6)  # nothing else to go by: the front end's poses


def test_a_stopped_vehicle_adds_few_keyframes_and_does_not_drift():
    scenario = loop_scenario(laps=0.5, stop_s=120.0, front_yaw_drift_deg_per_m=0.3, seed=6)
    backend, error = _run(scenario)
    moving_keyframes = 0.5 * 2 * np.pi * 10.0 / GraphConfig().keyframe.distance_m
    standing_keyframes = 120.0 / GraphConfig().keyframe.max_interval_s
    assert backend.stats()["keyframes"] <= moving_keyframes + standing_keyframes + 5
    standing = (scenario.stamps > 20.0) & (scenario.stamps < 130.0)
    _, poses = backend.trajectory()
    assert np.ptp(poses[standing, :3, 3], axis=0).max() < 0.02  # no creep while standing
    assert error.max() < 0.25 * position_errors(scenario.front, scenario.truth).max()


def test_fewer_than_three_trunks_is_reported_and_harmless():
    scenario = loop_scenario(laps=0.5, n_trunks=2, seed=7)
    backend, error = _run(scenario)
    assert backend.skipped_factors().get("landmarks:fewer_than_3_trunks", 0) >= backend.stats()["keyframes"] // 2
    assert backend.stats().get("loop_closures", 0) == 0
    assert error.max() <= position_errors(scenario.front, scenario.truth).max() + 0.02  # no worse than the front end


def test_a_wrong_imu_extrinsic_sign_disables_the_imu_not_the_map(short_loop):
    """The bag's IMU is upright but the extrinsic says upside down: the IMU is refused, not trusted."""
    flipped = Extrinsics(np.eye(4), se3_from_xyz_rpy([0, 0, 0.2], [np.pi, 0, 0]))
    backend, error = _run(short_loop, extrinsics=flipped)
    skipped = backend.skipped_factors()
    assert sum(v for k, v in skipped.items() if k.startswith("imu:")) >= backend.stats()["keyframes"] - 7
    _, without_imu = _run(short_loop, use_imu=False)
    assert error.max() < without_imu.max() + 0.05  # as good as a run that never had an IMU


def test_non_keyframe_poses_follow_their_keyframe(short_loop):
    # keyframes every 1 m: the synthetic frames are 0.5 m apart, so at the default 0.5 m every frame is a keyframe
    backend, _ = _run(short_loop, keyframe=dict(distance_m=1.0))
    stamps, poses = backend.trajectory()
    kf_stamps, kf_poses = backend.keyframes()
    index = np.searchsorted(stamps, kf_stamps)
    np.testing.assert_allclose(poses[index], kf_poses, atol=1e-9)
    assert len(kf_stamps) < len(stamps)


def test_frames_without_a_dense_cloud_skip_landmarks_and_say_why(short_loop):
    from slam.frame import Frame

    plain = [Frame(f.stamp, f.T_world_base, f.information, f.cloud_base, f.T_prev_curr, f.status, f.reason)
             for f in short_loop.frames()]
    backend, error = _run(short_loop, frames=plain)
    keyframes = backend.stats()["keyframes"]
    assert backend.skipped_factors()["landmarks:no_detection_cloud_in_frames"] == keyframes
    assert backend.trees() == []
    assert error.max() <= position_errors(short_loop.front, short_loop.truth).max() + 0.02


def _path_length(poses: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


def test_icp_scale_and_trunk_range_bias_are_estimated_so_the_path_keeps_its_length():
    """A front end 0.2 % short and trunk axes 1 cm too close (one-sided arcs) shrink the path between the
    sightings of a stem from ahead and from behind; estimating the ICP scale and the range bias undoes it."""
    info = np.diag([5e7, 5e7, 3e6, 2.5e5, 2.5e5, 1e5])
    errors = {True: [], False: []}
    for seed in (3, 4, 5):
        scenario = loop_scenario(laps=0.9, front_yaw_drift_deg_per_m=0.0, front_scale=0.998, detection_noise_m=0.01, seed=seed)
        truth_length = _path_length(scenario.truth)
        for estimate in (True, False):
            backend = GraphBackend(GraphConfig(use_imu=False, use_wheel=False, use_loop_closure=False, estimate_icp_scale=estimate,
                                               estimate_trunk_range_bias=estimate),
                                   trunk_detector=scenario.detector(range_bias_m=0.01))
            run_scenario(backend, scenario, frames=scenario.frames(information=info))
            errors[estimate].append(abs(_path_length(backend.trajectory()[1]) / truth_length - 1.0))
            if estimate:
                stats = backend.stats()
                assert 0.002 < stats["trunk_range_bias_m"] < 0.012, stats
                assert stats["icp_scale"] > 1.0003, stats
    assert min(errors[False]) > 0.0015  # without the estimates the path stays ~0.2 % short
    assert np.mean(errors[True]) < 0.6 * np.mean(errors[False]), errors


def test_trunks_are_detected_in_the_gravity_level_frame_on_a_slope():
    """A base pitched 17 deg (30 % slope) by the IMU's gravity: the detector gets the submap with the stem along z,
    and the sighting lands where the stem stands."""
    from slam.graph.landmarks import TrunkDetection
    from slam.types import ImuSample

    pitch = np.arctan(0.3)
    T_world_base = se3_from_xyz_rpy([0.0, 0.0, 0.0], [0.0, -pitch, 0.0])  # nose up on the slope
    stem_xy = np.array([4.0, 1.0])
    z = np.linspace(0.5, 2.5, 200)
    angle = np.linspace(0, 2 * np.pi, 200)
    stem_world = np.c_[stem_xy[0] + 0.1 * np.cos(angle * 7), stem_xy[1] + 0.1 * np.sin(angle * 7), z]
    cloud_base = (np.linalg.inv(T_world_base) @ np.c_[stem_world, np.ones(len(z))].T).T[:, :3]
    seen = []

    def detector(cloud, stamp):
        centred = cloud - cloud.mean(axis=0)
        axis = np.linalg.svd(centred, full_matrices=False)[2][0]
        seen.append(abs(axis[2]))
        at_breast = cloud[np.abs(cloud[:, 2] - np.median(cloud[:, 2])) < 0.3]
        centre = np.r_[at_breast[:, :2].mean(axis=0), np.median(cloud[:, 2])]
        return [TrunkDetection(point_base=centre, radius=0.1, covariance_xy=np.eye(2) * 1e-4, height_above_ground=1.3)]

    backend = GraphBackend(GraphConfig(use_wheel=False), trunk_detector=detector)
    gravity_base = T_world_base[:3, :3].T @ np.array([0.0, 0.0, 9.80665])  # the specific force at rest
    for k in range(60):
        backend.add_imu(ImuSample(-0.6 + 0.01 * k, np.zeros(3), gravity_base))
    frame = Frame(stamp=0.0, T_world_base=np.eye(4), information=np.eye(6) * 1e4, cloud_base=np.zeros((0, 3)),
                  T_prev_curr=np.eye(4), detection_cloud_base=cloud_base.astype(np.float32))
    backend.add_frame(frame)
    assert seen and seen[0] > np.cos(np.radians(1.0))  # the stem along the detector's z within 1 deg
    (landmark,) = backend.landmarks.landmarks.values()
    _, kf = backend.keyframes()
    np.testing.assert_allclose(kf[0][:3, :3], T_world_base[:3, :3], atol=1e-3)  # the first pose levelled by gravity
    world = kf[0] @ np.r_[landmark.observations[0].point_base, 1.0]
    np.testing.assert_allclose(world[:2], stem_xy, atol=0.02)
