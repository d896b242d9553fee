"""Voxel maps: the local map scans register against, and the 2 cm output map.

``LocalMap`` is the registration target: a voxel map of points within a
radius of the vehicle (so its memory follows the area, not the drive time),
turned into a small_gicp GICP target every few scans. ``VoxelMap`` is the output map: one point per
``voxel`` (2 cm = the paper's one point per 8 cm^3), kept in a hash of packed
integer voxel keys, so its memory grows with the mapped area only.
"""

from __future__ import annotations

import numpy as np

_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """Pack the integer voxel coordinates of points (N,3) into int64 keys (21 bits per axis)."""
    idx = np.floor(points / voxel).astype(np.int64) + _KEY_OFFSET
    idx = np.clip(idx, 0, (1 << _KEY_BITS) - 1)
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Keep the first point of every voxel (metres); float32 (M,3)."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    return np.ascontiguousarray(points[np.sort(first)], dtype=np.float32)


class VoxelMap:
    """Output map: one point per voxel, first come first kept; inserts are merged in amortised batches."""

    def __init__(self, voxel: float, merge_every_points: int = 500_000) -> None:
        self.voxel = voxel
        self.merge_every_points = merge_every_points
        self._keys = np.zeros(0, np.int64)
        self._points = np.zeros((0, 3), np.float32)
        self._pending: list[np.ndarray] = []
        self._pending_count = 0

    def insert(self, points_world: np.ndarray) -> None:
        """Add world-frame points (N,3); each voxel keeps the first point it received."""
        if len(points_world) == 0:
            return
        self._pending.append(voxel_downsample(points_world, self.voxel))
        self._pending_count += len(self._pending[-1])
        if self._pending_count >= self.merge_every_points:
            self._merge()

    def _merge(self) -> None:
        """Fold pending points in: O(pending log pending) for the new keys plus a linear merge of two sorted runs."""
        if not self._pending:
            return
        new = np.concatenate(self._pending)
        self._pending, self._pending_count = [], 0
        keys, first = np.unique(voxel_keys(new, self.voxel), return_index=True)
        if len(self._keys):
            pos = np.clip(np.searchsorted(self._keys, keys), 0, len(self._keys) - 1)
            fresh = self._keys[pos] != keys
            keys, first = keys[fresh], first[fresh]
        all_keys = np.concatenate([self._keys, keys])
        order = np.argsort(all_keys, kind="stable")  # two sorted runs: timsort merges them in linear time
        self._keys = all_keys[order]
        self._points = np.ascontiguousarray(np.concatenate([self._points, new[first]])[order])

    def points(self) -> np.ndarray:
        """All map points, float32 (M,3)."""
        self._merge()
        return self._points

    def __len__(self) -> int:
        self._merge()
        return len(self._points)

    @property
    def nbytes(self) -> int:
        return int(self._points.nbytes + self._keys.nbytes + sum(p.nbytes for p in self._pending))


class LocalMap:
    """The registration target: a voxel map of world points within ``radius`` of the vehicle.

    One point per ``voxel``; the small_gicp target (points with covariances and a KdTree, for GICP)
    is rebuilt from it every ``rebuild_every`` insertions, after cropping to ``radius`` around the
    latest pose, so memory is bounded by the area within that radius.
    """

    def __init__(self, voxel: float, radius: float, rebuild_every: int = 5, num_neighbors: int = 10) -> None:
        self.voxel = voxel
        self.radius = radius
        self.rebuild_every = rebuild_every
        self.num_neighbors = num_neighbors
        self._points = VoxelMap(voxel, merge_every_points=1)
        self._target = None
        self._tree = None
        self._since_rebuild = 0
        self.inserted = 0

    def insert(self, points_world: np.ndarray, position: np.ndarray) -> None:
        """Add world-frame points seen from ``position`` (3,); crop and rebuild the target when due."""
        self._points.insert(points_world)
        self.inserted += 1
        self._since_rebuild += 1
        if self._target is None or self._since_rebuild >= self.rebuild_every:
            self._rebuild(np.asarray(position, float))

    def _rebuild(self, position: np.ndarray) -> None:
        import small_gicp

        pts = self._points.points()
        near = np.linalg.norm(pts[:, :2] - position[:2], axis=1) <= self.radius
        if not near.all():
            self._points = VoxelMap(self.voxel, merge_every_points=1)
            self._points.insert(pts[near])
            pts = self._points.points()
        cloud = small_gicp.PointCloud(pts.astype(np.float64))
        tree = small_gicp.KdTree(cloud)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=self.num_neighbors)
        self._target, self._tree = cloud, tree
        self._since_rebuild = 0

    @property
    def target(self):
        """(small_gicp PointCloud with covariances, its KdTree), or (None, None) before the first insert."""
        return self._target, self._tree

    def __len__(self) -> int:
        return len(self._points)

    @property
    def nbytes(self) -> int:
        return self._points.nbytes
