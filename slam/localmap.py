"""Voxel maps: the local map scans register against, and the 2 cm output map.

``LocalMap`` is the registration target: a voxel map of points within a
radius of the vehicle (so its memory follows the area, not the drive time),
turned into a small_gicp GICP target every few scans. ``VoxelMap`` is the output map: one point per
``voxel`` (2 cm = the paper's one point per 8 cm^3), kept in a hash of packed
integer voxel keys, so its memory grows with the mapped area only. ``VoxelSet``
is graph mode's coverage map: which 2 cm voxels are mapped (one bit each), so
that each scan keeps only its new voxels for the rebuild from optimised poses;
with ``revisit_s`` a 16 cm block unseen for that long is mapped afresh on its
next pass (two passes per block at most), so a revisit keeps its own sampling.
Both maps count the points that fell in each voxel: the weight the DBH fit gives its one point.
"""

from __future__ import annotations

import numpy as np

from treeslam.geometry import transform_points

#: Voxel (m) of the occupancy check done before registration.
OVERLAP_VOXEL_M = 1.0
_KEY_BITS = 21
#: Tiles of the output map are 2**TILE_SHIFT voxels a side (256 x 2 cm = 5.12 m).
TILE_SHIFT = 8
_TILE_BITS = _KEY_BITS - TILE_SHIFT
_LOCAL_BITS = 3 * TILE_SHIFT
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_MAX_HITS = np.iinfo(np.uint16).max


def _pack(idx: np.ndarray) -> np.ndarray:
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def _tile_major_keys(idx: np.ndarray) -> np.ndarray:
    """Voxel keys whose high bits are the tile (13 bits per axis) and low bits the voxel inside it (8 per axis)."""
    tile = idx >> TILE_SHIFT
    local = idx & ((1 << TILE_SHIFT) - 1)
    tile_key = (tile[:, 0] << (2 * _TILE_BITS)) | (tile[:, 1] << _TILE_BITS) | tile[:, 2]
    local_key = (local[:, 0] << (2 * TILE_SHIFT)) | (local[:, 1] << TILE_SHIFT) | local[:, 2]
    return (tile_key << _LOCAL_BITS) | local_key


