"""The DBH library's trunk detector as the back end's ``TrunkDetector``.

``dbh.segment.detect_trunks`` fits cylinders in a keyframe's local cloud (base
frame, z up to within the terrain slope) and returns each axis at breast
height with its covariance; this wraps its results into ``TrunkDetection``s.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from slam.graph.landmarks import TrunkDetection, TrunkDetector
from treeslam.errors import TreeslamError

log = logging.getLogger(__name__)


def make_dbh_detector(config: Any) -> TrunkDetector:
    """A detector calling ``dbh.segment.detect_trunks`` with ``config.dbh`` (a ``TreeslamConfig``)."""
    from dbh.segment import detect_trunks

    dbh_config = getattr(config, "dbh", None)
    min_points = 50

    def detect(cloud_base: np.ndarray, stamp: float) -> list[TrunkDetection]:
        if len(cloud_base) < min_points:
            return []
        try:
            found = detect_trunks(np.asarray(cloud_base, float), config=dbh_config)
        except TreeslamError as exc:  # a degenerate cloud: no trunks this keyframe
            log.debug("trunk detection failed at %.3f: %s", stamp, exc)
            return []
        return [TrunkDetection(point_base=np.asarray(d.center, float), radius=float(d.radius_m),
                               covariance_xy=np.asarray(d.position_covariance, float)[:2, :2],
                               height_above_ground=float(d.center[2] - d.z_ground))
                for d in found]

    return detect
