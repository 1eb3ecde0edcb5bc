"""4D grid cells: points (x, y, z, frame) → cells holding the mean of their points, plus the point →
cell map. The grouping follows the reference exactly: key = round(coordinate / resolution) per axis
(numpy's round-half-to-even), frames binned by ``frames_per_cell``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Cells:
    """xyzt: (C, 4) float32 cell means (x, y, z in metres, t = mean frame × time_scale);
    first: (C,) int64 index of each cell's first point (in input order); count: (C,) int64 points per
    cell; point_cell: (N,) int64 cell of every point."""

    xyzt: np.ndarray
    first: np.ndarray
    count: np.ndarray
    point_cell: np.ndarray


def grid_cells(xyz: np.ndarray, frame: np.ndarray, voxel: float, frames_per_cell: int, time_scale: float,
               z_scale: float = 1.0) -> Cells:
    """Group (N, 3) float64 points (sequence frame, metres) with (N,) integer frame indices into cells."""
    coords = np.empty((len(xyz), 4), dtype=np.float64)
    coords[:, :3] = xyz
    if z_scale != 1.0:
        coords[:, 2] *= z_scale
    coords[:, 3] = frame
    res = np.array([voxel, voxel, voxel, float(frames_per_cell)])
    keys = np.round(coords / res).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if float(np.prod(span.astype(np.float64))) >= 2.0 ** 62:
        raise ValueError("window too large to pack its cell keys into 64 bits")
    packed = ((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]) * span[3] + keys[:, 3]
    order = np.argsort(packed, kind="stable")  # stable: equal keys keep input order → first point first
    sorted_keys = packed[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_keys[1:] != sorted_keys[:-1]]))
    first = order[starts]
    count = np.diff(np.append(starts, len(order)))
    point_cell = np.empty(len(order), dtype=np.int64)
    point_cell[order] = np.repeat(np.arange(len(starts)), count)
    means = np.empty((len(starts), 4), dtype=np.float64)
    for k in range(4):
        means[:, k] = np.add.reduceat(coords[order, k], starts) / count
    means[:, 3] *= time_scale
    return Cells(means.astype(np.float32), first, count, point_cell)


def elliptic_ego_distance(xy: np.ndarray, center_x: float = 0.5, x_scale: float = 0.75) -> np.ndarray:
    """The reference's ego distance in the sensor frame: ‖((x − center_x) · x_scale, y)‖ (metres)."""
    return np.hypot((xy[:, 0] - center_x) * x_scale, xy[:, 1])
