"""What the front end hands the back end for every registered (or fallen-back) scan."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slam.types import TreeRecord


@dataclass(frozen=True)
class Frame:
    """One scan after the front end.

    ``T_world_base`` (4,4) the front end's pose at ``stamp``; ``information`` (6,6) the ICP Hessian in
    the Pose3 tangent space ordered [rot, trans] (None when registration fell back to odometry);
    ``cloud_base`` (N,3) float32 the deskewed, downsampled cloud in the base frame at ``stamp``;
    ``T_prev_curr`` (4,4) the motion prior's predicted motion since the previous frame (identity for
    the first); ``status`` "ok" or "odometry_fallback"; ``reason`` why it fell back.
    """

    stamp: float
    T_world_base: np.ndarray
    information: np.ndarray | None
    cloud_base: np.ndarray
    T_prev_curr: np.ndarray
    status: str = "ok"
    reason: str = ""
    detection_cloud_base: np.ndarray | None = None
    """(M,3) float32 the deskewed cloud within ``slam.map_max_range``, one point per ``slam.map_voxel`` voxel of the
    map frame (the first of the scan's points in it), in the base frame, for trunk detection; None for frames that
    do not add to the map (fallbacks, skipped map updates, icp mode)."""
    map_cloud_base: np.ndarray | None = None
    """(N,3) float32 the deskewed cloud within ``slam.map_max_range`` (base frame), instead of
    ``detection_cloud_base``, for a back end that keeps the coverage map itself (``slam.graph.own_process``): it
    thins the cloud into the detection cloud and sends back the new voxels (``slam.localmap.cover_scan``)."""


@dataclass(frozen=True)
class FrameResult:
    """The back end's answer: the corrected pose, whether the frame became a keyframe, trees it changed."""

    T_world_base: np.ndarray
    is_keyframe: bool
    trees_changed: list[TreeRecord] = field(default_factory=list)


@dataclass(frozen=True)
class Extrinsics:
    """Sensor poses in the base frame: ``T_base_lidar`` and ``T_base_imu`` (4,4)."""

    T_base_lidar: np.ndarray
    T_base_imu: np.ndarray

    @classmethod
    def from_sensors(cls, sensors) -> "Extrinsics":
        """From ``SensorConfig`` (its ``lidar`` and ``imu`` extrinsics)."""
        return cls(sensors.lidar.matrix(), sensors.imu.matrix())
