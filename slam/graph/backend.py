"""``GraphBackend``: the GTSAM/ISAM2 back end behind ``Pipeline`` in ``mode: graph``.

States at keyframes: X (Pose3, base in the map frame), V (world velocity),
B (IMU bias); trunk landmarks L (Point2, see ``slam.graph.factors``).
The front end's pose at each keyframe is measured in its own slowly drifting map
frame Z(k) (its information; translations times the shared scale S(0)); between
consecutive keyframes: the random walk of Z, wheel odometry (skid-steer noise) and
IMU preintegration (CombinedImuFactor). Trunk sightings share a range bias D(0).
ISAM2 gets only the new factors and values at each keyframe; keyframe states older
than ``isam2.window_s`` are marginalised (``ISAM2.marginalizeLeaves``; landmarks, S and D
stay), which bounds the update time; each keyframe reads back only the recent poses,
the landmarks, S and D, and the whole trajectory is read lazily (``trajectory()``,
``keyframes()``, ``state()``). At the end, ``smooth()`` (``Pipeline.finish``) re-optimises every factor
once in batch when states were marginalised (``slam.graph.batch``), so a loop longer than the window
corrects the whole trajectory and the final results come from full smoothing. Non-keyframe
poses are their keyframe's optimised pose times the front end's relative
motion (scaled by S(0)). Every factor that cannot be added is counted in ``skipped_factors``
with its reason, and the graph always stays connected.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, deque
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, D, L, S, V, X, Z
from scipy.spatial.transform import Rotation

from slam.frame import Frame, FrameResult
from slam.graph.batch import BatchResult, FactorLog
from slam.graph.config import GraphConfig
from slam.graph.factors import between_pose_factor, landmark_merge_factor, line_of_sight, scaled_between_factor, trunk_factor
from slam.graph.imu import ImuBuffer, bridge_poses, imu_factor, predict
from slam.graph.landmarks import Landmark, LandmarkMap, Observation, TrunkDetection, TrunkDetector
from slam.graph.loop import match_constellation
from slam.graph.checkpoint import GraphState, InputLog, graph_state, restore_graph
from slam.graph.noise import NoiseModels, pose3_from_matrix, slope_angle
from slam.types import ImuSample, OdomSample, TreeRecord
from treeslam.geometry import interpolate_poses, invert_se3, se3_from_quat, transform_points

log = logging.getLogger(__name__)

RECENT_KEYFRAMES = 16
"""Keyframe poses read back from ISAM2 after every update (at least; and ``landmark.prune_after_keyframes`` + 2):
what the next keyframe's guess, the tentative landmarks' observations and the frame poses need. The rest are
read when the trajectory is asked for."""


def level_frame(T_world_base: np.ndarray) -> np.ndarray:
    """The pose (4x4) at the base origin with the base's heading and the world's z (roll and pitch removed)."""
    heading = float(np.arctan2(T_world_base[1, 0], T_world_base[0, 0]))
    if abs(T_world_base[2, 0]) > 0.95:  # base x close to vertical: take the heading from the y axis
        heading = float(np.arctan2(-T_world_base[0, 1], T_world_base[1, 1]))
    out = np.eye(4)
    out[:2, :2] = [[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]]
    out[:3, 3] = T_world_base[:3, 3]
    return out


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a 3x3 rotation."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


class OdometryBuffer:
    """Wheel-odometry poses, interpolated at keyframe stamps."""

    def __init__(self, max_gap_s: float = 0.5):
        self.max_gap_s = max_gap_s
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self.last: OdomSample | None = None

    def add(self, sample: OdomSample) -> bool:
        pose = se3_from_quat(sample.position, sample.orientation_xyzw)
        if not np.all(np.isfinite(pose)) or (self._stamps and sample.stamp <= self._stamps[-1]):
            return False
        self._stamps.append(float(sample.stamp))
        self._poses.append(pose)
        self.last = sample
        return True

    def relative(self, t0: float, t1: float) -> tuple[np.ndarray | None, str]:
        """``T_base(t0)_base(t1)`` from the odometry, or None and why (``no_odom``, ``odom_gap``)."""
        if len(self._stamps) < 2:
            return None, "no_odom"
        stamps = np.asarray(self._stamps)
        if t0 < stamps[0] - self.max_gap_s or t1 > stamps[-1] + self.max_gap_s:
            return None, "no_odom"
        inside = stamps[(stamps > t0) & (stamps < t1)]
        edges = np.r_[t0, inside, t1]
        if np.max(np.diff(edges)) > self.max_gap_s:
            return None, "odom_gap"
        poses = interpolate_poses(stamps, np.stack(self._poses), np.array([t0, t1]))
        return invert_se3(poses[0]) @ poses[1], ""

    def drop_before(self, t: float) -> None:
        keep = int(np.searchsorted(self._stamps, t - 1.0))
        if keep > 0:
            del self._stamps[:keep], self._poses[:keep]


def _default_detector(config: Any) -> TrunkDetector | None:
    """The DBH library's trunk detector wrapped to ``TrunkDetection``s, when ``dbh`` provides one."""
    try:
        from slam.graph.detect import make_dbh_detector
    except ImportError:
        return None
    return make_dbh_detector(config)


