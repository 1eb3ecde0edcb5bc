"""Line-of-sight consistency between a scan's own points and points pasted into it: per sensor ray
(a cell of a range image), whatever lies behind the nearest surface of the other set is hidden."""

from __future__ import annotations

import numpy as np

AZIMUTH_STEPS = 2048  # ≈ 0.18°, a little finer than a 64-beam sensor's azimuth spacing
ELEVATION_STEP_DEG = 0.4  # the HDL-64E's vertical spacing is 0.33–0.5°


def ray_cells(
    xyz: np.ndarray, azimuth_steps: int = AZIMUTH_STEPS, elevation_step_deg: float = ELEVATION_STEP_DEG
) -> np.ndarray:
    """(N,) int64 range-image cell of each (N, 3) sensor-frame point."""
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    col = np.floor((az + np.pi) / (2 * np.pi) * azimuth_steps).astype(np.int64) % azimuth_steps
    row = np.floor((el + 90.0) / elevation_step_deg).astype(np.int64)
    return row * azimuth_steps + col


def occlusion_masks(
    base_xyz: np.ndarray,
    pasted_xyz: np.ndarray,
    margin: float = 0.25,
    azimuth_steps: int = AZIMUTH_STEPS,
    elevation_step_deg: float = ELEVATION_STEP_DEG,
) -> tuple[np.ndarray, np.ndarray]:
    """(keep_base, keep_pasted): a point is hidden when the other set has a point in its ray cell more
    than ``margin`` metres nearer (the margin keeps a surface from hiding itself)."""
    if len(pasted_xyz) == 0 or len(base_xyz) == 0:
        return np.ones(len(base_xyz), bool), np.ones(len(pasted_xyz), bool)
    cb = ray_cells(base_xyz, azimuth_steps, elevation_step_deg)
    cp = ray_cells(pasted_xyz, azimuth_steps, elevation_step_deg)
    rb = np.linalg.norm(base_xyz, axis=1)
    rp = np.linalg.norm(pasted_xyz, axis=1)
    cells, inv = np.unique(np.concatenate([cb, cp]), return_inverse=True)
    nearest_pasted = np.full(len(cells), np.inf)
    nearest_base = np.full(len(cells), np.inf)
    np.minimum.at(nearest_base, inv[: len(cb)], rb)
    np.minimum.at(nearest_pasted, inv[len(cb) :], rp)
    keep_base = rb <= nearest_pasted[inv[: len(cb)]] + margin
    keep_pasted = rp <= nearest_base[inv[len(cb) :]] + margin
    return keep_base, keep_pasted


def visible(
    xyz: np.ndarray,
    group: np.ndarray,
    margin: float = 0.25,
    azimuth_steps: int = AZIMUTH_STEPS,
    elevation_step_deg: float = ELEVATION_STEP_DEG,
) -> np.ndarray:
    """(N,) bool: a point stays unless a point of another group lies in its ray cell more than
    ``margin`` metres nearer. Group 0 is the base scan, 1.. the pasted objects, so pasted objects hide
    base points and each other, and base geometry hides pasted points; a group never hides itself."""
    n = len(xyz)
    if n == 0:
        return np.ones(0, bool)
    cell = ray_cells(xyz, azimuth_steps, elevation_step_deg)
    r = np.linalg.norm(xyz, axis=1)
    order = np.lexsort((r, cell))
    c, g, rr = cell[order], group[order], r[order]
    start = np.flatnonzero(np.concatenate([[True], c[1:] != c[:-1]]))
    run = np.repeat(np.arange(len(start)), np.diff(np.append(start, n)))
    # nearest point of each cell, and the nearest one of a different group than that
    g1, r1 = g[start], rr[start]
    other = g != g1[run]
    r2 = np.full(len(start), np.inf)
    np.minimum.at(r2, run[other], rr[other])
    nearest_other = np.where(g == g1[run], r2[run], r1[run])
    keep = np.empty(n, bool)
    keep[order] = rr <= nearest_other + margin
    return keep
