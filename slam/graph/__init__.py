"""The GTSAM/ISAM2 factor-graph back end: IMU preintegration, wheel odometry, ICP factors, trunk landmarks, tree loop closures."""

from slam.graph.backend import GraphBackend
from slam.graph.config import GraphConfig

__all__ = ["GraphBackend", "GraphConfig"]
