"""ValidMap kernels: BEV cells that hold ground points, and fast queries on them."""

from __future__ import annotations

import numpy as np

from .bev import pack_cells, unpack_cells


def ground_cells(xyz: np.ndarray, cell: float, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) int32 cells and (M,) float32 mean heights of (N, 3) ground points."""
    if len(xyz) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    u, inv, counts = np.unique(pack_cells(np.floor(xyz[:, :2] / cell)), return_inverse=True, return_counts=True)
    height = np.bincount(inv, weights=xyz[:, 2]) / counts
    ok = counts >= min_points
    cells = unpack_cells(u)[ok]
    return cells.astype(np.int32), height[ok].astype(np.float32)


class ValidMapLookup:
    """Fast membership and height queries on one scan's valid cells."""

    def __init__(self, cells: np.ndarray, height: np.ndarray, cell: float):
        self.cell = cell
        self.cells = cells
        keys = pack_cells(cells)
        order = np.argsort(keys)
        self.keys = keys[order]
        self.height = height[order]

    def query(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(valid (n,) bool, height (n,) float, NaN where invalid) at (n, 2) positions."""
        xy = np.atleast_2d(xy)
        if len(self.keys) == 0:
            return np.zeros(len(xy), bool), np.full(len(xy), np.nan)
        k = pack_cells(np.floor(xy / self.cell))
        pos = np.minimum(np.searchsorted(self.keys, k), len(self.keys) - 1)
        valid = self.keys[pos] == k
        return valid, np.where(valid, self.height[pos], np.nan)

    def centers(self) -> np.ndarray:
        """(M, 2) centres of the valid cells."""
        return (self.cells.astype(np.float64) + 0.5) * self.cell
