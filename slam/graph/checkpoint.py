"""Checkpoints of ``GraphBackend``: its inputs, recorded compactly and replayed into a fresh ISAM2.

ISAM2's Bayes tree cannot be pickled, and rebuilding it from the final factor
graph in one batch would not give the incremental run's linearisation points.
So the back end records what it was given (IMU and odometry samples as float64
rows, each frame's stamp, front-end pose, ICP information and status, and the
trunk detections it made at every keyframe, not the clouds) and ``restore``
feeds the same calls, in the same order relative to the frames, into a fresh
back end, with detection answered from the record. The graph, the landmark ids,
the loop closures and the random draws of the constellation matcher come back
identical; ``restore`` checks the replayed keyframe poses against the saved ones (the live
estimate's: not a final batch's). The replay also gives the final batch's factor log
(``slam.graph.batch``) back, so it needs no room in the state.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from slam.frame import Frame
from slam.types import ImuSample, OdomSample

if TYPE_CHECKING:  # pragma: no cover
    from slam.graph.backend import GraphBackend
    from slam.graph.landmarks import TrunkDetection

GRAPH_STATE_VERSION = 1
REPLAY_TOLERANCE_M = 1e-6
"""Largest keyframe position difference (m) between the replayed and the saved graph."""

_NO_INFORMATION = np.full(36, np.nan)
_EMPTY_CLOUD = np.zeros((0, 3), np.float32)


class _Rows:
    """A growing float64 table (amortised O(1) appends, one contiguous array)."""

    def __init__(self, width: int, capacity: int = 256):
        self._data = np.empty((capacity, width))
        self.n = 0

    def next_row(self) -> np.ndarray:
        """The next row (a view) to fill in place; it counts once ``commit()`` is called."""
        if self.n == len(self._data):
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        return self._data[self.n]

    def commit(self) -> None:
        self.n += 1

    def extend(self, rows: np.ndarray) -> None:
        need = self.n + len(rows)
        if need > len(self._data):
            grown = np.empty((max(need, 2 * len(self._data)), self._data.shape[1]))
            grown[: self.n] = self._data[: self.n]
            self._data = grown
        self._data[self.n : need] = rows
        self.n = need

    def array(self) -> np.ndarray:
        """A copy of the filled rows (n, width)."""
        return self._data[: self.n].copy()


@dataclass
class GraphState:
    """What ``GraphBackend.restore`` replays (picklable plain data).

    ``imu`` (n,7): stamp, gyro (3) rad/s, specific force (3) m/s^2; ``odom`` (m,14): stamp, position (3),
    quaternion xyzw (4), linear (3) and angular (3) velocity; ``frames`` (f,56): stamp, front-end pose (16),
    ICP information (36), IMU and odometry rows received before the frame, 1 if it has information;
    ``frame_status`` / ``frame_reason`` per frame; ``detections`` per keyframe: the trunks detected and the
    skipped-factor counts detection added; ``recent`` the last frames' (pose, detection cloud), which the
    next keyframe's detection needs; ``keyframe_poses`` (K,4,4) to check the replay against.
    """

    version: int
    seed: int
    imu: np.ndarray
    odom: np.ndarray
    frames: np.ndarray
    frame_status: list[str]
    frame_reason: list[str]
    detections: list[tuple[list, dict]]
    recent: list[tuple[np.ndarray, np.ndarray]]
    keyframe_poses: np.ndarray
    update_seconds: list[float]


class InputLog:
    """Everything a ``GraphBackend`` was fed, in a form that replays it (see the module docstring)."""

    def __init__(self) -> None:
        self.imu = _Rows(7)
        self.odom = _Rows(14)
        self.frames = _Rows(56)
        self.frame_status: list[str] = []
        self.frame_reason: list[str] = []
        self.detections: list[tuple[list, dict]] = []
        self._replay: deque | None = None

    def __len__(self) -> int:
        return self.imu.n + self.odom.n + self.frames.n

    def record_imu(self, sample: ImuSample) -> None:
        if self._replay is not None:
            return  # replaying: restore_graph copies the recorded rows in one go
        row = self.imu.next_row()
        row[0], row[1:4], row[4:7] = sample.stamp, np.reshape(sample.angular_velocity, 3), np.reshape(sample.linear_acceleration, 3)
        self.imu.commit()  # not reached for a malformed sample (the back end raises on it too)

    def record_odom(self, sample: OdomSample) -> None:
        if self._replay is not None:
            return
        row = self.odom.next_row()
        row[0], row[1:4], row[4:8] = sample.stamp, np.reshape(sample.position, 3), np.reshape(sample.orientation_xyzw, 4)
        row[8:11], row[11:14] = np.reshape(sample.linear_velocity, 3), np.reshape(sample.angular_velocity, 3)
        self.odom.commit()

    def record_frame(self, frame: Frame) -> None:
        if self._replay is not None:
            return
        row = self.frames.next_row()
        row[0], row[1:17] = frame.stamp, np.asarray(frame.T_world_base, float).reshape(16)
        row[17:53] = _NO_INFORMATION if frame.information is None else np.asarray(frame.information, float).reshape(36)
        row[53], row[54], row[55] = self.imu.n, self.odom.n, frame.information is not None
        self.frames.commit()
        self.frame_status.append(str(frame.status))
        self.frame_reason.append(str(frame.reason))

    def detect(self, detect: Callable[[np.ndarray, float], list["TrunkDetection"]], T_front: np.ndarray, stamp: float,
               skipped: Counter) -> list["TrunkDetection"]:
        """``detect(T_front, stamp)``, recorded; while replaying, the recorded answer (and its skip counts) instead."""
        if self._replay is not None:
            if not self._replay:
                from slam.pipeline import StateError

                raise StateError("the graph checkpoint holds fewer keyframe detections than the replay needs")
            detections, skipped_delta = self._replay.popleft()
            skipped.update(skipped_delta)
        else:
            before = Counter(skipped)
            detections = detect(T_front, stamp)
            skipped_delta = {k: v - before[k] for k, v in skipped.items() if v != before[k]}
        self.detections.append((list(detections), skipped_delta))
        return detections


def _compact(cloud: np.ndarray) -> np.ndarray:
    """``cloud`` as float32 when that is lossless (the front end's clouds are float32), else as it is."""
    single = cloud.astype(np.float32)
    return single if np.array_equal(single, cloud) else cloud.copy()


def graph_state(backend: "GraphBackend") -> GraphState:
    """A checkpoint of ``backend`` (copies: the back end may go on while it is pickled)."""
    log = backend.inputs
    return GraphState(
        version=GRAPH_STATE_VERSION, seed=backend._seed, imu=log.imu.array(), odom=log.odom.array(),
        frames=log.frames.array(), frame_status=list(log.frame_status), frame_reason=list(log.frame_reason),
        detections=list(log.detections), recent=[(T.copy(), _compact(cloud)) for T, cloud in backend._recent],
        keyframe_poses=backend.keyframes(live=True)[1], update_seconds=list(backend.update_seconds),
    )


def _imu_sample(row: np.ndarray) -> ImuSample:
    return ImuSample(stamp=float(row[0]), angular_velocity=row[1:4].copy(), linear_acceleration=row[4:7].copy())


def _odom_sample(row: np.ndarray) -> OdomSample:
    return OdomSample(stamp=float(row[0]), position=row[1:4].copy(), orientation_xyzw=row[4:8].copy(),
                      linear_velocity=row[8:11].copy(), angular_velocity=row[11:14].copy())


def restore_graph(backend: "GraphBackend", state: GraphState) -> None:
    """Replay ``state`` into ``backend``, a fresh one made with ``state.seed``; raises ``StateError`` if the replay differs."""
    from slam.pipeline import StateError

    if not isinstance(state, GraphState) or state.version != GRAPH_STATE_VERSION:
        raise StateError("the checkpoint is not a graph back-end state of this version")
    log = backend.inputs
    log._replay = deque(state.detections)
    n_imu = n_odom = 0
    try:
        for row, status, reason in zip(state.frames, state.frame_status, state.frame_reason):
            upto_imu, upto_odom = int(row[53]), int(row[54])
            for sample in state.imu[n_imu:upto_imu]:
                backend.add_imu(_imu_sample(sample))
            for sample in state.odom[n_odom:upto_odom]:
                backend.add_odom(_odom_sample(sample))
            n_imu, n_odom = upto_imu, upto_odom
            information = row[17:53].reshape(6, 6).copy() if row[55] else None
            backend.add_frame(Frame(stamp=float(row[0]), T_world_base=row[1:17].reshape(4, 4).copy(), information=information,
                                    cloud_base=_EMPTY_CLOUD, T_prev_curr=np.eye(4), status=status, reason=reason))
        for sample in state.imu[n_imu:]:
            backend.add_imu(_imu_sample(sample))
        for sample in state.odom[n_odom:]:
            backend.add_odom(_odom_sample(sample))
        left = len(log._replay)
    finally:
        log._replay = None
    log.imu.extend(state.imu)
    log.odom.extend(state.odom)
    log.frames.extend(state.frames)
    log.frame_status, log.frame_reason = list(state.frame_status), list(state.frame_reason)
    if left:
        raise StateError(f"the graph replay used {len(state.detections) - left} of {len(state.detections)} recorded detections")
    saved, replayed = state.keyframe_poses, backend.keyframes(live=True)[1]
    if saved.shape != replayed.shape or (len(saved) and np.max(np.abs(saved[:, :3, 3] - replayed[:, :3, 3])) > REPLAY_TOLERANCE_M):
        raise StateError("the replayed graph differs from the checkpoint (another graph config or version?)")
    backend._recent.clear()
    backend._recent.extend((T.copy(), np.asarray(cloud, float)) for T, cloud in state.recent)
    backend.update_seconds = list(state.update_seconds)
