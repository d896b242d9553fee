"""Trunk landmarks: detections, joint data association, tentative/confirmed life cycle, merges.

A detection is a trunk axis point in the base frame with a radius and a 2x2
position covariance. ``LandmarkMap.associate`` gates detections against the
landmarks near the vehicle by Mahalanobis distance (and radius) and assigns
them jointly with ``scipy.optimize.linear_sum_assignment``; what is left
becomes a tentative landmark, confirmed after ``confirm_after`` sightings.
The map itself holds no gtsam objects: ``GraphBackend`` turns its decisions
into factors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from slam.graph.config import LandmarkConfig


@dataclass(frozen=True)
class TrunkDetection:
    """One trunk seen from one keyframe.

    ``point_base`` (3,) metres: a point of the trunk axis in the base frame
    (at breast height when the detector knows the ground); ``radius`` metres;
    ``covariance_xy`` (2,2) m^2 of the axis position in the base frame, or
    None; ``height_above_ground`` metres of ``point_base`` when known. The fit's quality when the detector
    gives it: ``n_points`` the cylinder's inliers, ``arc_deg`` their angular coverage around the axis (degrees),
    ``rms_m`` the fit's rms residual (metres).
    """

    point_base: np.ndarray
    radius: float
    covariance_xy: np.ndarray | None = None
    height_above_ground: float | None = None
    n_points: int | None = None
    arc_deg: float | None = None
    rms_m: float | None = None


TrunkDetector = Callable[[np.ndarray, float], list[TrunkDetection]]
"""``detect(cloud_base (N,3) metres, stamp s) -> detections``: the trunk detector the back end calls per keyframe."""


@dataclass
class Observation:
    """A detection attached to a landmark: which keyframe saw it, where, how sure."""

    keyframe: int
    point_base: np.ndarray
    covariance_world: np.ndarray
    radius: float
    stamp: float
    z_ground: float


@dataclass
class Landmark:
    """A trunk landmark: world-plane axis position (m), radius (m), sightings."""

    landmark_id: int
    xy: np.ndarray
    observations: list[Observation] = field(default_factory=list)
    confirmed: bool = False
    in_graph: bool = False
    merged_into: int | None = None

    @property
    def first_keyframe(self) -> int:
        return self.observations[0].keyframe

    @property
    def last_keyframe(self) -> int:
        return self.observations[-1].keyframe

    @property
    def radius(self) -> float:
        return float(np.median([o.radius for o in self.observations]))

    @property
    def radius_sigma(self) -> float:
        radii = np.array([o.radius for o in self.observations])
        return float(np.std(radii) / np.sqrt(len(radii))) if len(radii) > 1 else float("nan")

    @property
    def z_ground(self) -> float:
        z = np.array([o.z_ground for o in self.observations])
        z = z[np.isfinite(z)]
        return float(np.median(z)) if len(z) else float("nan")


class LandmarkMap:
    """Every landmark ever created, keyed by a stable integer id."""

    def __init__(self, config: LandmarkConfig):
        self.config = config
        self.landmarks: dict[int, Landmark] = {}
        self._next_id = 0
        self.pruned = 0
        self.merged = 0

    def __len__(self) -> int:
        return len(self.landmarks)

    def active(self) -> list[Landmark]:
        """Landmarks not merged into another one."""
        return [lm for lm in self.landmarks.values() if lm.merged_into is None]

    def confirmed(self) -> list[Landmark]:
        return [lm for lm in self.landmarks.values() if lm.confirmed and lm.merged_into is None]

    def resolve(self, landmark_id: int) -> int:
        """The surviving id of a landmark that may have been merged."""
        while self.landmarks[landmark_id].merged_into is not None:
            landmark_id = self.landmarks[landmark_id].merged_into
        return landmark_id

    def new_landmark(self, xy: np.ndarray) -> Landmark:
        lm = Landmark(self._next_id, np.asarray(xy, float).copy())
        self.landmarks[lm.landmark_id] = lm
        self._next_id += 1
        return lm

    def associate(self, xy_world: np.ndarray, cov_world: np.ndarray, radii: np.ndarray, near_xy: np.ndarray,
                  landmark_sigma_m: float) -> np.ndarray:
        """Landmark id for each detection (-1: none), by gated joint optimal assignment.

        ``xy_world`` (D,2) detection positions in the world plane with the current
        pose estimate, ``cov_world`` (D,2,2) their covariances (m^2), ``radii``
        (D,) metres; ``near_xy`` the vehicle's position: only landmarks within
        ``max_range_m`` plus a margin are candidates. ``landmark_sigma_m`` is the
        landmark position uncertainty added to the innovation covariance.
        """
        n = len(xy_world)
        out = np.full(n, -1, dtype=int)
        candidates = [lm for lm in self.active() if np.linalg.norm(lm.xy - near_xy) < self.config.max_range_m + 2.0]
        if n == 0 or not candidates:
            return out
        lm_xy = np.array([lm.xy for lm in candidates])
        lm_r = np.array([lm.radius for lm in candidates])
        innovation = xy_world[:, None, :] - lm_xy[None, :, :]  # (D, M, 2)
        S = cov_world[:, None, :, :] + np.eye(2) * landmark_sigma_m**2  # (D, 1, 2, 2)
        S_inv = np.linalg.inv(S)
        d2 = np.einsum("dmi,dmij,dmj->dm", innovation, np.broadcast_to(S_inv, innovation.shape[:2] + (2, 2)), innovation)
        gated = (d2 > self.config.gate_chi2) | (np.abs(radii[:, None] - lm_r[None, :]) > self.config.radius_tolerance_m)
        cost = np.where(gated, 1e6, d2)
        rows, cols = linear_sum_assignment(cost)
        ok = ~gated[rows, cols]
        out[rows[ok]] = np.array([candidates[c].landmark_id for c in cols[ok]], dtype=int)
        return out

    def prune(self, keyframe: int) -> list[int]:
        """Drop tentative landmarks not confirmed within ``prune_after_keyframes`` (spurious detections)."""
        dead = [lid for lid, lm in self.landmarks.items()
                if not lm.confirmed and lm.merged_into is None
                and keyframe - lm.first_keyframe > self.config.prune_after_keyframes]
        for lid in dead:
            del self.landmarks[lid]
        self.pruned += len(dead)
        return dead

    def duplicate_pairs(self, near_xy: np.ndarray) -> list[tuple[int, int]]:
        """Pairs (keep, merge) of confirmed landmarks near the vehicle whose axes are closer than ``merge_distance_m``.

        The older landmark (more sightings on ties) is kept.
        """
        lms = [lm for lm in self.confirmed() if np.linalg.norm(lm.xy - near_xy) < self.config.max_range_m + 2.0]
        if len(lms) < 2:
            return []
        tree = cKDTree(np.array([lm.xy for lm in lms]))
        pairs = []
        used: set[int] = set()
        for i, j in sorted(tree.query_pairs(self.config.merge_distance_m)):
            a, b = lms[i], lms[j]
            if a.landmark_id in used or b.landmark_id in used:
                continue
            if abs(a.radius - b.radius) > self.config.radius_tolerance_m:
                continue
            keep, merge = (a, b) if (a.first_keyframe, -len(a.observations)) <= (b.first_keyframe, -len(b.observations)) else (b, a)
            pairs.append((keep.landmark_id, merge.landmark_id))
            used.update((a.landmark_id, b.landmark_id))
        return pairs