def _run_starts(values: np.ndarray) -> np.ndarray:
    """Bool mask (N,) of where each run of equal values of a 1-D array begins (``np.r_[True, v[1:] != v[:-1]]``,
    without its index-trick overhead and extra copy)."""
    starts = np.empty(len(values), bool)
    starts[:1] = True
    np.not_equal(values[1:], values[:-1], out=starts[1:])
    return starts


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
    starts = np.flatnonzero(_run_starts(keys))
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
    Every voxel also counts the points that fell in it (``hits``, uint16, saturating): what its one point stands for.
    """

    def __init__(self, voxel: float, merge_every_points: int = 20_000) -> None:
        self.voxel = voxel
        self.merge_every_points = merge_every_points
        self._tiles: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # tile -> (sorted int32 voxel keys, points, hits)
        self._pending: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        self._pending_count: dict[int, int] = {}

    def insert(self, points_world: np.ndarray) -> np.ndarray:
        """Add world-frame points (N,3); each voxel keeps the first point it received.

        Returns a boolean mask (N,) of the points that were queued: one per voxel the map did not hold yet
        (a voxel still queued from an earlier insert may be reported again; ``VoxelSet`` reports each once)."""
        fresh_mask = np.zeros(len(points_world), bool)
        if len(points_world) == 0:
            return fresh_mask
        points_world = np.asarray(points_world, np.float32)  # keys from the stored values: no boundary flips later
        idx = np.floor(points_world / self.voxel).astype(np.int64) + _KEY_OFFSET
        keys = _tile_major_keys(np.clip(idx, 0, (1 << _KEY_BITS) - 1))
        order = np.argsort(keys)  # one (SIMD) sort: grouped by tile, then by voxel
        keys = keys[order]
        first = _run_starts(keys)  # any one point per voxel within a scan
        counts = np.diff(np.flatnonzero(first), append=len(keys)).astype(np.int64)
        keys, order = keys[first], order[first]
        tiles = keys >> _LOCAL_BITS
        local = (keys & ((1 << _LOCAL_BITS) - 1)).astype(np.int32)  # within a tile 24 bits say which voxel
        bounds = np.flatnonzero(tiles[1:] != tiles[:-1]) + 1
        for start, stop in zip(np.r_[0, bounds].tolist(), np.r_[bounds, len(tiles)].tolist()):  # a few dozen tiles per scan
            tile = int(tiles[start])
            tile_keys, tile_order, tile_counts = local[start:stop], order[start:stop], counts[start:stop]
            held = self._tiles.get(tile)
            if held is not None:  # voxels the tile holds keep their first point and count the new ones
                pos = np.minimum(np.searchsorted(held[0], tile_keys), len(held[0]) - 1)
                fresh = held[0][pos] != tile_keys
                seen = pos[~fresh]
                held[2][seen] = np.minimum(held[2][seen] + tile_counts[~fresh], _MAX_HITS)
                tile_keys, tile_order, tile_counts = tile_keys[fresh], tile_order[fresh], tile_counts[fresh]
            if len(tile_keys) == 0:
                continue
            fresh_mask[tile_order] = True
            self._pending.setdefault(tile, []).append((tile_keys, points_world[tile_order], tile_counts))
            count = self._pending_count.get(tile, 0) + len(tile_keys)
            self._pending_count[tile] = count
            if count >= max(self.merge_every_points, 0 if held is None else len(held[0])):
                self._merge_tile(tile)
        return fresh_mask

    def _merge_tile(self, tile: int) -> None:
        """Fold a tile's queued points in (none of their voxels is in the tile yet): a linear insertion into its sorted keys."""
        batches = self._pending.pop(tile, [])
        self._pending_count.pop(tile, None)
        if not batches:
            return
        if len(batches) == 1:
            new_keys, new_points, new_hits = batches[0]
        else:  # earliest batch's point wins, the counts add up
            new_keys, first, inverse = np.unique(np.concatenate([b[0] for b in batches]), return_index=True, return_inverse=True)
            new_points = np.concatenate([b[1] for b in batches])[first]
            new_hits = np.bincount(inverse, np.concatenate([b[2] for b in batches]), len(new_keys))
        new_hits = np.minimum(new_hits, _MAX_HITS).astype(np.uint16)
        held = self._tiles.get(tile)
        if held is None:
            self._tiles[tile] = (new_keys, new_points, new_hits)
            return
        pos = np.searchsorted(held[0], new_keys)  # both sorted: one linear insertion keeps the tile sorted
        self._tiles[tile] = (np.insert(held[0], pos, new_keys), np.insert(held[1], pos, new_points, axis=0),
                             np.insert(held[2], pos, new_hits))

    def _merge_all(self) -> None:
        for tile in list(self._pending):
            self._merge_tile(tile)

    def points(self) -> np.ndarray:
        """All map points, float32 (M,3), tile by tile."""
        self._merge_all()
        if not self._tiles:
            return np.zeros((0, 3), np.float32)
        return np.concatenate([self._tiles[t][1] for t in sorted(self._tiles)])

    def hits(self) -> np.ndarray:
        """Per point of ``points()`` (M,) uint16: how many inserted points fell in its voxel."""
        self._merge_all()
        if not self._tiles:
            return np.zeros(0, np.uint16)
        return np.concatenate([self._tiles[t][2] for t in sorted(self._tiles)])

    def crop(self, center: np.ndarray, radius: float) -> None:
        """Drop every point farther than ``radius`` (m, horizontally) from ``center``."""
        self._merge_all()
        for tile, (keys, points, hits) in list(self._tiles.items()):
            keep = np.linalg.norm(points[:, :2] - np.asarray(center, float)[:2], axis=1) <= radius
            if not keep.any():
                del self._tiles[tile]
            elif not keep.all():
                self._tiles[tile] = (keys[keep], points[keep], hits[keep])

    def __len__(self) -> int:
        self._merge_all()
        return sum(len(tile[0]) for tile in self._tiles.values())

    @property
    def nbytes(self) -> int:
        merged = sum(k.nbytes + p.nbytes + h.nbytes for k, p, h in self._tiles.values())
        return int(merged + 28 * sum(self._pending_count.values()))


