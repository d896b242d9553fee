"""Config section ``slam``: front end (deskew, ICP, local map) and GTSAM back end."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from slam.graph.config import GraphConfig
from treeslam.config_base import StrictModel


class SlamConfig(StrictModel):
    """Mapping parameters: the front end's registration, local map and fallbacks."""

    mode: Literal["icp", "graph"] = "graph"
    """``icp``: the paper's scan-to-map ICP mapper (Algorithm 1); ``graph``: the GTSAM factor graph back end."""
    deskew: bool = True
    """Move every point of a sweep to the scan's stamp using the motion prior (False reproduces the paper)."""
    odom_slip_window: int = Field(20, ge=0, le=1000)
    """Registered scans over which the wheel odometry's velocity is corrected by the registrations' motion (its
    slip and crab; ``slam.motion``) for the deskew and the ICP guess; 0: the raw odometry."""
    min_range: float = Field(1.0, gt=0, le=10)
    """Points closer to the lidar than this are dropped (the vehicle and mast), metres."""
    max_range: float = Field(60.0, gt=1, le=300)
    """Points farther than this are dropped, metres."""
    registration_voxel: float = Field(0.4, gt=0.01, le=5)
    """Voxel size the scan is thinned to before registration, metres (0.3-0.5 keeps 20 Hz on 2 cores)."""
    map_voxel: float = Field(0.02, gt=0.001, le=1)
    """Voxel of the output map: one point per 2 cm voxel is the paper's one point per 8 cm^3, metres."""
    local_map_voxel: float = Field(0.3, gt=0.02, le=5)
    """Voxel of the local map that scans are registered against (one point per voxel), metres."""
    local_map_radius: float = Field(40.0, gt=5, le=500)
    """Local-map points farther than this from the vehicle (horizontally) are dropped, metres."""
    local_map_rebuild_scans: int = Field(10, ge=1, le=100)
    """The registration target (points, covariances, KdTree) is rebuilt every this many registered scans."""
    max_correspondence_distance: float = Field(1.0, gt=0, le=10)
    """ICP correspondences farther apart than this are rejected, metres."""
    max_iterations: int = Field(30, ge=1, le=200)
    """Maximum ICP (GICP) iterations per scan."""
    min_inlier_fraction: float = Field(0.3, ge=0, le=1)
    """Registration with fewer inliers (fraction of the downsampled scan) falls back to odometry."""
    min_points: int = Field(200, ge=10)
    """Scans with fewer valid points than this (after range filtering) are skipped."""
    max_jump_translation: float = Field(0.5, gt=0)
    """Largest allowed disagreement between ICP and the odometry prediction per scan, metres."""
    max_jump_rotation_deg: float = Field(5.0, gt=0, le=180)
    """Largest allowed rotational disagreement between ICP and the odometry prediction, degrees."""
    max_condition_number: float = Field(1e5, gt=1)
    """Registration whose Hessian is worse conditioned than this (degenerate geometry) falls back to odometry."""
    max_consecutive_fallbacks: int = Field(10, ge=1)
    """After this many fallbacks in a row the local map restarts from the current scan at the odometry pose, scans."""
    num_threads: int = Field(1, ge=1, le=64)
    """Threads small_gicp may use for covariances and registration (the results do not depend on it; 2 gained up to 60 %
    over 1 on short runs on a 2-core host, nothing over 5 minutes, and took a fifth more CPU: docs/slam-frontend.md, "Two threads")."""
    map_update_every: int = Field(1, ge=1)
    """Insert every n-th registered scan into the output map (the local map gets every scan)."""
    map_max_range: float = Field(30.0, gt=1, le=300)
    """Only points within this range of the lidar go into the output map (DBH needs near stems), metres."""
    map_revisit_s: float = Field(30.0, gt=0, le=3600)
    """Graph mode: a 16 cm block of the coverage map that no scan saw for this long starts a new pass when seen again,
    and that pass keeps its own 2 cm sampling of it for the rebuild from the optimised poses (two passes per block at
    most; a stem stays in view for tens of seconds at 1 m/s, a loop comes back minutes later), seconds."""
    graph: GraphConfig = GraphConfig()
    """The GTSAM back end (``mode: graph``), see ``slam/graph/config.py``."""
