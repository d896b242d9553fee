"""Raster digital terrain model (DTM): the ground height under every tree.

Per cell, a low percentile of the points' z (understory, trunks and branches
are above the ground, so they do not pull it up); cells that stand out from
the median of their 5x5 neighbourhood are rejected (a cell with no ground
return, only a shrub or a trunk, or a low noise point); holes are filled by
inverse-distance weighting of the nearest remaining cells. A planar slope passes the median test unchanged, so steep terrain
keeps its cells. Units: metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbh.config import GroundConfig
from treeslam.errors import InputError


@dataclass(frozen=True)
class GroundModel:
    """A filled raster DTM.

    ``origin (2,)`` is the x, y of cell (0, 0)'s lower corner; ``cell_m`` the
    cell size; ``heights (ny, nx)`` the ground z at cell centres;
    ``support (ny, nx)`` marks cells with map points within one cell (where
    the DTM is measured, not extrapolated). A ``flat`` model (for
    height-normalised maps) covers the whole plane.
    """

    origin: np.ndarray
    cell_m: float
    heights: np.ndarray
    support: np.ndarray
    flat: bool = False

    @classmethod
    def flat_ground(cls, z: float = 0.0) -> "GroundModel":
        """The ground of a height-normalised map: ``z`` everywhere."""
        return cls(np.zeros(2), 1.0, np.full((1, 1), float(z)), np.ones((1, 1), bool), flat=True)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Ground height (N,) at points ``xy (N, 2)`` by bilinear interpolation (clamped at the edges)."""
        xy = np.atleast_2d(np.asarray(xy, float))
        if self.flat:
            return np.full(len(xy), float(self.heights[0, 0]))
        ny, nx = self.heights.shape
        u = (xy[:, 0] - self.origin[0]) / self.cell_m - 0.5
        v = (xy[:, 1] - self.origin[1]) / self.cell_m - 0.5
        u = np.clip(u, 0.0, nx - 1.0)
        v = np.clip(v, 0.0, ny - 1.0)
        i0 = np.minimum(np.floor(u).astype(np.int64), max(nx - 2, 0))
        j0 = np.minimum(np.floor(v).astype(np.int64), max(ny - 2, 0))
        i1 = np.minimum(i0 + 1, nx - 1)
        j1 = np.minimum(j0 + 1, ny - 1)
        fu = u - i0
        fv = v - j0
        h = self.heights
        return (
            h[j0, i0] * (1 - fu) * (1 - fv)
            + h[j0, i1] * fu * (1 - fv)
            + h[j1, i0] * (1 - fu) * fv
            + h[j1, i1] * fu * fv
        )

    def covers(self, xy: np.ndarray) -> np.ndarray:
        """True (N,) where ``xy (N, 2)`` falls on a supported cell of the map."""
        xy = np.atleast_2d(np.asarray(xy, float))
        if self.flat:
            return np.ones(len(xy), bool)
        ny, nx = self.heights.shape
        i = np.floor((xy[:, 0] - self.origin[0]) / self.cell_m).astype(np.int64)
        j = np.floor((xy[:, 1] - self.origin[1]) / self.cell_m).astype(np.int64)
        inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        out = np.zeros(len(xy), bool)
        out[inside] = self.support[j[inside], i[inside]]
        return out

    def height_above_ground(self, points: np.ndarray) -> np.ndarray:
        """z above the DTM (N,) of points (N, 3)."""
        return points[:, 2] - self.height_at(points[:, :2])


