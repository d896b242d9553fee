"""The transport-free mapping pipeline: typed messages in, poses, trees and a map out.

It knows nothing of bags or Zenoh: the bag mapper and the Zenoh service make
the same ``handle_imu`` / ``handle_odom`` / ``handle_scan`` calls. Per scan
(the paper's Algorithm 1 with deskewing and IMU + odometry fusion):

1. predict the pose from the previous one and the motion prior (IMU gyro + wheel speed);
2. deskew the sweep to its stamp with the same motion prior;
3. register the downsampled scan against the local map (small_gicp VGICP);
4. on a rejected registration fall back to the prediction and keep the scan out of the maps;
5. hand the frame to the back end (icp mode: kept as is; graph mode: GTSAM).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from slam.backend import OdometryBackend, make_backend
from slam.deskew import deskew_scan
from slam.frame import Extrinsics, Frame
from slam.localmap import LocalMap, VoxelMap, VoxelSet, cover_scan
from slam.motion import MotionPrior
from slam.registration import preprocess, register_scan
from slam.types import ImuSample, OdomSample, Scan, TreeRecord
from treeslam.blas import limit_blas_threads
from treeslam.geometry import invert_se3, se3_from_quat, transform_points
from treeslam.errors import TreeslamError
from treeslam.progress import ProgressCallback

log = logging.getLogger(__name__)


class StateError(TreeslamError):
    """A checkpoint cannot be restored into this pipeline."""


@dataclass(frozen=True)
class ScanResult:
    """The pipeline's answer to one scan.

    ``T_world_base`` (4,4) the pose at ``stamp``; ``status`` "ok", "odometry_fallback" or "skipped";
    ``reason`` why it fell back or was skipped; ``trees_changed`` trees this scan changed (graph mode).
    """

    stamp: float
    T_world_base: np.ndarray
    status: str
    reason: str = ""
    trees_changed: list[TreeRecord] = field(default_factory=list)


@dataclass(frozen=True)
class MapResult:
    """A finished (or interrupted) run: per-scan stamps (N,) and poses (N,4,4), the map (M,3) float32,
    the trees on that map, the counters, and ``complete`` (False for a partial run)."""

    stamps: np.ndarray
    poses: np.ndarray
    map_points: np.ndarray
    trees: list[TreeRecord]
    stats: dict
    complete: bool = True
    tree_estimates: list = field(default_factory=list)
    """The DBH library's full per-tree results (``dbh.estimate.TreeDbh``), what ``trees.csv`` holds."""
    map_poses: np.ndarray | None = None
    """The poses (N,4,4) the map was rebuilt from when they are not ``poses``: graph mode's poses refined on the
    map's stems (``slam.graph.stem_alignment``). ``poses`` stay the graph's estimate of the vehicle's motion; the
    refinement also absorbs the clouds' own small errors (deskew), so it is a map placement, not a better
    trajectory (its APE is lower on the simulated loops, higher on the exhaustive runs: mature 0.38 -> 0.58 cm)."""
    map_hits: np.ndarray | None = None
    """Per map point (M,) unsigned ints, the points of its 2 cm voxel's pass it stands for (what the DBH fit weights by),
    or None when unknown (a run resumed from a checkpoint older than ``PipelineState.cloud_hits``)."""


@dataclass
class PipelineState:
    """Everything a ``Pipeline`` needs to resume (picklable plain data; the GICP target is rebuilt on restore)."""

    version: int
    mode: str
    counters: dict
    T_prev: np.ndarray | None
    t_prev: float | None
    recent_odom: list
    motion: dict
    local_map: dict
    map_points: np.ndarray | dict
    """icp mode: the output map's points; graph mode: the coverage map's ``VoxelSet.state()``."""
    clouds: list
    backend: object
    trees: list
    consecutive_fallbacks: int = 0
    cloud_slots: list | None = None
    """Graph mode, per cloud of ``clouds``: its points' slots in the coverage map's hit counts (``VoxelSet.insert``),
    or None when unknown (a state older than the saved hits, or resumed from one)."""
    cloud_hits: np.ndarray | None = None
    """With ``cloud_slots``: the hit counts (uint8) at those slots, clouds joined in order, when the state was taken."""


