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
