"""Back ends behind the pipeline: the ``Backend`` protocol, the icp-mode ``OdometryBackend``, the factory.

``mode: icp`` is the paper's Algorithm 1: the front end's ICP poses are final,
so the back end only records them. ``mode: graph`` uses ``slam.graph.GraphBackend``.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from slam.frame import Frame, FrameResult
from slam.types import ImuSample, OdomSample, TreeRecord
from treeslam.errors import ConfigError

log = logging.getLogger(__name__)


class Backend(Protocol):
    """What the pipeline needs from a back end."""

    def add_imu(self, sample: ImuSample) -> None: ...

    def add_odom(self, sample: OdomSample) -> None: ...

    def add_frame(self, frame: Frame) -> FrameResult: ...

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (N,) and poses (N,4,4) of every frame, optimised where the back end optimises."""
        ...

    def trees(self) -> list[TreeRecord]: ...

    def stats(self) -> dict: ...


class OdometryBackend:
    """icp mode: keep the front end's poses as they are (every frame is a keyframe, no landmarks)."""

    def __init__(self) -> None:
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []

    def add_imu(self, sample: ImuSample) -> None:
        return None

    def add_odom(self, sample: OdomSample) -> None:
        return None

    def add_frame(self, frame: Frame) -> FrameResult:
        self._stamps.append(float(frame.stamp))
        self._poses.append(np.asarray(frame.T_world_base, float))
        return FrameResult(T_world_base=self._poses[-1], is_keyframe=True)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        if not self._poses:
            return np.zeros(0), np.zeros((0, 4, 4))
        return np.asarray(self._stamps), np.stack(self._poses)

    def trees(self) -> list[TreeRecord]:
        return []

    def stats(self) -> dict:
        return {"keyframes": len(self._poses)}


def make_backend(config, extrinsics=None) -> Backend:
    """The back end ``config.slam.mode`` asks for; graph mode needs ``slam.graph.GraphBackend``."""
    if config.slam.mode == "icp":
        return OdometryBackend()
    try:
        from slam.graph import GraphBackend  # type: ignore[attr-defined]
    except ImportError:
        raise ConfigError("slam.mode 'graph' needs the GTSAM back end (slam.graph.GraphBackend), which is not available yet; use --mode icp") from None
    if config.slam.graph.own_process:
        from slam.graph.remote import RemoteBackend

        try:
            return RemoteBackend(config, extrinsics)
        except OSError as exc:  # no process to be had (fd or process limits): the same back end, in this process
            log.warning("cannot start the graph back end's process (%s): it runs in this one", exc)
    return GraphBackend(config, extrinsics)