#: A ``VoxelSet`` block is 2**BLOCK_SHIFT voxels a side (8 x 2 cm = 16 cm), one bit per voxel (64 bytes).
BLOCK_SHIFT = 3
_BLOCK_AXIS_BITS = _KEY_BITS - BLOCK_SHIFT
_LOCAL_VOXEL_BITS = 3 * BLOCK_SHIFT
_BLOCK_BYTES = (1 << _LOCAL_VOXEL_BITS) // 8
SET_MAX_HITS = 255
"""A ``VoxelSet`` voxel's hits saturate here (a 2 cm voxel of the young loop gets 89 at most, 23 at the 99th percentile)."""


def _grown(buffer: np.ndarray, size: int) -> np.ndarray:
    """``buffer`` if it holds ``size`` items, else a zero-padded copy at least twice as long (amortised growth)."""
    if size <= len(buffer):
        return buffer
    grown = np.zeros(max(size, 2 * len(buffer)), buffer.dtype)
    grown[: len(buffer)] = buffer
    return grown


class VoxelSet:
    """Which voxels have been seen: one bit per voxel in 16 cm blocks, no points (graph mode's coverage map).

    Blocks are found through sorted arrays of their keys (a scan touches a few thousand blocks, so one
    ``searchsorted`` of those), voxels are bits of the block's 64 bytes. An insert is one sort of the
    batch's voxel keys plus vectorised gathers (no per-tile Python loop, no rehash). New block keys go into a
    small sorted index of recent blocks, merged into the main one once it holds an eighth as many
    (``RECENT_BLOCKS`` at least): a scan's insertion moves the small index only, not the 16 bytes per block held
    of the main one (that took 6 ms a scan at 900 k blocks; the 5-minute mature loop ends with 500 k).
    Memory: 64 bytes per touched block plus 24 bytes of key and id, 2-3 bytes per voxel on a 2 cm
    forest map (``VoxelMap``: 16), and the hits below.

    Passes (``revisit_s``, seconds, else never): every block keeps the stamp of the last insert that touched it
    and its pass count (9 bytes). A block no insert touched for more than ``revisit_s`` starts a new pass when it
    is touched again: its bits are cleared, so that pass's voxels are all new again (one fancy-indexed store per
    such block, no extra sort); a block seen ``max_passes`` times is closed (a later pass reports nothing new in
    it). A block in view stays in its pass however long, so a stop adds nothing, and the voxels reported stay
    bounded by ``max_passes`` times the area.

    Hits: every voxel counts the points that fell in it during its block's pass (uint8, saturating at
    ``SET_MAX_HITS``; 512 bytes per block and pass, about 16 bytes per voxel on a 2 cm forest map), so the one
    point a map keeps per voxel can stand for the returns the thinning dropped (``insert(with_slots=True)`` gives
    each voxel's slot, ``hits(slots)`` its count). A new pass of a block takes a
    new row, so the earlier pass's counts stay with its points; a closed block counts nothing more.
    """

    RECENT_BLOCKS = 1 << 14
    """The recent blocks' index is merged into the main one past this many (or an eighth of the main one's)."""
    SLOTS_PER_ROW = 1 << _LOCAL_VOXEL_BITS
    """Hit slots per block row (one per voxel of the block): every slot ``insert`` gave is below rows held x this."""

    def __init__(self, voxel: float, revisit_s: float | None = None, max_passes: int = 2) -> None:
        self.voxel = voxel
        self.revisit_s = revisit_s
        self.max_passes = int(max_passes)
        self._block_keys = np.zeros(0, np.int64)  # sorted
        self._block_ids = np.zeros(0, np.int64)  # the id (row of the bits) of each sorted key
        self._recent_keys = np.zeros(0, np.int64)  # sorted, the blocks added since the last merge (none of them above)
        self._recent_ids = np.zeros(0, np.int64)
        self._keys_by_id = np.zeros(4096, np.int64)  # the first _n_blocks are used
        self._bits = np.zeros(4096 * _BLOCK_BYTES, np.uint8)
        self._seen_at = np.full(4096, -np.inf)  # per block id: stamp (s) of the last insert that touched it
        self._passes = np.zeros(4096, np.uint8)  # per block id: passes begun (at most max_passes + 1)
        self._hits = np.zeros(4096 << _LOCAL_VOXEL_BITS, np.uint8)  # per block id and voxel: points in its pass
        self._n_blocks = 0
        self._count = 0

    def _voxel_keys(self, points: np.ndarray) -> np.ndarray:
        """Block-major voxel keys (N,) int64: the block (18 bits per axis) above the voxel inside it (3 per axis)."""
        scaled = np.divide(points.T, self.voxel, order="C")  # (3,N): one contiguous row per axis
        idx = np.floor(scaled, out=scaled).astype(np.int64)
        idx += _KEY_OFFSET
        np.clip(idx, 0, (1 << _KEY_BITS) - 1, out=idx)
        x, y, z = idx
        inner = (1 << BLOCK_SHIFT) - 1
        key = (x >> BLOCK_SHIFT) << (2 * _BLOCK_AXIS_BITS + _LOCAL_VOXEL_BITS)
        key |= (y >> BLOCK_SHIFT) << (_BLOCK_AXIS_BITS + _LOCAL_VOXEL_BITS)
        key |= (z >> BLOCK_SHIFT) << _LOCAL_VOXEL_BITS
        key |= (x & inner) << (2 * BLOCK_SHIFT)
        key |= (y & inner) << BLOCK_SHIFT
        key |= z & inner
        return key

    def _block_rows(self, block_keys: np.ndarray) -> np.ndarray:
        """Rows (ids) of sorted unique block keys, creating the blocks not held yet."""
        rows = np.full(len(block_keys), -1, np.int64)
        for keys, ids in ((self._block_keys, self._block_ids), (self._recent_keys, self._recent_ids)):
            at, held = self._find(keys, block_keys)
            rows[held] = ids[at[held]]
        unknown = rows < 0
        new = block_keys[unknown]
        if len(new):
            ids = self._new_rows(new)
            pos = np.searchsorted(self._recent_keys, new)  # one linear insertion into the small index
            self._recent_keys = np.insert(self._recent_keys, pos, new)
            self._recent_ids = np.insert(self._recent_ids, pos, ids)
            rows[unknown] = ids
            if len(self._recent_keys) > max(self.RECENT_BLOCKS, len(self._block_keys) >> 3):
                self._merge_recent()
        return rows

    @staticmethod
    def _find(sorted_keys: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where each of ``keys`` sits in ``sorted_keys`` and whether it is there (positions (K,), bool (K,))."""
        if len(sorted_keys) == 0:
            return np.zeros(len(keys), np.int64), np.zeros(len(keys), bool)
        at = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
        return at, sorted_keys[at] == keys

    def _merge_recent(self) -> None:
        """Fold the recent blocks' index into the main one (one linear insertion; disjoint keys)."""
        pos = np.searchsorted(self._block_keys, self._recent_keys)
        self._block_keys = np.insert(self._block_keys, pos, self._recent_keys)
        self._block_ids = np.insert(self._block_ids, pos, self._recent_ids)
        self._recent_keys, self._recent_ids = np.zeros(0, np.int64), np.zeros(0, np.int64)

    def _reassign(self, keys: np.ndarray, ids: np.ndarray) -> None:
        """Point the held block ``keys`` (sorted, unique) at the rows ``ids`` in whichever index holds them."""
        for sorted_keys, sorted_ids in ((self._block_keys, self._block_ids), (self._recent_keys, self._recent_ids)):
            at, held = self._find(sorted_keys, keys)
            sorted_ids[at[held]] = ids[held]

    def _new_rows(self, keys: np.ndarray) -> np.ndarray:
        """Ids of fresh rows (zero bits and hits, never seen) for the block ``keys``; the index is the caller's."""
        ids = np.arange(self._n_blocks, self._n_blocks + len(keys))
        n = self._n_blocks + len(keys)
        self._bits = _grown(self._bits, n * _BLOCK_BYTES)
        self._hits = _grown(self._hits, n << _LOCAL_VOXEL_BITS)
        self._keys_by_id = _grown(self._keys_by_id, n)
        self._keys_by_id[ids] = keys
        self._seen_at = _grown(self._seen_at, n)
        self._seen_at[ids] = -np.inf
        self._passes = _grown(self._passes, n)
        self._n_blocks = n
        return ids

    def insert(self, points_world: np.ndarray, stamp: float | None = None, with_slots: bool = False):
        """Mark the voxels of world points (N,3) seen at ``stamp`` (s; needed with ``revisit_s``) as seen, and count
        their points (a closed block's are not counted).

        Returns ``(first, fresh)``: ``first`` (M,) the index of the first point of each voxel of the batch,
        in input order (a voxel downsample of the batch), and ``fresh`` (M,) bool, True for the voxels the
        set did not hold before: each new voxel is reported exactly once (once per pass of its block with
        ``revisit_s``, on its first ``max_passes`` passes). ``with_slots`` adds ``slots`` (M,): where each
        voxel's hits of this pass are counted (``hits``), uint32 while the set has fewer than 2**23 block rows
        (17 times the 5-minute mature loop's), int64 beyond."""
        if len(points_world) == 0:
            empty = (np.zeros(0, np.int64), np.zeros(0, bool))
            return (*empty, np.zeros(0, self._slot_dtype())) if with_slots else empty
        keys = self._voxel_keys(np.asarray(points_world))
        order = np.argsort(keys)  # one (SIMD) sort: grouped by block, then by voxel
        keys = keys[order]
        starts = np.flatnonzero(_run_starts(keys))
        first = np.minimum.reduceat(order, starts)  # the first point of each voxel, as voxel_downsample keeps
        n_points = np.diff(starts, append=len(keys))
        keys = keys[starts]
        block = keys >> _LOCAL_VOXEL_BITS
        new_block = _run_starts(block)
        block_of_voxel = np.cumsum(new_block) - 1
        block_rows = self._block_rows(block[new_block])
        closed = None
        if self.revisit_s is not None:
            block_rows, closed = self._begin_passes(block[new_block], block_rows, stamp)
        rows = block_rows[block_of_voxel]
        local = keys & ((1 << _LOCAL_VOXEL_BITS) - 1)
        byte = rows * _BLOCK_BYTES + (local >> 3)
        bit = np.left_shift(1, local & 7).astype(np.uint8)
        fresh = (self._bits[byte] & bit) == 0
        counts = None if closed is None or not closed.any() else ~closed[block_of_voxel]  # the voxels of open blocks
        if counts is not None:
            fresh &= counts
        if fresh.any():
            byte_f, bit_f = byte[fresh], bit[fresh]  # sorted by voxel key: voxels sharing a byte are neighbours
            group = np.flatnonzero(_run_starts(byte_f))
            self._bits[byte_f[group]] |= np.bitwise_or.reduceat(bit_f, group)
            self._count += int(fresh.sum())
        slots = (rows << _LOCAL_VOXEL_BITS) | local
        counted = slots if counts is None else slots[counts]
        added = n_points if counts is None else n_points[counts]
        self._hits[counted] = np.minimum(self._hits[counted] + added, SET_MAX_HITS)  # one slot per voxel of the batch
        voxel_at = np.zeros(len(order), np.int32)  # back to input order without a second sort: 1 + each first point's voxel
        voxel_at[first] = np.arange(1, len(first) + 1, dtype=np.int32)
        first = np.flatnonzero(voxel_at)
        voxel = voxel_at[first] - 1
        if with_slots:
            return first, fresh[voxel], slots[voxel].astype(self._slot_dtype())
        return first, fresh[voxel]

    def _slot_dtype(self) -> type:
        """The narrowest dtype that holds every slot of the rows held: uint32 up to 2**23 rows, else int64."""
        return np.uint32 if self._n_blocks * self.SLOTS_PER_ROW <= 1 << 32 else np.int64

    def hits(self, slots: np.ndarray) -> np.ndarray:
        """The points counted (uint8, 1..``SET_MAX_HITS``) in the voxels of ``slots`` (from ``insert(with_slots=True)``) in their pass."""
        return self._hits[np.asarray(slots, np.int64)]

    def set_hits(self, slots: np.ndarray, hits: np.ndarray) -> None:
        """Put back the counts ``hits`` (uint8) of the voxels ``slots`` (as ``hits(slots)`` gave them),
        e.g. into a set ``from_state`` restored (its state keeps no hits)."""
        self._hits[np.asarray(slots, np.int64)] = hits

    def _begin_passes(self, block_keys: np.ndarray, block_rows: np.ndarray, stamp: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Per block of a batch (sorted unique keys and their rows): start a new pass where no insert touched it for
        more than ``revisit_s`` (a new row: its voxels are new again, the old row keeps its hits and loses its bits),
        mark all of them seen at ``stamp`` (s); returns the rows and which are closed (bool, seen on more than
        ``max_passes`` passes: nothing in them is new)."""
        if stamp is None:
            raise ValueError("VoxelSet.insert needs the batch's stamp when revisit_s is set")
        stale = float(stamp) - self._seen_at[block_rows] > self.revisit_s  # a block never seen: -inf, stale
        self._seen_at[block_rows] = stamp
        if stale.any():
            begun = block_rows[stale]
            passes = np.minimum(self._passes[begun] + 1, self.max_passes + 1).astype(np.uint8)
            self._passes[begun] = passes
            again = np.flatnonzero(stale)[(passes > 1) & (passes <= self.max_passes)]  # a new block's row is fresh
            if len(again):
                old = block_rows[again]
                blocks = self._bits.reshape(-1, _BLOCK_BYTES)  # a view: the buffer is a whole number of blocks
                self._count -= int(np.bitwise_count(blocks[old]).sum(dtype=np.int64))
                blocks[old] = 0
                ids = self._new_rows(block_keys[again])
                self._seen_at[ids], self._passes[ids] = stamp, self._passes[old]
                self._keys_by_id[old] = -1  # the earlier pass's row: its hits only
                self._reassign(block_keys[again], ids)
                block_rows = block_rows.copy()
                block_rows[again] = ids
        return block_rows, self._passes[block_rows] > self.max_passes

    def points(self) -> np.ndarray:
        """The centre of every voxel held (in its block's current pass), float32 (M,3) (the set keeps no points)."""
        out = []
        step = 32768  # blocks per chunk: 16 MB of unpacked bits at a time
        for start in range(0, self._n_blocks, step):
            stop = min(start + step, self._n_blocks)
            unpacked = np.unpackbits(self._bits[start * _BLOCK_BYTES: stop * _BLOCK_BYTES].reshape(stop - start, -1), axis=1, bitorder="little")
            row, local = np.nonzero(unpacked)
            block_key = self._keys_by_id[start + row]
            mask = (1 << _BLOCK_AXIS_BITS) - 1
            block = np.stack([block_key >> (2 * _BLOCK_AXIS_BITS), (block_key >> _BLOCK_AXIS_BITS) & mask, block_key & mask], axis=1)
            lmask = (1 << BLOCK_SHIFT) - 1
            inner = np.stack([local >> (2 * BLOCK_SHIFT), (local >> BLOCK_SHIFT) & lmask, local & lmask], axis=1)
            idx = (block << BLOCK_SHIFT) + inner - _KEY_OFFSET
            out.append(((idx + 0.5) * self.voxel).astype(np.float32))
        return np.concatenate(out) if out else np.zeros((0, 3), np.float32)

    def state(self) -> dict:
        """Plain data to resume from (the block keys in id order, their bits, last stamps and pass counts; 81 bytes per
        block; not the hits, which a set restored from it counts afresh unless they are put back, ``set_hits``)."""
        n = self._n_blocks
        return {"voxel": self.voxel, "keys_by_id": self._keys_by_id[:n].copy(), "bits": self._bits[: n * _BLOCK_BYTES].copy(),
                "seen_at": self._seen_at[:n].copy(), "passes": self._passes[:n].copy()}

    @classmethod
    def from_state(cls, state: dict, revisit_s: float | None = None, max_passes: int = 2) -> "VoxelSet":
        """The set ``state()`` saved, with ``revisit_s`` and ``max_passes`` as in the constructor (a state saved
        without stamps counts each block held as seen once, long ago)."""
        out = cls(float(state["voxel"]), revisit_s, max_passes)
        keys = np.asarray(state["keys_by_id"], np.int64)
        out._n_blocks = len(keys)
        out._keys_by_id = _grown(out._keys_by_id, len(keys))
        out._keys_by_id[: len(keys)] = keys
        out._bits = _grown(out._bits, len(keys) * _BLOCK_BYTES)
        out._bits[: len(keys) * _BLOCK_BYTES] = state["bits"]
        out._seen_at = _grown(out._seen_at, len(keys))
        out._seen_at[: len(keys)] = state.get("seen_at", -np.inf)
        out._passes = _grown(out._passes, len(keys))
        out._passes[: len(keys)] = state.get("passes", 1)
        out._hits = _grown(out._hits, len(keys) << _LOCAL_VOXEL_BITS)  # hits are not saved: they start again at 0
        live = np.flatnonzero(keys >= 0)  # an earlier pass's row (key -1) is in no block's index
        order = live[np.argsort(keys[live])]
        out._block_keys, out._block_ids = keys[order], order.astype(np.int64)
        out._count = int(np.bitwise_count(out._bits).sum(dtype=np.int64))
        return out

    def __len__(self) -> int:
        return self._count

    @property
    def nbytes(self) -> int:
        return int(self._bits.nbytes + self._block_keys.nbytes + self._block_ids.nbytes + self._keys_by_id.nbytes
                   + self._recent_keys.nbytes + self._recent_ids.nbytes
                   + self._seen_at.nbytes + self._passes.nbytes + self._hits.nbytes)


def cover_scan(coverage: VoxelSet, stamp: float, T_world_base: np.ndarray, near: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Graph mode's map stage for one scan: its base-frame points ``near`` (N,3) float32, placed with the front end's
    pose, go into the coverage map. Returns the detection cloud (the scan's first point per voxel, base frame) and,
    when some voxels were new to their block's pass, those points (what the rebuild keeps) and their hit slots."""
    placed = transform_points(T_world_base, near.astype(np.float64))
    first, fresh, slots = coverage.insert(placed, stamp, with_slots=True)
    detection_cloud = near[first]
    if not fresh.any():
        return detection_cloud, None, None
    return detection_cloud, detection_cloud[fresh], slots[fresh]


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
