"""Voxel maps: the local map scans register against, and the 2 cm output map.

``LocalMap`` is the registration target: a voxel map of points within a
radius of the vehicle (so its memory follows the area, not the drive time),
turned into a small_gicp GICP target every few scans. ``VoxelMap`` is the output map: one point per
``voxel`` (2 cm = the paper's one point per 8 cm^3), kept in a hash of packed
integer voxel keys, so its memory grows with the mapped area only.
"""

from __future__ import annotations

import numpy as np

#: Voxel (m) of the occupancy check done before registration.
OVERLAP_VOXEL_M = 1.0
_KEY_BITS = 21
#: Tiles of the output map are 2**TILE_SHIFT voxels a side (256 x 2 cm = 5.12 m).
TILE_SHIFT = 8
_TILE_BITS = _KEY_BITS - TILE_SHIFT
_LOCAL_BITS = 3 * TILE_SHIFT
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def _pack(idx: np.ndarray) -> np.ndarray:
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def _tile_major_keys(idx: np.ndarray) -> np.ndarray:
    """Voxel keys whose high bits are the tile (13 bits per axis) and low bits the voxel inside it (8 per axis)."""
    tile = idx >> TILE_SHIFT
    local = idx & ((1 << TILE_SHIFT) - 1)
    tile_key = (tile[:, 0] << (2 * _TILE_BITS)) | (tile[:, 1] << _TILE_BITS) | tile[:, 2]
    local_key = (local[:, 0] << (2 * TILE_SHIFT)) | (local[:, 1] << TILE_SHIFT) | local[:, 2]
    return (tile_key << _LOCAL_BITS) | local_key


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """Pack the integer voxel coordinates of points (N,3) into int64 keys (21 bits per axis)."""
    idx = np.floor(points / voxel).astype(np.int64) + _KEY_OFFSET
    return _pack(np.clip(idx, 0, (1 << _KEY_BITS) - 1))


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Keep the first point of every voxel (metres); float32 (M,3)."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    keys = voxel_keys(points, voxel)
    order = np.argsort(keys)  # unstable (SIMD) sort; the first point of a voxel is its smallest index
    keys = keys[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    first = np.sort(np.minimum.reduceat(order, starts))
    return np.ascontiguousarray(points[first], dtype=np.float32)


class VoxelMap:
    """Output map: one point per voxel, first come first kept, in spatial tiles.

    Points are grouped into tiles of ``2**TILE_SHIFT`` voxels a side; each tile keeps its sorted voxel
    keys and points. An insertion first drops the points whose voxel the tile already holds or has queued (a binary
    search, so a revisit adds nothing and costs no merge), then queues the rest; a tile merges its queue
    once it holds ``max(merge_every_points, tile size)`` points. A merge costs what the tile holds and
    comes only after as many new points, so the amortised cost per inserted point stays constant as the
    map grows with the area for hours, and the queue never holds more than the tile (or 20k points).
    """

    def __init__(self, voxel: float, merge_every_points: int = 20_000, exact_fresh: bool = False) -> None:
        """``exact_fresh``: also skip voxels still queued, so that ``insert`` reports each new voxel exactly once
        (graph mode's coverage map needs that; the output map does not, its merge drops repeats, and the check
        costs about half an insert)."""
        self.voxel = voxel
        self.merge_every_points = merge_every_points
        self.exact_fresh = exact_fresh
        self._tiles: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # tile -> (sorted int32 voxel keys inside it, points)
        self._pending: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._pending_count: dict[int, int] = {}
        self._pending_keys: dict[int, np.ndarray] = {}  # tile -> sorted int32 voxel keys of its queue

    def insert(self, points_world: np.ndarray) -> np.ndarray:
        """Add world-frame points (N,3); each voxel keeps the first point it received.

        Returns a boolean mask (N,) of the points that were queued: one per voxel the map did not hold yet
        (with ``exact_fresh`` off, a voxel still queued from an earlier insert may be reported again)."""
        fresh_mask = np.zeros(len(points_world), bool)
        if len(points_world) == 0:
            return fresh_mask
        points_world = np.asarray(points_world, np.float32)  # keys from the stored values: no boundary flips later
        idx = np.floor(points_world / self.voxel).astype(np.int64) + _KEY_OFFSET
        keys = _tile_major_keys(np.clip(idx, 0, (1 << _KEY_BITS) - 1))
        order = np.argsort(keys)  # one (SIMD) sort: grouped by tile, then by voxel
        keys = keys[order]
        first = np.r_[True, keys[1:] != keys[:-1]]  # any one point per voxel within a scan
        keys, order = keys[first], order[first]
        tiles = keys >> _LOCAL_BITS
        local = (keys & ((1 << _LOCAL_BITS) - 1)).astype(np.int32)  # within a tile 24 bits say which voxel
        bounds = np.flatnonzero(tiles[1:] != tiles[:-1]) + 1
        for start, stop in zip(np.r_[0, bounds].tolist(), np.r_[bounds, len(tiles)].tolist()):  # a few dozen tiles per scan
            tile = int(tiles[start])
            tile_keys, tile_order = local[start:stop], order[start:stop]
            held = self._tiles.get(tile)
            queued = self._pending_keys.get(tile) if self.exact_fresh else None
            for known in (None if held is None else held[0], queued):  # voxels held or queued keep their first point
                if known is not None and len(tile_keys):
                    pos = np.searchsorted(known, tile_keys)
                    fresh = known[np.minimum(pos, len(known) - 1)] != tile_keys
                    tile_keys, tile_order = tile_keys[fresh], tile_order[fresh]
            if len(tile_keys) == 0:
                continue
            fresh_mask[tile_order] = True
            if self.exact_fresh:
                self._pending_keys[tile] = tile_keys if queued is None else np.insert(queued, np.searchsorted(queued, tile_keys), tile_keys)
            self._pending.setdefault(tile, []).append((tile_keys, points_world[tile_order]))
            count = self._pending_count.get(tile, 0) + len(tile_keys)
            self._pending_count[tile] = count
            if count >= max(self.merge_every_points, 0 if held is None else len(held[0])):
                self._merge_tile(tile)
        return fresh_mask

    def _merge_tile(self, tile: int) -> None:
        """Fold a tile's queued points in (none of their voxels is in the tile yet): a linear insertion into its sorted keys."""
        batches = self._pending.pop(tile, [])
        self._pending_count.pop(tile, None)
        self._pending_keys.pop(tile, None)
        if not batches:
            return
        if len(batches) == 1:
            new_keys, new_points = batches[0]
        else:
            new_keys, first = np.unique(np.concatenate([b[0] for b in batches]), return_index=True)  # earliest batch wins
            new_points = np.concatenate([b[1] for b in batches])[first]
        held = self._tiles.get(tile)
        if held is None:
            self._tiles[tile] = (new_keys, new_points)
            return
        pos = np.searchsorted(held[0], new_keys)  # both sorted: one linear insertion keeps the tile sorted
        self._tiles[tile] = (np.insert(held[0], pos, new_keys), np.insert(held[1], pos, new_points, axis=0))

    def _merge_all(self) -> None:
        for tile in list(self._pending):
            self._merge_tile(tile)

    def points(self) -> np.ndarray:
        """All map points, float32 (M,3), tile by tile."""
        self._merge_all()
        if not self._tiles:
            return np.zeros((0, 3), np.float32)
        return np.concatenate([self._tiles[t][1] for t in sorted(self._tiles)])

    def crop(self, center: np.ndarray, radius: float) -> None:
        """Drop every point farther than ``radius`` (m, horizontally) from ``center``."""
        self._merge_all()
        for tile, (keys, points) in list(self._tiles.items()):
            keep = np.linalg.norm(points[:, :2] - np.asarray(center, float)[:2], axis=1) <= radius
            if not keep.any():
                del self._tiles[tile]
            elif not keep.all():
                self._tiles[tile] = (keys[keep], points[keep])

    def __len__(self) -> int:
        self._merge_all()
        return sum(len(k) for k, _ in self._tiles.values())

    @property
    def nbytes(self) -> int:
        merged = sum(k.nbytes + p.nbytes for k, p in self._tiles.values())
        return int(merged + 20 * sum(self._pending_count.values()))


class LocalMap:
    """The registration target: a voxel map of world points within ``radius`` of the vehicle.

    One point per ``voxel``; the small_gicp target (points with covariances and a KdTree, for GICP)
    is rebuilt from it every ``rebuild_every`` insertions, after cropping to ``radius`` around the
    latest pose, so memory is bounded by the area within that radius.
    """

    def __init__(self, voxel: float, radius: float, rebuild_every: int = 5, num_neighbors: int = 10, num_threads: int = 1) -> None:
        self.voxel = voxel
        self.radius = radius
        self.rebuild_every = rebuild_every
        self.num_neighbors = num_neighbors
        self.num_threads = num_threads
        self._points = VoxelMap(voxel, merge_every_points=1 << 30)  # merged at each rebuild
        self._target = None
        self._tree = None
        self._coarse_keys = np.zeros(0, np.int64)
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

        self._points.crop(position, self.radius)
        pts = self._points.points()
        cloud = small_gicp.PointCloud(pts.astype(np.float64))
        tree = small_gicp.KdTree(cloud)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=self.num_neighbors, num_threads=self.num_threads)
        self._target, self._tree = cloud, tree
        self._coarse_keys = np.unique(voxel_keys(pts, OVERLAP_VOXEL_M))
        self._since_rebuild = 0

    def overlap(self, points_world: np.ndarray) -> float:
        """Fraction of points that fall in an occupied ``OVERLAP_VOXEL_M`` voxel of the target (a cheap check
        before ICP: a scan of somewhere else, or garbage, would make every nearest-neighbour search slow)."""
        if len(points_world) == 0 or len(self._coarse_keys) == 0:
            return 0.0
        keys = voxel_keys(points_world, OVERLAP_VOXEL_M)
        pos = np.clip(np.searchsorted(self._coarse_keys, keys), 0, len(self._coarse_keys) - 1)
        return float(np.mean(self._coarse_keys[pos] == keys))

    def points(self) -> np.ndarray:
        """The local map's points (world frame), float32 (M,3)."""
        return self._points.points()

    def state(self) -> dict:
        """Plain data to resume from: the map points, the current target's points and the rebuild counter."""
        target = np.zeros((0, 3)) if self._target is None else np.asarray(self._target.points())[:, :3].copy()
        return {"points": self._points.points().copy(), "target": target, "since_rebuild": self._since_rebuild, "inserted": self.inserted}

    def restore(self, state: dict) -> None:
        """Refill from ``state()``: the same points and the same registration target as when it was taken."""
        import small_gicp

        self._points = VoxelMap(self.voxel, merge_every_points=1 << 30)
        self._points.insert(state["points"])
        self.inserted, self._since_rebuild = int(state["inserted"]), int(state["since_rebuild"])
        self._target = self._tree = None
        self._coarse_keys = np.zeros(0, np.int64)
        if len(state["target"]):
            cloud = small_gicp.PointCloud(np.asarray(state["target"], np.float64))
            tree = small_gicp.KdTree(cloud)
            small_gicp.estimate_covariances(cloud, tree, num_neighbors=self.num_neighbors, num_threads=self.num_threads)
            self._target, self._tree = cloud, tree
            self._coarse_keys = np.unique(voxel_keys(np.asarray(state["target"]), OVERLAP_VOXEL_M))

    @property
    def target(self):
        """(small_gicp PointCloud with covariances, its KdTree), or (None, None) before the first insert."""
        return self._target, self._tree

    def __len__(self) -> int:
        return len(self._points)

    @property
    def nbytes(self) -> int:
        return self._points.nbytes
