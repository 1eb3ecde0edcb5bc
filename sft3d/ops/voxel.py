"""4D grid cells: points (x, y, z, frame) → cells holding the mean of their points, plus the point →
cell map. The grouping follows the reference exactly: key = round(coordinate / resolution) per axis
(numpy's round-half-to-even) in the sequence frame, frames binned by ``frames_per_cell``.

Keys are packed into one int64 per point (21 + 21 + 13 + 8 bits): x, y within ±52 km of the sequence
origin at 5 cm, z within ±204 m, up to 255 time bins per window."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BITS = (21, 21, 13, 8)  # x, y, z, t
_OFFSETS = (1 << 20, 1 << 20, 1 << 12, 0)


@dataclass
class Cells:
    """xyzt: (C, 4) float32 cell means (x, y, z in metres, t = mean frame × time_scale);
    first: (C,) int64 index of each cell's first point (in input order); count: (C,) int64 points per
    cell; point_cell: (N,) int64 cell of every point."""

    xyzt: np.ndarray
    first: np.ndarray
    count: np.ndarray
    point_cell: np.ndarray


class GridRangeError(ValueError):
    """Points beyond what the packed keys can hold on one axis: ``axis`` ("x", "y", "z" or "time"),
    ``reach`` (the largest |coordinate| that fits: metres, or frames for time) and ``worst`` (the
    farthest value given)."""

    def __init__(self, axis: str, reach: float, worst: float):
        unit = "frames" if axis == "time" else "m"
        super().__init__(
            f"{axis} coordinates out of the packable range of the cell grid (±{reach:.6g} {unit}; "
            f"one at {worst:.6g} {unit})"
        )
        self.axis, self.reach, self.worst = axis, reach, worst


def grid_reach(voxel: float, frames_per_cell: int) -> tuple[float, float, float, float]:
    """The largest |x|, |y|, |z| (metres) and frame index that ``pack_keys`` can hold."""
    x, y, z = (float(off) * voxel for off in _OFFSETS[:3])
    return x, y, z, float((1 << _BITS[3]) - 1) * frames_per_cell


def pack_keys(xyz: np.ndarray, frame: np.ndarray, voxel: float, frames_per_cell: int) -> np.ndarray:
    """(N,) int64 packed cell keys of (N, 3) float64 points (sequence frame) and their frame indices;
    ``GridRangeError`` when a point lies beyond the grid's reach.

    The grid is cubic in raw metres whatever the z scale: the reference grids first and scales z in
    the clustering features only (``cells_from_keys``), so nuScenes' z / 4 never merges cells."""
    fr = np.asarray(frame, dtype=np.float64)
    scaled = ((xyz[:, 0], voxel), (xyz[:, 1], voxel), (xyz[:, 2], voxel), (fr, float(frames_per_cell)))
    reach = grid_reach(voxel, frames_per_cell)
    keys = []
    for (v, res), bits, off, name, r in zip(scaled, _BITS, _OFFSETS, ("x", "y", "z", "time"), reach):
        q = np.round(v / res)  # checked as floats: a tiny voxel must not overflow int64 before the check
        if len(q) and (q.min() + off < 0 or q.max() + off >= (1 << bits)):
            raise GridRangeError(name, r, float(v[np.argmax(np.abs(v))]))
        keys.append(q.astype(np.int64) + off)
    kx, ky, kz, kt = keys
    return (((kx << _BITS[1] | ky) << _BITS[2] | kz) << _BITS[3]) | kt


def cells_from_keys(
    keys: np.ndarray,
    xyz: np.ndarray,
    frame: np.ndarray,
    time_scale: float,
    z_scale: float = 1.0,
    origin: np.ndarray | None = None,
) -> Cells:
    """Cells from packed keys; ``xyz`` (N, 3) may be float32 relative to ``origin`` (added back). The
    cell means' z is multiplied by ``z_scale`` after averaging (a clustering feature, not a grid key)."""
    order = np.argsort(keys, kind="stable")  # stable: equal keys keep input order → first point first
    sk = keys[order]
    starts = np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1]]))
    del sk
    first = order[starts]
    count = np.diff(np.append(starts, len(order)))
    point_cell = np.empty(len(order), dtype=np.int64)
    point_cell[order] = np.repeat(np.arange(len(starts)), count)
    del order
    means = np.empty((len(starts), 4), dtype=np.float64)
    for k in range(3):
        means[:, k] = np.bincount(point_cell, weights=xyz[:, k], minlength=len(starts)) / count
        if origin is not None:
            means[:, k] += origin[k]
    if z_scale != 1.0:
        means[:, 2] *= z_scale
    means[:, 3] = np.bincount(point_cell, weights=frame, minlength=len(starts)) / count * time_scale
    return Cells(means.astype(np.float32), first, count, point_cell)


def point_cells(
    xyz: np.ndarray, frame: np.ndarray, time_scale: float, z_scale: float = 1.0, origin: np.ndarray | None = None
) -> Cells:
    """No grid: every point is a cell of its own (full-resolution clustering)."""
    n = len(xyz)
    xyzt = np.empty((n, 4), dtype=np.float64)
    xyzt[:, :3] = xyz
    if origin is not None:
        xyzt[:, :3] += origin
    xyzt[:, 2] *= z_scale
    xyzt[:, 3] = np.asarray(frame, dtype=np.float64) * time_scale
    idx = np.arange(n, dtype=np.int64)
    return Cells(xyzt.astype(np.float32), idx, np.ones(n, dtype=np.int64), idx)


def grid_cells(
    xyz: np.ndarray, frame: np.ndarray, voxel: float, frames_per_cell: int, time_scale: float, z_scale: float = 1.0
) -> Cells:
    """Group (N, 3) float64 points (sequence frame, metres) with (N,) integer frame indices into cells
    (grid on raw coordinates, z of the means × ``z_scale``)."""
    keys = pack_keys(xyz, frame, voxel, frames_per_cell)
    return cells_from_keys(keys, xyz, frame, time_scale, z_scale)


def elliptic_ego_distance(xy: np.ndarray, center_x: float = 0.5, x_scale: float = 0.75) -> np.ndarray:
    """The reference's ego distance in the sensor frame: ‖((x − center_x) · x_scale, y)‖ (metres);
    SemanticKITTI's ellipse is center_x 0.5, x_scale 0.75, nuScenes' circle center_x 0, x_scale 1."""
    return np.hypot((xy[:, 0] - center_x) * x_scale, xy[:, 1])
