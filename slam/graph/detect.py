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

DTM_STRIDE = 4
"""Every this many submap points build the keyframe's DTM (a 2 cm submap is far denser than a 1 m cell needs)."""


def band_candidates(points: np.ndarray, ground, band_min_m: float, band_max_m: float) -> np.ndarray:
    """The points (N,3) whose height above ``ground`` (a ``dbh.ground.GroundModel``) may fall in the band, metres.

    A superset of the band: the DTM's bilinear height at a point lies between the lowest and highest
    height of the 3x3 cells around the point's cell, so only points outside both bounds are dropped.
    """
    if ground.flat:
        return points
    from scipy.ndimage import maximum_filter, minimum_filter

    ny, nx = ground.heights.shape
    i = np.clip(np.floor((points[:, 0] - ground.origin[0]) / ground.cell_m).astype(np.int64), 0, nx - 1)
    j = np.clip(np.floor((points[:, 1] - ground.origin[1]) / ground.cell_m).astype(np.int64), 0, ny - 1)
    cell = j * nx + i
    low = minimum_filter(ground.heights, size=3, mode="nearest").ravel()[cell]
    high = maximum_filter(ground.heights, size=3, mode="nearest").ravel()[cell]
    z = points[:, 2]
    return points[(z >= low + band_min_m) & (z <= high + band_max_m)]


def make_dbh_detector(config: Any) -> TrunkDetector:
    """A detector calling ``dbh.segment.detect_trunks`` with ``config.dbh`` (a ``TreeslamConfig``)."""
    from dbh.config import DbhConfig
    from dbh.ground import build_dtm
    from dbh.segment import detect_trunks

    dbh_config = getattr(config, "dbh", None) or DbhConfig()
    seg = dbh_config.segment
    min_points = 50

    def detect(cloud_base: np.ndarray, stamp: float) -> list[TrunkDetection]:
        if len(cloud_base) < min_points:
            return []
        cloud = np.asarray(cloud_base, float)
        try:
            ground = build_dtm(cloud[::DTM_STRIDE] if len(cloud) >= DTM_STRIDE * min_points else cloud, dbh_config.ground)
            band = band_candidates(cloud, ground, seg.band_min_m, seg.band_max_m)
            found = detect_trunks(band, ground=ground, config=dbh_config) if len(band) >= seg.min_points else []
        except TreeslamError as exc:  # a degenerate cloud: no trunks this keyframe
            log.debug("trunk detection failed at %.3f: %s", stamp, exc)
            return []
        return [TrunkDetection(point_base=np.asarray(d.center, float), radius=float(d.radius_m),
                               covariance_xy=np.asarray(d.position_covariance, float)[:2, :2],
                               height_above_ground=float(d.center[2] - d.z_ground), n_points=int(d.n_points),
                               arc_deg=float(d.arc_deg), rms_m=float(d.rms_m))
                for d in found]

    return detect
