"""Segment label bookkeeping: renumbering by size and dropping small segments."""

from __future__ import annotations

import numpy as np


def order_by_size(labels: np.ndarray, min_points: int) -> np.ndarray:
    """Renumber segments 1..K by descending point count (ties: lower old id first); segments with
    fewer than ``min_points`` points become −1. Ground (0) and noise (−1) are kept as they are.

    labels: (N,) int, 0 ground, −1 noise, > 0 segments (any ids).
    """
    labels = np.asarray(labels)
    out = labels.astype(np.int32, copy=True)
    seg = labels > 0
    if not seg.any():
        return out
    counts_all = np.bincount(labels[seg])  # ids are small: O(N), no sort over points
    ids = np.flatnonzero(counts_all)
    counts = counts_all[ids]
    rank = np.lexsort((ids, -counts))  # biggest first, then by id
    new_of_rank = np.arange(1, len(ids) + 1, dtype=np.int32)
    lut = np.full(len(counts_all), -1, dtype=np.int32)
    lut[ids[rank]] = np.where(counts[rank] >= min_points, new_of_rank, -1)
    out[seg] = lut[labels[seg]]
    return out


def keep_largest(labels: np.ndarray, n: int) -> np.ndarray:
    """Only the ``n`` largest clusters (by cells) stay; the others become noise (ties: lower id first)."""
    if labels.max(initial=-1) < 0:
        return labels
    counts = np.bincount(labels[labels >= 0])
    order = np.lexsort((np.arange(len(counts)), -counts))
    keep = np.zeros(len(counts), dtype=bool)
    keep[order[:n]] = True
    return np.where((labels >= 0) & keep[np.maximum(labels, 0)], labels, -1)


def window_labels(cell_labels: np.ndarray, cell_ego: np.ndarray, point_cell: np.ndarray, min_points: int) -> np.ndarray:
    """Per-point window labels from per-cell cluster labels (−1 noise, 0..K−1).

    Ego cells become noise after clustering (the reference clusters them, then drops them); points
    in ground cells (point_cell −1) are ground (0); segments are renumbered by size.
    """
    seg = np.where(cell_ego, -1, np.where(cell_labels >= 0, cell_labels + 1, -1)).astype(np.int64)
    per_point = np.where(point_cell < 0, 0, seg[np.maximum(point_cell, 0)])
    return order_by_size(per_point, min_points)


SEGMENT_COLUMNS = ("sequence", "window", "segment", "n_points", "n_scans", "first_scan", "last_scan")


def segment_rows(seq_id: str, window: int, seg: np.ndarray, offsets: np.ndarray, scans: list[str]) -> dict[str, list]:
    """Columns of the segments table (``SEGMENT_COLUMNS``) from per-point labels of one window."""
    rows: dict[str, list] = {name: [] for name in SEGMENT_COLUMNS}
    if not (seg > 0).any():
        return rows
    n_scan_total = len(offsets) - 1
    scan_of_point = np.repeat(np.arange(n_scan_total), np.diff(offsets))
    m = seg > 0
    counts_all = np.bincount(seg[m])
    ids = np.flatnonzero(counts_all)
    counts = counts_all[ids]
    # (segment, scan) pairs present, through one packed integer per point
    present = np.unique(seg[m].astype(np.int64) * n_scan_total + scan_of_point[m])
    p_seg, p_scan = present // n_scan_total, present % n_scan_total
    first = np.full(ids.max() + 1, np.iinfo(np.int64).max)
    last = np.full(ids.max() + 1, -1)
    np.minimum.at(first, p_seg, p_scan)
    np.maximum.at(last, p_seg, p_scan)
    n_scans = np.bincount(p_seg, minlength=ids.max() + 1)
    for sid, c in zip(ids.tolist(), counts.tolist()):
        rows["sequence"].append(seq_id)
        rows["window"].append(window)
        rows["segment"].append(sid)
        rows["n_points"].append(c)
        rows["n_scans"].append(int(n_scans[sid]))
        rows["first_scan"].append(scans[int(first[sid])])
        rows["last_scan"].append(scans[int(last[sid])])
    return rows