class GraphBackend:
    """ISAM2 pose graph with IMU, wheel odometry, ICP factors, trunk landmarks and tree loop closures."""

    def __init__(self, config: Any = None, extrinsics: Any = None, trunk_detector: TrunkDetector | None = None,
                 seed: int = 0):
        graph_config = config if isinstance(config, GraphConfig) else (config.slam.graph if config is not None else GraphConfig())
        self.config: GraphConfig = graph_config
        self.noise = NoiseModels(graph_config)
        T_base_imu = np.asarray(extrinsics.T_base_imu, float) if extrinsics is not None else np.eye(4)
        self.imu = ImuBuffer(self.noise.imu_params(T_base_imu), graph_config.imu.max_gap_s)
        self.odom = OdometryBuffer()
        if trunk_detector is None and graph_config.use_landmarks and config is not None and not isinstance(config, GraphConfig):
            trunk_detector = _default_detector(config)
        self.detector = trunk_detector
        self.landmarks = LandmarkMap(graph_config.landmark)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(graph_config.isam2.relinearize_threshold)
        params.relinearizeSkip = graph_config.isam2.relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self._map_keys: list[int] = []  # keys never marginalised: landmarks, S(0), D(0)
        self._kf_keys: list[list[int]] = []  # the state keys (X, V, B, Z) each keyframe brought
        # with a window: the elimination-order group of every live key (see _solver_update); None: no window
        self._groups = gtsam.KeyGroupMap() if graph_config.isam2.window_s is not None else None
        self._live_slots: list[int] = []  # the quarter-window time slots of the live keyframes, oldest first
        self._first_live_kf = 0  # keyframes before this one are marginalised; their poses are frozen in _kf_opt
        self._kf_synced = True  # every live keyframe pose in _kf_opt is ISAM2's current estimate
        # with a window and isam2.final_batch: every factor and the marginalised states' estimates (``smooth``)
        window_batch = graph_config.isam2.window_s is not None and graph_config.isam2.final_batch
        self._factor_log = FactorLog() if window_batch else None
        self._smoothed: tuple[int, np.ndarray, BatchResult] | None = None  # (keyframes, their poses, the final batch)
        self._recent_keyframes = max(RECENT_KEYFRAMES, graph_config.landmark.prune_after_keyframes + 2)
        self._icp_scale_value, self._range_bias_value = 1.0, 0.0
        self._rng = np.random.default_rng(seed)
        # keyframes
        self._kf_stamps: list[float] = []
        self._kf_front: list[np.ndarray] = []  # front-end pose at each keyframe
        self._kf_opt = np.zeros((0, 4, 4))  # optimised keyframe poses
        # every frame: its keyframe and its front-end pose relative to it
        self._frame_stamps: list[float] = []
        self._frame_kf: list[int] = []
        self._frame_rel: list[np.ndarray] = []
        self._kf_frame: list[int] = []  # the index of each keyframe's own frame
        # frames between two keyframes placed from the IMU (``frames_from_imu``): frame index -> (dR 3x3, dp 3) from its
        # keyframe, and per keyframe the preintegration to the next one (dR 3x3, dp 3, dt s)
        self._bridged: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._bridges: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self._recent: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=graph_config.landmark.submap_frames)
        self.skipped: Counter = Counter()
        self.counters: Counter = Counter()
        self.update_seconds: list[float] = []  # per keyframe: ISAM2 update(s) and reading the estimate back
        self.keyframe_seconds: list[float] = []  # per keyframe: everything (factors, landmarks, loop search, solve)
        self._imu_inconsistent_run = 0
        self._imu_disabled_reason = ""
        self._last_loop_kf = -10**9
        self._roll_pitch_anchored = False
        self._icp_scale_in_graph = False
        self._icp_scale_origin = np.zeros(3)  # front-end position where S(0) entered (drift model's scale origin)
        self._x0_initial = np.eye(4)
        self._front_to_level = np.eye(4)  # front end's map frame -> gravity-level (first keyframe's accelerometer)
        self._seed, self._extrinsics = seed, extrinsics
        self.inputs = InputLog()  # what state() saves and restore() replays

    # --- sensor input ---------------------------------------------------------------------------
    def add_imu(self, sample: ImuSample) -> None:
        self.inputs.record_imu(sample)
        if not self.imu.add(sample):
            self.counters["imu_samples_rejected"] += 1

    def add_odom(self, sample: OdomSample) -> None:
        self.inputs.record_odom(sample)
        if not self.odom.add(sample):
            self.counters["odom_samples_rejected"] += 1

    # --- frames ---------------------------------------------------------------------------------
    def add_frame(self, frame: Frame) -> FrameResult:
        """Place one front-end frame: a new keyframe (graph update) or a pose relative to the last one."""
        self.inputs.record_frame(frame)
        T_front = np.asarray(frame.T_world_base, float)
        stamp = float(frame.stamp)
        if not np.all(np.isfinite(T_front)) or (self._frame_stamps and stamp <= self._frame_stamps[-1]):
            self.counters["frames_rejected"] += 1
            pose = self._frame_pose(len(self._frame_stamps) - 1) if self._frame_stamps else np.eye(4)
            return FrameResult(T_world_base=pose, is_keyframe=False)
        # trunks need the dense cloud; the registration cloud (cloud_base, ~0.4 m voxels) cannot show them
        cloud = getattr(frame, "detection_cloud_base", None)
        self._recent.append((T_front, np.zeros((0, 3)) if cloud is None else np.asarray(cloud, float)))
        trees_changed: list[TreeRecord] = []
        is_keyframe = self._is_keyframe(stamp, T_front)
        if is_keyframe:
            trees_changed = self._add_keyframe(frame, T_front, stamp)
            self._kf_frame.append(len(self._frame_stamps))
        k = len(self._kf_stamps) - 1
        self._frame_stamps.append(stamp)
        self._frame_kf.append(k)
        self._frame_rel.append(invert_se3(self._kf_front[k]) @ T_front)
        self.counters["frames"] += 1
        return FrameResult(T_world_base=self._frame_pose(len(self._frame_stamps) - 1), is_keyframe=is_keyframe,
                           trees_changed=trees_changed)

    def _frame_pose(self, i: int) -> np.ndarray:
        return self._kf_opt[self._frame_kf[i]] @ self._scaled(self._frame_rel[i])

    @property
    def _icp_drift(self) -> bool:
        """The front end's poses enter as absolute measurements in its drifting map frame ``Z(k)``."""
        return self.config.use_icp and self.config.icp_factor == "drift"

    def icp_scale(self) -> float:
        """The estimated scale of the front end's translations (1 when not estimated)."""
        return self._icp_scale_value

    @property
    def estimate(self) -> gtsam.Values:
        """ISAM2's full current estimate (live states and landmarks; computed on each read)."""
        return self.isam.calculateEstimate()

    def _scaled(self, T_rel: np.ndarray, scale: float | None = None) -> np.ndarray:
        """Front-end relative motion(s) (4,4) or (N,4,4) with the translation times the estimated ICP scale
        (or ``scale``)."""
        out = np.array(T_rel, float, copy=True)
        out[..., :3, 3] *= self.icp_scale() if scale is None else scale
        return out

    def _is_keyframe(self, stamp: float, T_front: np.ndarray) -> bool:
        if not self._kf_stamps:
            return True
        policy = self.config.keyframe
        rel = invert_se3(self._kf_front[-1]) @ T_front
        return (np.linalg.norm(rel[:3, 3]) >= policy.distance_m
                or rotation_angle(rel[:3, :3]) >= np.radians(policy.angle_deg)
                or stamp - self._kf_stamps[-1] >= policy.max_interval_s)

    def _skip(self, kind: str, reason: str) -> None:
        self.skipped[f"{kind}:{reason}"] += 1

    def _add_keyframe(self, frame: Frame, T_front: np.ndarray, stamp: float) -> list[TreeRecord]:
        started = time.perf_counter()
        try:
            return self._add_keyframe_timed(frame, T_front, stamp)
        finally:
            self.keyframe_seconds.append(time.perf_counter() - started)

    def _add_keyframe_timed(self, frame: Frame, T_front: np.ndarray, stamp: float) -> list[TreeRecord]:
        cfg = self.config
        k = len(self._kf_stamps)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        use_imu = cfg.use_imu and not self._imu_disabled_reason
        if k == 0:
            # the map's z is the accelerometer's up whenever there are samples, IMU factors or not: the trunk factor
            # takes the map's (x, y) plane for the level one the stems were detected in (with the front end's tilted
            # odometry frame as the map, the young loop without IMU factors came out 89 cm off, scale 0.961)
            guess = self._gravity_aligned(T_front, stamp)
            self._x0_initial = guess
            if cfg.use_landmarks and cfg.landmark.detect_in_level_frame:
                self._front_to_level = guess @ invert_se3(T_front)
            sigmas = np.r_[0.1, 0.1, 1e-3, 1e-3, 1e-3, 1e-3] if cfg.use_imu else np.full(6, 1e-3)
            graph.add(gtsam.PriorFactorPose3(X(0), pose3_from_matrix(guess), gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
            values.insert(X(0), pose3_from_matrix(guess))
            if self._icp_drift:
                # the front end's map frame at the first keyframe: defined by the first pose
                values.insert(Z(0), pose3_from_matrix(guess @ invert_se3(T_front)))
                graph.add(between_pose_factor(Z(0), X(0), T_front, self.noise.prior_pose()))
            if cfg.use_imu:
                v0 = np.zeros(3)
                if self.odom.last is not None:
                    v0 = guess[:3, :3] @ np.asarray(self.odom.last.linear_velocity, float)
                graph.add(gtsam.PriorFactorVector(V(0), v0, self.noise.prior_velocity()))
                graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), self.noise.prior_bias()))
                values.insert(V(0), v0)
                values.insert(B(0), gtsam.imuBias.ConstantBias())
            self.imu.integrate(stamp - 1e9, stamp, gtsam.imuBias.ConstantBias())  # drop what came before
            if cfg.use_landmarks and cfg.estimate_trunk_range_bias:
                bias0 = np.full(1, cfg.trunk_range_bias_prior_m)
                graph.add(gtsam.PriorFactorVector(D(0), bias0, self.noise.prior_trunk_range_bias()))
                values.insert(D(0), bias0)
        else:
            guess = self._add_motion_factors(frame, T_front, stamp, k, graph, values, use_imu)
        self._kf_stamps.append(stamp)
        self._kf_front.append(T_front)
        self._kf_opt = np.concatenate([self._kf_opt, guess[None]])
        self.odom.drop_before(stamp)
        changed_ids: set[int] = set()
        loop_closed = False
        if cfg.use_landmarks:
            changed_ids, loop_closed = self._landmark_factors(k, guess, stamp, graph, values)
        started = time.perf_counter()
        self._solver_update(graph, values)
        for _ in range(cfg.isam2.extra_iterations):
            self._solver_update()
        for _ in range(cfg.isam2.loop_iterations if loop_closed else 0):
            # a closure moves much of the map: relinearise now (robust weights follow the new residuals)
            self._solver_update(force_relinearize=True)
        self._marginalise_old_states(stamp)
        self._refresh()
        self.update_seconds.append(time.perf_counter() - started)
        if cfg.use_landmarks:
            changed_ids |= self._merge_duplicates(k)
        self.counters["keyframes"] += 1
        return [self._tree_record(self.landmarks.landmarks[i]) for i in sorted(changed_ids)
                if i in self.landmarks.landmarks and self.landmarks.landmarks[i].confirmed
                and self.landmarks.landmarks[i].merged_into is None]

    def _add_motion_factors(self, frame: Frame, T_front: np.ndarray, stamp: float, k: int,
                            graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, use_imu: bool) -> np.ndarray:
        """ICP, wheel and IMU factors from keyframe k-1 to k; returns the initial guess of X(k)."""
        cfg = self.config
        prev = k - 1
        t0 = self._kf_stamps[prev]
        dt = stamp - t0
        T_prev = self._kf_opt[prev]
        rel_front = invert_se3(self._kf_front[prev]) @ T_front
        constrained = 0
        guess = T_prev @ self._scaled(rel_front)
        icp_ok = cfg.use_icp and frame.information is not None and frame.status == "ok"
        if self._icp_drift:
            # the front end's map frame drifts slowly; a failed registration may have moved it: a loose link
            step = float(np.linalg.norm(rel_front[:3, 3]))
            drift = self.noise.icp_drift(step, T_front) if icp_ok else self.noise.fallback_between()
            graph.add(gtsam.BetweenFactorPose3(Z(prev), Z(k), gtsam.Pose3(), drift))
            values.insert(Z(k), self.isam.calculateEstimatePose3(Z(prev)))
        if not cfg.use_icp:
            self._skip("icp", "disabled")
        elif not icp_ok:
            self._skip("icp", frame.reason or "registration_failed")
        elif self._icp_drift:
            noise = self.noise.icp_between(frame.information)
            if self._icp_scale_in_graph:
                graph.add(scaled_between_factor(Z(k), X(k), S(0), T_front, noise, origin=self._icp_scale_origin))
            else:
                graph.add(between_pose_factor(Z(k), X(k), T_front, noise))
            constrained += 1
        else:
            if self._icp_scale_in_graph:
                graph.add(scaled_between_factor(X(prev), X(k), S(0), rel_front, self.noise.icp_between(frame.information)))
            else:
                graph.add(between_pose_factor(X(prev), X(k), rel_front, self.noise.icp_between(frame.information)))
            constrained += 1
        rel_odom, why = self.odom.relative(t0, stamp)
        if not cfg.use_wheel:
            self._skip("wheel", "disabled")
        elif rel_odom is None:
            self._skip("wheel", why)
        else:
            graph.add(between_pose_factor(X(prev), X(k), rel_odom, self.noise.wheel_between(rel_odom, slope_angle(T_prev), dt)))
            constrained += 1
            if not cfg.use_icp:
                guess = T_prev @ rel_odom
        if cfg.use_imu:
            velocity_guess = (guess[:3, 3] - T_prev[:3, 3]) / max(dt, 1e-3)
            bias_prev = (self.isam.calculateEstimateConstantBias(B(prev)) if self.isam.valueExists(B(prev))
                         else gtsam.imuBias.ConstantBias())
            added = False
            if not use_imu:
                self.imu.integrate(t0, stamp, bias_prev)
                self._skip("imu", self._imu_disabled_reason)
            else:
                # the frames since keyframe prev: their partial preintegrations place them between the keyframes
                between = list(range(self._kf_frame[prev] + 1, len(self._frame_stamps))) if cfg.frames_from_imu else []
                pre = self.imu.integrate(t0, stamp, bias_prev, [self._frame_stamps[i] for i in between])
                if pre.measurements is None:
                    self._skip("imu", pre.reason)
                else:
                    v_prev = self.isam.calculateEstimateVector(V(prev)) if self.isam.valueExists(V(prev)) else velocity_guess
                    pose_pred, v_pred = predict(pre.measurements, T_prev, v_prev, bias_prev)
                    if self._imu_consistent(pose_pred, guess, dt):
                        graph.add(imu_factor(X(prev), V(prev), X(k), V(k), B(prev), B(k), pre.measurements))
                        velocity_guess = v_pred
                        constrained += 1
                        added = True
                        if between and len(pre.partial) == len(between):
                            self._bridges[prev] = (pre.measurements.deltaRij().matrix(),
                                                   np.asarray(pre.measurements.deltaPij(), float), dt)
                            self._bridged.update(zip(between, pre.partial))
                            self.counters["frames_from_imu"] += len(between)
                    else:
                        self._skip("imu", "inconsistent_with_lidar_and_wheels")
            if added:
                self.counters["imu_factors"] += 1
            elif not self.counters["imu_factors"] and not self._roll_pitch_anchored:
                # the first pose's roll and pitch were left to the IMU's gravity: with no IMU factor yet, pin them
                # (the oldest pose still in the window, if the first one has left it)
                first = self._first_live_kf
                anchor = self._x0_initial if first == 0 else self._kf_opt[first]
                graph.add(gtsam.PriorFactorPose3(X(first), pose3_from_matrix(anchor), self.noise.prior_pose()))
                self._roll_pitch_anchored = True
            if not added:
                graph.add(gtsam.BetweenFactorVector(V(prev), V(k), np.zeros(3), self.noise.velocity_between(dt)))
                graph.add(gtsam.BetweenFactorConstantBias(B(prev), B(k), gtsam.imuBias.ConstantBias(), self.noise.bias_between(dt)))
            values.insert(V(k), np.asarray(velocity_guess, float))
            values.insert(B(k), bias_prev)
        else:
            self._skip("imu", "disabled")
        if constrained == 0:
            self._skip("step", "unconstrained_fallback_link")
            graph.add(between_pose_factor(X(prev), X(k), rel_front, self.noise.fallback_between()))
        values.insert(X(k), pose3_from_matrix(guess))
        return guess

    def _gravity_aligned(self, T_front: np.ndarray, stamp: float) -> np.ndarray:
        """The first pose with roll and pitch from the accelerometer (gravity), yaw and position from the front end.

        The front end starts in the odometry frame, which is not level on a slope; the IMU factors need a
        gravity-aligned world. A reading that points down means a wrong IMU extrinsic: the IMU is disabled.
        """
        force = self.imu.mean_specific_force(stamp - 0.5, stamp)
        if force is None:
            return T_front
        T_base_imu = self.imu.params.getBodyPSensor().matrix()
        up_base = T_base_imu[:3, :3] @ force
        rate = self.imu.mean_angular_rate(stamp - 0.5, stamp)
        if rate is not None and self.odom.last is not None:
            # less the centripetal acceleration of a turning vehicle (omega x v, base frame): 0.1 m/s^2, a 10 mrad
            # tilt, at 1 m/s on a 10 m circle, which nothing corrects when no IMU factor is added
            velocity = np.asarray(self.odom.last.linear_velocity, float)
            up_base = up_base - np.cross(T_base_imu[:3, :3] @ rate, velocity)
        g = self.config.imu.gravity
        if not 0.7 * g < np.linalg.norm(up_base) < 1.3 * g:
            self._skip("imu", "gravity_check_inconclusive")
            return T_front
        up_world = T_front[:3, :3] @ (up_base / np.linalg.norm(up_base))
        if up_world[2] < np.cos(np.radians(45.0)):
            self._imu_disabled_reason = "gravity_not_up_check_imu_extrinsic"
            log.warning("the IMU's gravity points %.0f deg away from up in the base frame: wrong IMU extrinsic? "
                        "IMU factors are not added", np.degrees(np.arccos(np.clip(up_world[2], -1, 1))))
            return T_front
        axis = np.cross(up_world, [0.0, 0.0, 1.0])
        angle = np.arctan2(np.linalg.norm(axis), up_world[2])
        if np.linalg.norm(axis) < 1e-12:
            return T_front
        tilt = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        out = T_front.copy()
        out[:3, :3] = tilt @ T_front[:3, :3]
        return out

    def _imu_consistent(self, pose_pred: np.ndarray, guess: np.ndarray, dt: float) -> bool:
        """IMU prediction against the lidar/wheel guess; a run of misfits disables the IMU (wrong extrinsic, bad driver)."""
        err_t = np.linalg.norm(pose_pred[:3, 3] - guess[:3, 3])
        err_r = rotation_angle(pose_pred[:3, :3].T @ guess[:3, :3])
        ok = err_t <= 0.5 + 0.2 * dt and err_r <= np.radians(10.0)
        self._imu_inconsistent_run = 0 if ok else self._imu_inconsistent_run + 1
        if self._imu_inconsistent_run >= 5:
            self._imu_disabled_reason = "disabled_after_5_inconsistent_intervals"
            log.warning("IMU disagrees with lidar and wheels on 5 keyframe intervals in a row "
                        "(wrong extrinsic or bad IMU?); IMU factors are no longer added")
        return ok

    # --- landmarks ------------------------------------------------------------------------------
    def _submap_poses(self, k: int) -> list[np.ndarray]:
        """The poses (4x4, front end's map frame) the recent clouds are placed with for keyframe k's detection.

        The front end's own poses, except with ``landmark.submap_from_imu`` the frames before keyframe k: those
        come from the graph (the IMU's bridge between keyframes, else the keyframe's pose times the front end's
        motion), moved into the front end's frame at keyframe k, so that only their motion relative to k counts.
        """
        poses = [T for T, _ in self._recent]
        n = len(self._frame_stamps)  # keyframe k's own frame, the last recent one, is not filed yet
        if not self.config.landmark.submap_from_imu or len(poses) < 2 or n < len(poses) - 1:
            return poses
        to_front = self._kf_front[k] @ invert_se3(self._kf_opt[k])  # the graph's map -> the front end's, at k
        idx = list(range(n - (len(poses) - 1), n))
        graph = [self._frame_pose(i) for i in idx]
        bridged = [m for m, i in enumerate(idx) if i in self._bridged and self._frame_kf[i] in self._bridges]
        if bridged:
            placed = self._bridged_poses(self._kf_opt, np.array([idx[m] for m in bridged]))
            for m, P in zip(bridged, placed):
                graph[m] = P
        return [to_front @ P for P in graph] + [poses[-1]]

    def _local_cloud(self, T_front: np.ndarray, poses: list[np.ndarray] | None = None) -> np.ndarray:
        """The last few frames' clouds in the current keyframe's base frame (placed with ``poses``, front end's map
        frame; default the front end's own)."""
        T_inv = invert_se3(T_front)
        poses = [T for T, _ in self._recent] if poses is None else poses
        reach = self.config.landmark.max_range_m + 1.0  # what lies beyond cannot become a landmark
        parts = []
        for T, (_, cloud) in zip(poses, self._recent):  # each frame cut to the reach, then joined (np.compress: no boolean index)
            if len(cloud):
                part = transform_points(T_inv @ T, cloud)
                x, y = part[:, 0], part[:, 1]
                parts.append(np.compress(x * x + y * y <= reach * reach, part, axis=0))
        return np.concatenate(parts) if parts else np.zeros((0, 3))

    def _detect(self, T_front: np.ndarray, stamp: float, poses: list[np.ndarray] | None = None) -> list[TrunkDetection]:
        if self.detector is None:
            self._skip("landmarks", "no_trunk_detector")
            return []
        cloud = self._local_cloud(T_front, poses)
        if len(cloud) == 0:
            self._skip("landmarks", "no_detection_cloud_in_frames")
            return []
        detections = self.detector(cloud, stamp)
        max_range = self.config.landmark.max_range_m
        return [d for d in detections if np.linalg.norm(np.asarray(d.point_base)[:2]) <= max_range
                and np.all(np.isfinite(d.point_base)) and np.isfinite(d.radius) and d.radius > 0]

    def _landmark_factors(self, k: int, guess: np.ndarray, stamp: float,
                          graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> tuple[set[int], bool]:
        """Detect, associate, create/confirm landmarks and add their factors; then try a loop closure."""
        cfg = self.config
        lmap = self.landmarks
        # the detector expects stems standing along z: give it the submap in the keyframe's gravity-level frame
        # (the front end's pose levelled by the first keyframe's gravity: the same frame in every run of a recording)
        T_front = self._kf_front[k]
        T_det_front = T_front
        if cfg.landmark.detect_in_level_frame:
            T_det_front = invert_se3(self._front_to_level) @ level_frame(self._front_to_level @ T_front)
        poses = self._submap_poses(k)
        detections = self.inputs.detect(lambda T, t: self._detect(T, t, poses), T_det_front, stamp,
                                        self.skipped)  # recorded for restore()
        changed: set[int] = set()
        if len(detections) < 3:
            self._skip("landmarks", "fewer_than_3_trunks")
        if detections:
            T_base_det = invert_se3(T_front) @ T_det_front
            points_det = np.array([np.asarray(d.point_base, float) for d in detections])
            heights = np.array([np.nan if d.height_above_ground is None else d.height_above_ground for d in detections])
            points = transform_points(T_base_det, points_det)  # the axis points in the base frame
            if cfg.landmark.axis_point_at_origin_height:  # no lever arm from roll/pitch to the sighting (config.py)
                # moved to the base's height along the best vertical at hand: with IMU factors the graph's (the guess's,
                # from the optimised previous keyframe), else the detection frame's (the front end's tilt since the
                # first keyframe's gravity). The latter was 3 mrad off on the young loop where the graph's was 0.3,
                # times the sightings' heights above the base, up to 4 m on its slope.
                up = guess[2, :3] if self._imu_holds_tilt() else T_base_det[:3, 2]  # the vertical in the base frame
                lift = points @ up
                heights = heights - lift
                points = points - lift[:, None] * up
            radii = np.array([float(d.radius) for d in detections])
            R2 = (guess @ T_base_det)[:2, :2]
            cov_det = np.stack([self.noise.landmark_covariance(d.covariance_xy, p) for d, p in zip(detections, points_det)])
            cov_world = np.einsum("ij,djk,lk->dil", R2, cov_det, R2)
            world = transform_points(guess, points)
            ids = lmap.associate(world[:, :2], cov_world, radii, guess[:2, 3], cfg.landmark.sigma_xy_m)
            for i in range(len(detections)):
                lm = lmap.landmarks[ids[i]] if ids[i] >= 0 else lmap.new_landmark(world[i, :2])
                point = points[i]
                if cfg.landmark.radius_consensus > 0 and lm.observations:
                    # a one-sided arc's centre errs along the line of sight with its radius: move it by a share of the
                    # radius' difference to the landmark's consensus (the median of its sightings, this one included)
                    consensus = float(np.median([o.radius for o in lm.observations] + [radii[i]]))
                    point = point + cfg.landmark.radius_consensus * (consensus - radii[i]) * line_of_sight(point)
                obs = Observation(k, point, cov_world[i], radii[i], stamp, world[i, 2] - heights[i])
                lm.observations.append(obs)
                changed.add(lm.landmark_id)
                if lm.in_graph:
                    graph.add(self._trunk_factor(k, lm.landmark_id, obs))
                elif len(lm.observations) >= cfg.landmark.confirm_after:
                    self._confirm(lm, graph, values)
                else:
                    lm.xy = self._observed_xy(lm)
        lmap.prune(k)
        loop_closed = False
        if cfg.use_loop_closure:
            loop_closed = self._try_loop_closure(k, guess, graph, values)
        self.counters["landmarks_confirmed"] = len(lmap.confirmed())
        return changed, loop_closed

    def _imu_holds_tilt(self) -> bool:
        """IMU factors tie the keyframes' roll and pitch to gravity (the graph's vertical is the better one)."""
        return self.config.use_imu and not self._imu_disabled_reason and self.counters["imu_factors"] > 0

    def _trunk_factor(self, k: int, landmark_id: int, obs: Observation) -> gtsam.CustomFactor:
        """The observation factor of X(k) and L(landmark_id), with the shared range bias D(0) when estimated."""
        bias_key = D(0) if self.config.estimate_trunk_range_bias else None
        return trunk_factor(X(k), L(landmark_id), obs.point_base, self.noise.landmark(obs.covariance_world), bias_key)

    def _add_trunk_factor(self, graph: gtsam.NonlinearFactorGraph, landmark_id: int, obs: Observation) -> None:
        """The observation's factor, unless its keyframe has left the window (then counted as skipped)."""
        if obs.keyframe < self._first_live_kf:
            self._skip("landmarks", "observation_before_window")
            return
        graph.add(self._trunk_factor(obs.keyframe, landmark_id, obs))

    def _observed_xy(self, lm: Landmark) -> np.ndarray:
        """World-plane position of a landmark from its observations and the current keyframe poses."""
        poses = self._kf_opt[[o.keyframe for o in lm.observations]]
        points = np.array([o.point_base for o in lm.observations])
        return np.mean(np.einsum("nij,nj->ni", poses[:, :3, :3], points) + poses[:, :3, 3], axis=0)[:2]

    def _confirm(self, lm: Landmark, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """A tentative landmark seen often enough enters the graph with all its observations.

        The first one also brings the ICP scale ``S(0)``: only trunk sightings observe it without bias
        (wheel odometry slips 2-5 %, which would make a scale estimated from it far worse than none).
        """
        if self.config.use_icp and self.config.estimate_icp_scale and not self._icp_scale_in_graph:
            graph.add(gtsam.PriorFactorVector(S(0), np.ones(1), self.noise.prior_icp_scale()))
            values.insert(S(0), np.ones(1))
            self._icp_scale_in_graph = True
            self._icp_scale_origin = self._kf_front[-1][:3, 3].copy()
        lm.xy = self._observed_xy(lm)
        lm.confirmed = lm.in_graph = True
        values.insert(L(lm.landmark_id), lm.xy.copy())
        for obs in lm.observations:
            self._add_trunk_factor(graph, lm.landmark_id, obs)

    def _merge(self, keep: Landmark, merged: Landmark, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """``merged`` is the same trunk as ``keep``: tie them in the graph; later sightings go to ``keep``."""
        if merged.in_graph:
            noise = self.noise.robust(gtsam.noiseModel.Isotropic.Sigma(2, self.config.landmark.sigma_xy_m))
            graph.add(landmark_merge_factor(L(keep.landmark_id), L(merged.landmark_id), noise))
        elif keep.in_graph:
            for obs in merged.observations:
                self._add_trunk_factor(graph, keep.landmark_id, obs)
        merged.merged_into = keep.landmark_id
        keep.observations = sorted(keep.observations + merged.observations, key=lambda o: o.keyframe)
        self.landmarks.merged += 1

    def _merge_duplicates(self, k: int) -> set[int]:
        pairs = self.landmarks.duplicate_pairs(self._kf_opt[k][:2, 3])
        if not pairs:
            return set()
        graph = gtsam.NonlinearFactorGraph()
        for keep, merged in pairs:
            self._merge(self.landmarks.landmarks[keep], self.landmarks.landmarks[merged], graph, gtsam.Values())
        self._solver_update(graph, gtsam.Values())
        self._refresh()
        self.counters["landmarks_merged_duplicates"] += len(pairs)
        return {keep for keep, _ in pairs}

    def _try_loop_closure(self, k: int, guess: np.ndarray, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> bool:
        """Match recently created landmarks against old ones near the vehicle; merge the verified pairs."""
        loop = self.config.loop
        lmap = self.landmarks
        robot = guess[:2, 3]
        gap = loop.min_keyframe_gap
        old = [lm for lm in lmap.confirmed() if lm.last_keyframe < k - gap and np.linalg.norm(lm.xy - robot) < loop.search_radius_m]
        if len(old) < loop.min_inliers:
            return False
        current = [lm for lm in lmap.active() if lm.first_keyframe > k - gap and lm.last_keyframe >= k - 2
                   and not any(o.keyframe < k - gap for o in lm.observations)]
        if len(current) < loop.min_inliers:
            self._skip("loop", "fewer_new_trunks_than_min_inliers")
            return False
        self.counters["loop_attempts"] += 1
        attempt = match_constellation(np.array([lm.xy for lm in current]), np.array([lm.radius for lm in current]),
                                      np.array([lm.xy for lm in old]), np.array([lm.radius for lm in old]),
                                      loop, self.config.landmark.radius_tolerance_m, self._rng, anchor_xy=robot)
        if attempt.match is None:
            self.counters[f"loop_rejected_{attempt.reason}"] += 1
            return False
        for c, o in attempt.match.pairs:
            self._merge(old[o], current[c], graph, values)
        self.counters["loop_closures"] += 1
        self.counters["loop_landmarks_reassociated"] += len(attempt.match.pairs)
        self._last_loop_kf = k
        log.info("loop closure at keyframe %d: %d trunks re-associated, rms %.3f m",
                 k, len(attempt.match.pairs), attempt.match.rms_m)
        return True

    # --- solver ---------------------------------------------------------------------------------
    def _slot(self, stamp: float) -> int:
        """Index of the quarter-window time slot of ``stamp`` (s); keyframe states leave the window a slot at a time."""
        return int(np.floor(stamp / (self.config.isam2.window_s / 4.0)))

    def _age_group(self, k: int) -> int:
        """Elimination-order group of keyframe k's states: the rank of its time slot among the live ones
        (the map keys' group is the number of live slots: last)."""
        return self._live_slots.index(self._slot(self._kf_stamps[k]))

    def _rebuild_groups(self) -> None:
        """The elimination-order group of every live key, after the live slots changed."""
        self._groups = gtsam.KeyGroupMap()
        for k in range(self._first_live_kf, len(self._kf_keys)):
            group = self._age_group(k)
            for key in self._kf_keys[k]:
                self._groups.insert2(key, group)
        for key in self._map_keys:
            self._groups.insert2(key, len(self._live_slots))

    def _file_new_keys(self, values: gtsam.Values) -> None:
        """File the keys of ``values`` as map keys (L, S, D) or the newest keyframe's states, with their
        elimination-order group when there is a window (a new keyframe's time slot may open a new group)."""
        if len(self._kf_keys) < len(self._kf_stamps):
            self._kf_keys.append([])
            if self._groups is not None and self._slot(self._kf_stamps[-1]) not in self._live_slots:
                self._live_slots.append(self._slot(self._kf_stamps[-1]))
                self._rebuild_groups()
        for key in values.keys():
            if chr(gtsam.Symbol(key).chr()) in "lsd":
                self._map_keys.append(key)
                if self._groups is not None:
                    self._groups.insert2(key, len(self._live_slots))
            else:
                self._kf_keys[-1].append(key)
                if self._groups is not None:
                    self._groups.insert2(key, self._age_group(len(self._kf_keys) - 1))

    def _solver_update(self, graph: gtsam.NonlinearFactorGraph | None = None, values: gtsam.Values | None = None,
                       force_relinearize: bool = False) -> None:
        """ISAM2 update with the new ``values`` (their keys filed first, ``_file_new_keys``).

        With a window, every update constrains the elimination order by age (GTSAM's constrained COLAMD over the
        re-eliminated variables): the states of older time slots first, the map keys last. Every subtree of the
        Bayes tree then holds only states as old as its root or older, so that the oldest slot's states are
        leaves when it leaves the window (``ISAM2.marginalizeLeaves`` needs that). COLAMD takes group numbers only
        up to the number of variables it orders, so as many of the newest states as there are groups are re-eliminated.
        """
        graph = gtsam.NonlinearFactorGraph() if graph is None else graph
        values = gtsam.Values() if values is None else values
        self._file_new_keys(values)
        if self._factor_log is not None:
            self._factor_log.add(graph)
        if self._groups is None:
            self.isam.update(graph, values, [], None, None, None, force_relinearize)
            return
        # COLAMD takes group numbers up to the number of variables it orders: re-eliminate at least that many
        marked, n = gtsam.KeyList(), 0
        for keys in reversed(self._kf_keys):
            for key in keys:
                marked.push_back(key)
            n += len(keys)
            if n >= len(self._live_slots):
                break
        self.isam.update(graph, values, [], self._groups, None, marked, force_relinearize)

    def _marginalise_old_states(self, stamp: float) -> None:
        """Marginalise the states of the time slot (a quarter window) that has left ``isam2.window_s`` before ``stamp`` (s).

        ``ISAM2.marginalizeLeaves`` replaces them by a linear marginal on what they touched (the elimination order
        kept them leaves, see ``_solver_update``); their poses keep their last estimate; landmarks, S(0), D(0) stay.
        """
        window = self.config.isam2.window_s
        if window is None:
            return
        slot = window / 4.0
        newest = self._slot(self._kf_stamps[-1])
        n_slots = len(self._live_slots)
        while len(self._live_slots) > 1 and self._live_slots[0] != newest and (self._live_slots[0] + 1) * slot < stamp - window:
            stop = int(np.searchsorted(self._kf_stamps, (self._live_slots[0] + 1) * slot, side="left"))
            self._read_poses(self._first_live_kf, stop)
            keys = [key for k in range(self._first_live_kf, stop) for key in self._kf_keys[k]]
            leaving = gtsam.KeyList()
            for key in keys:
                leaving.push_back(key)
            if self._factor_log is not None:  # their last estimate, where the final batch starts them
                self._factor_log.freeze(self.isam, keys)
            self.isam.marginalizeLeaves(leaving)
            self._first_live_kf = stop
            self._live_slots.pop(0)
            self.counters["marginalisations"] += 1
        if len(self._live_slots) != n_slots:
            self._rebuild_groups()

    def _read_poses(self, start: int, stop: int) -> None:
        """Keyframe poses ``start:stop`` (live ones) from ISAM2 into ``_kf_opt``."""
        for k in range(start, stop):
            self._kf_opt[k] = self.isam.calculateEstimatePose3(X(k)).matrix()

    def _sync_poses(self) -> None:
        """Every live keyframe pose from ISAM2 (after a loop closure the whole window may have moved)."""
        if not self._kf_synced:
            self._read_poses(self._first_live_kf, max(len(self._kf_stamps) - self._recent_keyframes, 0))
            self._kf_synced = True

    # --- results --------------------------------------------------------------------------------
    def _refresh(self) -> None:
        """Read back what the next keyframe needs: the recent keyframe poses, the landmarks, S(0) and D(0)."""
        n = len(self._kf_stamps)
        start = max(self._first_live_kf, n - self._recent_keyframes)
        self._read_poses(start, n)
        self._kf_synced = start == self._first_live_kf
        if self.isam.valueExists(S(0)):
            self._icp_scale_value = float(self.isam.calculateEstimateVector(S(0))[0])
        if self.isam.valueExists(D(0)):
            self._range_bias_value = float(self.isam.calculateEstimateVector(D(0))[0])
        for lm in self.landmarks.landmarks.values():
            if lm.in_graph:
                lm.xy = np.asarray(self.isam.calculateEstimatePoint2(L(lm.landmark_id)))
            elif lm.merged_into is None:
                lm.xy = self._observed_xy(lm)

    # --- checkpoints ----------------------------------------------------------------------------
    def state(self) -> GraphState:
        """A picklable checkpoint: the recorded inputs (``slam.graph.checkpoint``), not the ISAM2 tree."""
        return graph_state(self)

    def restore(self, state: GraphState) -> None:
        """Rebuild the graph of ``state()`` by replaying its inputs into a fresh ISAM2 (no detection is re-run).

        Raises ``StateError`` (and leaves this back end untouched) if it is not fresh or the replay differs.
        """
        if len(self.inputs) or self._frame_stamps:
            from slam.pipeline import StateError

            raise StateError("a graph back end can only be restored before it gets any input")
        fresh = type(self)(self.config, self._extrinsics, trunk_detector=self.detector, seed=getattr(state, "seed", self._seed))
        restore_graph(fresh, state)
        self.__dict__.update(fresh.__dict__)

    def smooth(self) -> bool:
        """The final results from one batch over the whole graph, when states were marginalised (``isam2.final_batch``).

        ``FactorLog.optimise``: Levenberg-Marquardt over every factor ever given to ISAM2, from the marginalised
        states' last estimate and ISAM2's; ``trajectory``, ``keyframes`` and ``trees`` give its poses, ICP scale and
        landmarks until the next keyframe. The live estimate (ISAM2 and its window) is left as it is. Returns
        whether the final results come from a batch; a failed batch is logged and counted (``final_batch_failed``)
        and the window's estimate stays the result.
        """
        if self._factor_log is None or self._first_live_kf == 0:
            return False
        if self._batch() is not None:
            return True
        n = len(self._kf_stamps)
        try:
            result = self._factor_log.optimise(self.isam)
            poses = np.stack([result.values.atPose3(X(k)).matrix() for k in range(n)])
        except RuntimeError as exc:
            self.counters["final_batch_failed"] += 1
            log.warning("the final batch over the whole graph failed (%s): the window's estimate stays", exc)
            return False
        if not np.all(np.isfinite(poses)):
            self.counters["final_batch_failed"] += 1
            log.warning("the final batch over the whole graph gave non-finite poses: the window's estimate stays")
            return False
        self._smoothed = (n, poses, result)
        log.info("final batch over %d factors: %d iterations, %.1f s, error %.1f -> %.1f", result.factors,
                 result.iterations, result.seconds, result.error_before, result.error_after)
        return True

    def _batch(self) -> tuple[np.ndarray, BatchResult] | None:
        """The final batch's keyframe poses (K,4,4) and result while it is current (no keyframe came since), else None."""
        if self._smoothed is None or self._smoothed[0] != len(self._kf_stamps):
            return None
        return self._smoothed[1], self._smoothed[2]

    def _final_keyframes(self) -> tuple[np.ndarray, float]:
        """Keyframe poses (K,4,4) and ICP scale of the results: the final batch's while it is current, else the live ones."""
        batch = self._batch()
        if batch is None:
            self._sync_poses()
            return self._kf_opt, self.icp_scale()
        poses, result = batch
        scale = float(result.values.atVector(S(0))[0]) if result.values.exists(S(0)) else self.icp_scale()
        return poses, scale

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (N,) and optimised poses (N,4,4) of every frame (from the final batch after ``smooth``)."""
        if not self._frame_stamps:
            return np.zeros(0), np.zeros((0, 4, 4))
        kf_poses, scale = self._final_keyframes()
        stamps = np.asarray(self._frame_stamps)
        kf = np.asarray(self._frame_kf)
        poses = np.einsum("nij,njk->nik", kf_poses[kf], self._scaled(np.stack(self._frame_rel), scale))
        if self._bridged:  # the frames between two keyframes that the IMU joined: from the IMU, not the front end
            idx = np.fromiter(self._bridged, dtype=np.int64, count=len(self._bridged))
            poses[idx] = self._bridged_poses(kf_poses, idx)
        return stamps, poses

    def _bridged_poses(self, kf_poses: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Poses (F,4,4) of the IMU-bridged frames ``frames`` (indices into the frames, each in ``_bridged``), placed
        by the IMU between their keyframe's and the next keyframe's pose in ``kf_poses`` (K,4,4)."""
        k = np.asarray(self._frame_kf)[frames]
        part = [self._bridged[i] for i in frames.tolist()]
        whole = [self._bridges[j] for j in k.tolist()]
        return bridge_poses(kf_poses[k], kf_poses[k + 1], np.stack([r for r, _ in part]), np.stack([p for _, p in part]),
                            np.asarray(self._frame_stamps)[frames] - np.asarray(self._kf_stamps)[k],
                            np.stack([w[0] for w in whole]), np.stack([w[1] for w in whole]),
                            np.array([w[2] for w in whole]), self.config.imu.gravity)

    def keyframes(self, live: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (K,) and optimised poses (K,4,4) of the keyframes: the final batch's after ``smooth``, else (and with
        ``live``) the live estimate (marginalised ones: their last estimate)."""
        if live:
            self._sync_poses()
            return np.asarray(self._kf_stamps), self._kf_opt.copy()
        return np.asarray(self._kf_stamps), self._final_keyframes()[0].copy()

    def _tree_record(self, lm: Landmark, xy: np.ndarray | None = None) -> TreeRecord:
        """The landmark's record, at ``xy`` (m, world plane) if given, else at its live position."""
        sigma = lm.radius_sigma
        xy = lm.xy if xy is None else xy
        return TreeRecord(tree_id=lm.landmark_id, x=float(xy[0]), y=float(xy[1]), z_ground=lm.z_ground,
                          dbh_m=2.0 * lm.radius, dbh_sigma_m=2.0 * sigma if np.isfinite(sigma) else float("nan"),
                          status="ok", n_observations=len(lm.observations), updated_at=float(lm.observations[-1].stamp))

    def trees(self) -> list[TreeRecord]:
        """One record per confirmed landmark (id = landmark id, stable; positions from the final batch after ``smooth``)."""
        batch = self._batch()
        values = None if batch is None else batch[1].values

        def xy(lm: Landmark) -> np.ndarray | None:
            key = L(lm.landmark_id)
            return np.asarray(values.atPoint2(key)) if values is not None and values.exists(key) else None

        return [self._tree_record(lm, xy(lm)) for lm in sorted(self.landmarks.confirmed(), key=lambda lm: lm.landmark_id)]

    def skipped_factors(self) -> dict[str, int]:
        """``"kind:reason" -> count`` of every factor that was not added."""
        return dict(self.skipped)

    def stats(self) -> dict[str, int | float]:
        out: dict[str, int | float] = dict(self.counters)
        out["landmarks_tentative"] = sum(1 for lm in self.landmarks.active() if not lm.confirmed)
        out["landmarks_pruned"] = self.landmarks.pruned
        out["landmarks_merged"] = self.landmarks.merged
        out.setdefault("loop_closures", 0)
        out["icp_scale"] = self.icp_scale()
        out["trunk_range_bias_m"] = self._range_bias_value
        out["keyframes_marginalised"] = self._first_live_kf
        batch = self._batch()
        if batch is not None:
            result = batch[1]
            out.update(final_batch_s=result.seconds, final_batch_iterations=result.iterations,
                       final_batch_factors=result.factors, final_batch_error_before=result.error_before,
                       final_batch_error_after=result.error_after, final_icp_scale=self._final_keyframes()[1])
        for key, n in self.skipped.items():
            out["skipped_factor_" + key.replace(":", "_")] = n
        if self.update_seconds:
            out["isam2_update_ms_median"] = 1e3 * float(np.median(self.update_seconds))
            out["isam2_update_ms_p99"] = 1e3 * float(np.percentile(self.update_seconds, 99))
        if self.keyframe_seconds:
            out["keyframe_ms_median"] = 1e3 * float(np.median(self.keyframe_seconds))
            out["keyframe_ms_p99"] = 1e3 * float(np.percentile(self.keyframe_seconds, 99))
        return out