STATE_VERSION = 1
ODOMETRY_SLIP_FRACTION = 0.1
"""Across an input gap the ICP guess is the wheel odometry's pose change; skid-steer slip (on slopes, in mud) can
leave it this fraction of the distance driven off, so registration may move the guess that much more (m per m)."""


class Pipeline:
    """Transport-free SLAM: feed it time-ordered ``handle_*`` calls, then ``finish()``."""

    def __init__(self, config, extrinsics: Extrinsics | None = None, anchor: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """``anchor`` (stamps (N,), poses (N,4,4)), e.g. a simulator's truth trajectory or a GNSS fix: the first
        scan is placed at the anchor's pose at its stamp, so the map is in the anchor's frame (else the odometry frame)."""
        limit_blas_threads()  # idle BLAS threads spin on a core we need (treeslam.blas)
        self.config = config
        self.anchor = anchor
        self.extrinsics = extrinsics or Extrinsics.from_sensors(config.sensors)
        slam = config.slam
        self.motion = MotionPrior(self.extrinsics.T_base_imu[:3, :3], slip_window=slam.odom_slip_window)
        self.backend = make_backend(config, self.extrinsics)
        self.local_map = self._new_local_map()
        self._keep_clouds = slam.mode != "icp"
        self._cloud_store: list[tuple[float, np.ndarray]] = []  # ``_clouds``
        self._slot_store: list[np.ndarray] | None = []  # ``_cloud_slots``
        coverage = getattr(self.backend, "coverage", None)
        self._coverage_in_backend = coverage is not None
        """Graph mode with the back end in its own process: the coverage map is there too (``slam.graph.remote``),
        ``self.map`` is its proxy, and each scan's new voxels come back with the frame's reply (``_add_cloud``)."""
        if self._coverage_in_backend:
            self.map = coverage
            self.backend.on_cloud = self._add_cloud
        else:
            self.map = self._empty_map()
        self.counters: Counter = Counter()
        self.timings: Counter = Counter()
        """Seconds spent per stage (deskew, preprocess, register, local_map, map), summed over scans."""
        self._recent_odom: list[OdomSample] = []  # until the first scan: to place it in the odometry frame
        self._T_prev: np.ndarray | None = None
        self._t_prev: float | None = None
        self._consecutive_fallbacks = 0
        self._trees: list[TreeRecord] = []

    # --- sensor input -----------------------------------------------------------------------------
    def handle_imu(self, t: float, msg: ImuSample) -> None:
        """Gyro into the motion prior; the whole sample to the back end."""
        self.counters["imu"] += 1
        self.motion.add_imu(msg)
        self.backend.add_imu(msg)

    def handle_odom(self, t: float, msg: OdomSample) -> None:
        """Wheel speed into the motion prior; the whole sample to the back end."""
        self.counters["odom"] += 1
        if self._T_prev is None:
            self._recent_odom = [o for o in self._recent_odom if o.stamp > msg.stamp - 2.0] + [msg]
        self.motion.add_odom(msg)
        self.backend.add_odom(msg)

    def _skip(self, stamp: float, reason: str) -> ScanResult:
        self.counters["skipped"] += 1
        self.counters[f"skipped_{reason}"] += 1
        pose = self._T_prev if self._T_prev is not None else np.eye(4)
        return ScanResult(stamp, pose.copy(), "skipped", reason)

    def _initial_pose(self, stamp: float) -> np.ndarray:
        """The first scan's pose: the anchor's at ``stamp``, else the odometry pose (the map frame is the odometry frame), else the origin."""
        if self.anchor is not None:
            from treeslam.geometry import interpolate_poses

            stamps, poses = self.anchor
            return interpolate_poses(np.asarray(stamps, float), np.asarray(poses, float), np.array([stamp]))[0]
        if not self._recent_odom:
            return np.eye(4)
        before = [o for o in self._recent_odom if o.stamp <= stamp]
        odom = before[-1] if before else self._recent_odom[0]
        T_odom_base = se3_from_quat(odom.position, odom.orientation_xyzw)
        self._recent_odom = []
        return T_odom_base @ self.motion.relative_motion(odom.stamp, stamp)

    def handle(self, kind: str, t: float, msg) -> ScanResult | None:
        """Route one time-ordered ``(kind, t, msg)`` event ("scan", "imu" or "odom") to its handler.

        The one dispatch every event source (bags, the simulator, tests) uses; returns the
        ``ScanResult`` of a scan, None otherwise.
        """
        if kind == "scan":
            return self.handle_scan(t, msg)
        if kind == "imu":
            return self.handle_imu(t, msg)
        if kind == "odom":
            return self.handle_odom(t, msg)
        raise ValueError(f"unknown event kind {kind!r}; expected scan, imu or odom")

    def handle_scan(self, t: float, msg: Scan) -> ScanResult:
        """Register one sweep; returns its pose and status (skipped scans leave the trajectory untouched)."""
        slam = self.config.slam
        self.counters["scans"] += 1
        stamp = float(msg.stamp)
        if self._t_prev is not None and stamp <= self._t_prev:
            return self._skip(stamp, "out_of_order")
        points = np.asarray(msg.points, np.float32).reshape(-1, 3)
        times = np.asarray(msg.times, np.float32).reshape(-1)
        if len(times) != len(points):
            times = np.zeros(len(points), np.float32)
        x, y, z = points.T
        ranges = np.sqrt(x * x + y * y + z * z)  # np.linalg.norm(points, axis=1) bit for bit, in a seventh of the time
        keep = np.isfinite(ranges) & (ranges >= slam.min_range) & (ranges <= slam.max_range)
        n_keep = int(np.count_nonzero(keep))
        if n_keep < slam.min_points:
            return self._skip(stamp, "empty_scan" if len(points) == 0 else "too_few_points")
        if n_keep < len(points):  # np.compress: a boolean row index costs several times more
            points, times, ranges = np.compress(keep, points, axis=0), np.compress(keep, times), np.compress(keep, ranges)

        max_jump_m = None  # the config's, unless an input gap makes the guess looser
        if self._T_prev is None:
            T_prev_curr = np.eye(4)
            T_pred = self._initial_pose(stamp)
        else:
            T_prev_curr = self.motion.scan_motion(self._t_prev, stamp)
            T_pred = self._T_prev @ T_prev_curr
            if self.motion.last_sources[0] == "odom_pose":  # across an input gap: the odometry's pose change
                self.counters["input_gaps_bridged_by_odometry"] += 1
                # wheel slip grows with the distance driven blind: ICP may correct the guess by that much more
                max_jump_m = slam.max_jump_translation + ODOMETRY_SLIP_FRACTION * float(np.linalg.norm(T_prev_curr[:3, 3]))
        clock = time.perf_counter()
        if slam.deskew:
            cloud_base = deskew_scan(points, times, stamp, self.motion, self.extrinsics.T_base_lidar)
        else:
            cloud_base = transform_points(self.extrinsics.T_base_lidar, points.astype(np.float64)).astype(np.float32)
        clock = self._lap("deskew", clock)
        source = preprocess(cloud_base, slam.registration_voxel, slam.num_threads)
        clock = self._lap("preprocess", clock)

        status, reason, information = "ok", "", None
        if self.local_map.inserted == 0:
            T = T_pred
        else:
            reg = register_scan(self.local_map, source, T_pred, slam, slam.num_threads, max_jump_m)
            T, information = reg.T_world_base, reg.information
            if not reg.converged:
                self.counters["registration_max_iterations"] += 1
            if not reg.ok:
                status, reason = "odometry_fallback", reg.reason
                self.counters["fallbacks"] += 1
                self.counters[f"fallback_{reg.reason}"] += 1
        self._consecutive_fallbacks = self._consecutive_fallbacks + 1 if status != "ok" else 0
        if self._consecutive_fallbacks >= slam.max_consecutive_fallbacks:
            # lost: start a fresh local map from this scan at the odometry pose (the output map still never gets it)
            self.local_map = self._new_local_map()
            self.local_map.insert(transform_points(T, np.asarray(source.points())[:, :3]), T[:3, 3])
            self.counters["local_map_resets"] += 1
            self._consecutive_fallbacks = 0
        clock = self._lap("register", clock)
        detection_cloud = map_cloud = None
        if status == "ok":
            self.counters["registered"] += 1
            source_points = np.asarray(source.points())[:, :3]
            self.local_map.insert(transform_points(T, source_points), T[:3, 3])
            clock = self._lap("local_map", clock)
            if self.counters["registered"] % slam.map_update_every == 0:
                near = np.compress(ranges <= slam.map_max_range, cloud_base, axis=0)
                self._map_here_if_backend_died()
                if self._coverage_in_backend:  # the back end's process maps it and sends its new voxels back
                    map_cloud = near
                else:
                    detection_cloud = self._map_scan(stamp, T, near)
                clock = self._lap("map", clock)
        if self._T_prev is not None:
            self.motion.set_constant_velocity(invert_se3(self._T_prev) @ T, stamp - self._t_prev)
            if status == "ok":  # the registrations' motion corrects the wheels' slip (odom_slip_window)
                self.motion.observe_registration(self._t_prev, stamp, invert_se3(self._T_prev) @ T)
        if status != "ok":
            self.motion.reset_registrations()
        self._T_prev, self._t_prev = T, stamp
        frame = Frame(
            stamp=stamp,
            T_world_base=T,
            information=information,
            cloud_base=np.asarray(source.points())[:, :3].astype(np.float32),  # the downsampled registration cloud
            T_prev_curr=T_prev_curr,
            status=status,
            reason=reason,
            detection_cloud_base=detection_cloud,
            map_cloud_base=map_cloud,
        )
        result = self.backend.add_frame(frame)
        return ScanResult(stamp, np.asarray(result.T_world_base), status, reason, list(result.trees_changed))

    def _map_scan(self, stamp: float, T: np.ndarray, near: np.ndarray) -> np.ndarray | None:
        """The map stage of a registered scan: base-frame points (N,3) within ``map_max_range``, placed with the front
        end's pose ``T``. icp mode: into the output map. Graph mode: one pass over the coverage map gives the scan's
        2 cm voxels and which of them are new to their block's pass; the new ones go into ``_clouds`` for the rebuild.
        Returns graph mode's detection cloud (the scan's voxels, base frame), else None."""
        if not self._keep_clouds:
            self.map.insert(transform_points(T, near.astype(np.float64)))
            return None
        detection_cloud, cloud, slots = cover_scan(self.map, stamp, T, near)
        if cloud is not None:
            self._add_cloud(stamp, cloud, slots)
        return detection_cloud

    @property
    def _clouds(self) -> list[tuple[float, np.ndarray]]:
        """Graph mode: per-scan map clouds (base frame) to rebuild the map from the optimised poses (waits for the
        frames a back end in its own process still maps). Each keeps only the points whose voxel the coverage map
        (placed with the poses known then) did not hold in the current pass of its 16 cm block (a pass ends when no
        scan saw the block for ``map_revisit_s``; two per block at most), so each pass over a stem keeps its own
        sampling, a stop adds next to nothing and their total follows the mapped area (twice at most), not the drive
        time."""
        self._settle()
        return self._cloud_store

    @_clouds.setter
    def _clouds(self, clouds: list[tuple[float, np.ndarray]]) -> None:
        self._settle()
        self._cloud_store = clouds

    @property
    def _cloud_slots(self) -> list[np.ndarray] | None:
        """Graph mode, per cloud of ``_clouds``: each point's slot in the coverage map's hit counts (``VoxelSet.hits``);
        None once unknown (after a restore from a checkpoint that kept no hits)."""
        self._settle()
        return self._slot_store

    @_cloud_slots.setter
    def _cloud_slots(self, slots: list[np.ndarray] | None) -> None:
        self._settle()
        self._slot_store = slots

    def _settle(self) -> None:
        """Wait until a back end in its own process has sent back every frame's map cloud."""
        if self._coverage_in_backend:
            self.backend.settle()
            self._map_here_if_backend_died()

    def _map_here_if_backend_died(self) -> None:
        """If the back end's process died with the coverage map: map the next scans here, in a fresh one. The clouds
        kept so far stay; their hit counts are lost with it (the map's DBH goes unweighted)."""
        if not self._coverage_in_backend or self.backend.died is None:
            return
        log.warning("mapping the next scans in this process: the clouds kept so far stay, their hit counts are lost")
        self._coverage_in_backend = False
        self.map = self._empty_map()
        self._slot_store = None

    def _add_cloud(self, stamp: float, cloud: np.ndarray, slots: np.ndarray) -> None:
        """Keep a scan's new voxels (base frame) and their hit slots for the rebuild from the optimised poses."""
        self._cloud_store.append((stamp, cloud))
        if self._slot_store is not None:
            self._slot_store.append(slots)

    def _new_local_map(self) -> LocalMap:
        """An empty registration target (the first scan's, and after ``max_consecutive_fallbacks``)."""
        slam = self.config.slam
        return LocalMap(slam.local_map_voxel, slam.local_map_radius, slam.local_map_rebuild_scans, num_threads=slam.num_threads)

    def _empty_map(self) -> VoxelMap | VoxelSet:
        """The map at ``map_voxel``: the output map in icp mode; in graph mode the coverage map (a ``VoxelSet``,
        no points) that decides which points of a scan are new (placed with the front end's poses): a 16 cm block
        unseen for ``map_revisit_s`` is mapped afresh on its next pass, two passes per block at most."""
        slam = self.config.slam
        return VoxelSet(slam.map_voxel, revisit_s=slam.map_revisit_s) if self._keep_clouds else VoxelMap(slam.map_voxel)

    def _lap(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        self.timings[stage] += now - since
        return now

    def close(self) -> None:
        """Stop the graph back end's process (``slam.graph.own_process``); the pipeline is done with after this."""
        close = getattr(self.backend, "close", None)
        if close is not None:
            close()

    # --- checkpoints -----------------------------------------------------------------------------
    def state(self) -> PipelineState:
        """A resumable snapshot for the service's crash-safe checkpoints.

        icp mode saves the back end's poses; graph mode ``GraphBackend.state()``, its recorded inputs,
        which ``restore`` replays (``slam.graph.checkpoint``). A back end without ``state()`` makes
        ``restore`` refuse (the service then starts a fresh map).
        """
        backend_state = self.backend.state() if hasattr(self.backend, "state") else None
        if backend_state is None and isinstance(self.backend, OdometryBackend):
            backend_state = self.backend.trajectory()
        return PipelineState(
            version=STATE_VERSION, mode=self.config.slam.mode, counters=dict(self.counters),
            T_prev=None if self._T_prev is None else self._T_prev.copy(), t_prev=self._t_prev,
            recent_odom=list(self._recent_odom), motion=self.motion.state(),
            local_map=self.local_map.state(),
            map_points=self.map.state() if self._keep_clouds else self.map.points().copy(),
            clouds=list(self._clouds), backend=backend_state, trees=list(self._trees),
            consecutive_fallbacks=self._consecutive_fallbacks, **self._hits_state(),
        )

    def _hits_state(self) -> dict:
        """Graph mode's ``cloud_slots`` and ``cloud_hits`` for ``state()`` (5 bytes per cloud point), when known."""
        if not self._keep_clouds or self._cloud_slots is None or len(self._cloud_slots) != len(self._clouds):
            return {}
        slots = list(self._cloud_slots)
        return {"cloud_slots": slots, "cloud_hits": self._joined_cloud_hits(slots)}

    def _joined_cloud_hits(self, slots: list[np.ndarray]) -> np.ndarray:
        """The hit counts of every kept cloud's points, joined in cloud order (``slots``: ``_cloud_slots``); a
        coverage map in the back end's process answers from the slots it kept itself."""
        if self._coverage_in_backend:
            return self.map.cloud_hits()
        return self.map.hits(np.concatenate(slots)) if slots else np.zeros(0, np.uint8)

    @staticmethod
    def _checked_hits(state: PipelineState) -> tuple[list[np.ndarray], np.ndarray, np.ndarray] | None:
        """A state's per-cloud slots, the same joined, and their hit counts, or None when it has none (older checkpoints:
        the map's DBH then goes unweighted); raises ``StateError`` when they do not fit its clouds and coverage map."""
        slots, hits = getattr(state, "cloud_slots", None), getattr(state, "cloud_hits", None)
        if slots is None or hits is None or not isinstance(state.map_points, dict):
            return None
        slots = [np.asarray(s) for s in slots]
        joined = np.concatenate(slots) if slots else np.zeros(0, np.int64)
        n_slots = len(state.map_points["keys_by_id"]) * VoxelSet.SLOTS_PER_ROW
        if len(slots) != len(state.clouds) or any(len(s) != len(c) for s, (_, c) in zip(slots, state.clouds)) \
                or len(joined) != len(hits) or (len(joined) and int(joined.max()) >= n_slots):
            raise StateError("the checkpoint's map hit counts do not match its clouds and coverage map")
        return slots, joined, np.asarray(hits, np.uint8)

    def restore(self, state: PipelineState) -> None:
        """Resume from ``state()`` of a pipeline with the same mode; raises ``StateError`` otherwise."""
        if not isinstance(state, PipelineState) or state.version != STATE_VERSION:
            raise StateError("the checkpoint is not a pipeline state of this version")
        if state.mode != self.config.slam.mode:
            raise StateError(f"the checkpoint was made in {state.mode} mode, this pipeline runs {self.config.slam.mode} mode")
        hits = self._checked_hits(state)
        if isinstance(self.backend, OdometryBackend):
            stamps, poses = state.backend
            self.backend = OdometryBackend()
            for stamp, pose in zip(stamps, poses):
                self.backend._stamps.append(float(stamp))
                self.backend._poses.append(np.asarray(pose))
        elif hasattr(self.backend, "restore") and state.backend is not None:
            self.backend.restore(state.backend)
        else:
            raise StateError("the graph back end cannot be restored from a checkpoint")
        self.counters = Counter(state.counters)
        self._T_prev, self._t_prev = state.T_prev, state.t_prev
        self._recent_odom = list(state.recent_odom)
        self.motion.restore(state.motion)
        self.local_map.restore(state.local_map)
        if isinstance(state.map_points, dict) and self._coverage_in_backend:  # graph mode: the coverage map's own state
            self.map.load_state(state.map_points, None if hits is None else hits[0])
        elif isinstance(state.map_points, dict):
            self.map = VoxelSet.from_state(state.map_points, revisit_s=self.config.slam.map_revisit_s)
        else:
            self.map = self._empty_map()
            self.map.insert(state.map_points)
        self._clouds = list(state.clouds)
        self._cloud_slots = None  # without saved hits (an older checkpoint) the map's DBH goes unweighted
        if hits is not None:
            self._cloud_slots = hits[0]
            self.map.set_hits(hits[1], hits[2])
        self._trees = list(state.trees)
        self._consecutive_fallbacks = int(state.consecutive_fallbacks)

    # --- queries ------------------------------------------------------------------------------------
    def trees(self) -> list[TreeRecord]:
        """Current tree list: the back end's landmarks (graph mode) or the last ``finish`` result."""
        live = self.backend.trees()
        return live if live else list(self._trees)

    def stats(self, wait: bool = True) -> dict[str, int | float]:
        """Counters: scans, registered, fallbacks (and by reason), skipped (and by reason), map size, back-end counters.

        ``wait=False``: a back end in its own process (``slam.graph.own_process``) gives its counters as of the last
        frame it placed, without waiting for the frames still in flight (what the service reports after each scan)."""
        out: dict[str, int | float] = {k: int(v) for k, v in self.counters.items()}
        for key in ("scans", "registered", "fallbacks", "skipped", "imu", "odom"):
            out.setdefault(key, 0)
        out["local_map_points"] = len(self.local_map)
        out.update({f"time_{k}_s": round(float(v), 4) for k, v in self.timings.items()})
        backend_stats = self.backend.stats if wait else getattr(self.backend, "stats_so_far", self.backend.stats)
        out.update(backend_stats())
        return out

    def map_hits(self, poses_by_stamp: dict[float, np.ndarray] | None = None) -> np.ndarray | None:
        """Per point of ``map_points(poses_by_stamp)`` (M,) unsigned ints: how many points of the scans fell in its 2 cm voxel
        (in its block's pass, graph mode; placed with the front end's poses), or None when unknown (after a restore from a
        checkpoint that kept no hits)."""
        if not self._keep_clouds:
            return self.map.hits()
        per_cloud = self._cloud_hits()
        if per_cloud is None:
            return None
        if poses_by_stamp is None:
            poses_by_stamp = {float(s): True for s in self.backend.trajectory()[0]}
        hits = [h for (stamp, _), h in zip(self._clouds, per_cloud) if poses_by_stamp.get(stamp) is not None]
        return np.concatenate(hits) if hits else np.zeros(0, np.uint16)

    def _cloud_hits(self) -> list[np.ndarray] | None:
        """Graph mode: each kept cloud's points' hit counts, or None when unknown (restored without them)."""
        slots = self._cloud_slots
        if slots is None or len(slots) != len(self._clouds):
            return None
        if not slots:
            return []
        return np.split(self._joined_cloud_hits(slots), np.cumsum([len(s) for s in slots[:-1]]))

    def map_points(self, poses_by_stamp: dict[float, np.ndarray] | None = None, on_progress: ProgressCallback | None = None) -> np.ndarray:
        """The output map (M,3) float32: incremental in icp mode, rebuilt from the back end's poses in graph mode
        (``poses_by_stamp``, else its current trajectory).

        The graph-mode clouds already hold about one point per ``map_voxel`` per pass (each kept only the voxels new
        to its block's pass), so the rebuild moves them with their own poses and joins them without a second
        thinning: every pass keeps its own sampling of a stem, and re-voxelising a one-point-per-voxel set after a
        sub-voxel pose correction would merge about a fifth of its points."""
        if not self._keep_clouds:
            return self.map.points()
        if poses_by_stamp is None:  # the back end's current poses
            stamps, poses = self.backend.trajectory()
            poses_by_stamp = {float(s): p for s, p in zip(stamps, poses)}
        moved = []
        clouds = self._clouds  # waits once for a back end in its own process
        for i, (stamp, cloud) in enumerate(clouds):
            T = poses_by_stamp.get(stamp)
            if T is not None:
                moved.append(transform_points(T, cloud.astype(np.float64)).astype(np.float32))
            if on_progress:
                on_progress(i + 1, len(clouds))
        return np.concatenate(moved) if moved else np.zeros((0, 3), np.float32)

    def _align_on_stems(self, by_stamp: dict, estimates: list) -> tuple[dict | None, dict]:
        """The back end's poses refined on the map's stems (``slam.stem_alignment``, graph mode), or None and why
        not, with the figures for the stats (``stem_alignment_*``)."""
        from slam.stem_alignment import align_on_stems, stems_from_estimates

        hits = self._cloud_hits()
        if hits is None:
            return None, {"stem_alignment_skipped": "no hit counts (resumed from an older checkpoint)"}
        started = time.perf_counter()
        stems = stems_from_estimates(estimates, self.config.dbh.breast_height_m)
        result = align_on_stems(self._clouds, by_stamp, stems, hits, self.extrinsics.T_base_lidar[:3, 3])
        figures = {f"stem_alignment_{k}": v for k, v in result.stats.items()}
        figures["stem_alignment_s"] = round(time.perf_counter() - started, 3)
        if not result.stats["applied"]:
            figures["stem_alignment_skipped"] = f"fewer than 3 stems with enough points (of {len(stems)} ok trees)"
            return None, figures
        return result.poses_by_stamp, figures

    def finish(self, on_progress: ProgressCallback | None = None, complete: bool = True, estimate_trees: bool = True) -> MapResult:
        """Final trajectory, map (rebuilt from the final poses) and the DBH library's trees on it."""
        from slam.trees import trees_on_map

        if hasattr(self.backend, "smooth"):  # graph mode: one batch over the whole graph if states left its window
            self.backend.smooth()
        stamps, poses = self.backend.trajectory()
        by_stamp = {float(s): p for s, p in zip(stamps, poses)}
        map_points = self.map_points(by_stamp, on_progress)
        map_hits = self.map_hits(by_stamp)
        trees: list[TreeRecord] = []
        estimates: list = []
        alignment: dict = {}
        map_poses = None
        if estimate_trees and len(map_points):
            trees, estimates = trees_on_map(map_points, self.config, landmarks=self.backend.trees(), weights=map_hits)
            if self._keep_clouds and self.config.slam.graph.stem_alignment:
                refined, alignment = self._align_on_stems(by_stamp, estimates)
                if refined is not None:
                    map_poses = np.stack([refined[float(s)] for s in stamps])
                    map_points = self.map_points(refined, on_progress)  # the same clouds: map_hits stays
                    trees, estimates = trees_on_map(map_points, self.config, landmarks=self.backend.trees(), weights=map_hits)
        self._trees = trees
        stats = self.stats()
        stats["map_points"] = int(len(map_points))
        stats["trees"] = len(trees)
        stats.update(alignment)
        return MapResult(stamps, poses, np.asarray(map_points, np.float32), trees, stats, complete, estimates, map_poses,
                         map_hits)