def _neighbourhood_median(grid: np.ndarray, radius: int) -> np.ndarray:
    """NaN-aware median over the (2r+1)^2 neighbourhood of each cell (centre excluded).

    NaN where fewer than 5/6 of the neighbours are valid: a one-sided neighbourhood (the map's edge, a
    hole's rim) on a slope has a biased median, so those cells are not tested.
    """
    ny, nx = grid.shape
    padded = np.pad(grid, radius, constant_values=np.nan)
    shifts = [
        padded[radius + dy : radius + dy + ny, radius + dx : radius + dx + nx]
        for dy in range(-radius, radius + 1)
        for dx in range(-radius, radius + 1)
        if (dy, dx) != (0, 0)
    ]
    stack = np.stack(shifts)
    # np.nanmedian's value, bit for bit, from one sort (NaN sorts last): the mean of the two middle finite values
    ordered = np.sort(stack, axis=0)
    valid = np.isfinite(stack).sum(axis=0)
    lower = np.take_along_axis(ordered, np.maximum((valid - 1) // 2, 0)[None], axis=0)[0]
    upper = np.take_along_axis(ordered, np.minimum(valid // 2, len(shifts) - 1)[None], axis=0)[0]
    complete = valid >= (5 * len(shifts)) // 6
    return np.where(complete, (lower + upper) / 2, np.nan)


GROUND_LAYER_M = 0.10
"""Thickness of the layer above a cell's low percentile whose median is the cell's ground height, metres."""


def _cell_ground(points, flat_index, n_cells, z, percentile):
    """Per-cell low percentile of ``z`` and the median of the layer just above it (NaN for empty cells)."""
    z_span = float(np.ptp(z)) + 1.0
    # one float sort key (cell, then z) is faster than a two-key lexsort; equal keys are the same cell and z (to
    # within rounding), so an unstable (SIMD) sort gives the sorted cells and heights of a stable one
    order = np.argsort(flat_index * z_span + (z - z.min()))
    sorted_cells = flat_index[order]
    sorted_z = z[order]
    counts = np.bincount(sorted_cells, minlength=n_cells)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    occupied = counts > 0
    low = np.full(n_cells, np.nan)
    pick = starts[occupied] + np.floor(percentile / 100.0 * (counts[occupied] - 1)).astype(np.int64)
    low[occupied] = sorted_z[pick]
    # median of the points in [low, low + layer]: sorted within the cell, so it is a rank lookup
    in_layer = (sorted_z >= low[sorted_cells]) & (sorted_z <= low[sorted_cells] + GROUND_LAYER_M)
    layer_count = np.bincount(sorted_cells[in_layer], minlength=n_cells)
    # cells are contiguous in the sorted order and the layer starts at the cell's pick
    first = np.zeros(n_cells, np.int64)
    first[occupied] = pick
    has = layer_count > 0
    ground = low.copy()
    ground[has] = sorted_z[first[has] + (layer_count[has] - 1) // 2]
    return ground, occupied


def build_dtm(points: np.ndarray, config: GroundConfig | None = None) -> GroundModel:
    """Raster DTM of a map ``points (N, 3)``; raises ``InputError`` on an empty map.

    Two passes: the first gives a rough surface and its gradient; the second
    takes each point's height relative to the local slope (so a steep cell's
    low percentile is not its downhill corner) and uses the median of the
    lowest 10 cm layer of each cell.
    """
    config = config or GroundConfig()
    points = np.asarray(points, float)
    if len(points) == 0:
        raise InputError("cannot build a ground model from an empty map")
    cell = config.cell_m
    origin = points[:, :2].min(axis=0)
    ij = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
    nx, ny = int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1
    flat_index = ij[:, 1] * nx + ij[:, 0]
    support = np.bincount(flat_index, minlength=nx * ny).reshape(ny, nx) > 0
    z = points[:, 2]
    grid = None
    for first_pass in (True, False):
        ground, _ = _cell_ground(points, flat_index, nx * ny, z, config.percentile)
        grid = _reject_and_fill(ground.reshape(ny, nx), config)
        if not first_pass or grid.shape[0] < 2 or grid.shape[1] < 2:
            break
        gy, gx = np.gradient(grid, cell)
        offset = points[:, :2] - (origin + (ij + 0.5) * cell)
        z = points[:, 2] - gx.ravel()[flat_index] * offset[:, 0] - gy.ravel()[flat_index] * offset[:, 1]
    return GroundModel(origin=origin, cell_m=cell, heights=grid, support=_dilate(support))


def _reject_and_fill(grid: np.ndarray, config: GroundConfig) -> np.ndarray:
    """Reject cells that stand out from their 5x5 neighbourhood (twice), then fill the holes."""
    for _ in range(2):
        median = _neighbourhood_median(grid, 2)
        bad = np.isfinite(grid) & np.isfinite(median) & (np.abs(grid - median) > config.max_step_m)
        grid = np.where(bad, np.nan, grid)
    valid = np.isfinite(grid)
    if not valid.any():
        raise InputError("no ground cells left in the map")
    return grid if valid.all() else _fill_holes(grid, valid)


def _fill_holes(grid: np.ndarray, valid: np.ndarray, k: int = 8) -> np.ndarray:
    """Fill NaN cells with the inverse-distance weighted mean of the ``k`` nearest valid cells."""
    from scipy.spatial import cKDTree

    jj, ii = np.nonzero(valid)
    hole_j, hole_i = np.nonzero(~valid)
    k = min(k, len(jj))
    distance, index = cKDTree(np.column_stack([ii, jj])).query(np.column_stack([hole_i, hole_j]), k=k)
    distance = np.asarray(distance, float).reshape(len(hole_j), k)
    index = np.asarray(index).reshape(len(hole_j), k)
    weight = 1.0 / np.maximum(distance, 1e-6) ** 2
    filled = grid.copy()
    filled[hole_j, hole_i] = (weight * grid[jj[index], ii[index]]).sum(axis=1) / weight.sum(axis=1)
    return filled


def _dilate(mask: np.ndarray) -> np.ndarray:
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, structure=np.ones((3, 3), bool))
