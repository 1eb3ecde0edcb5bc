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
    ids, inv, counts = np.unique(labels[seg], return_inverse=True, return_counts=True)
    rank = np.lexsort((ids, -counts))  # biggest first, then by id
    new_id = np.empty(len(ids), dtype=np.int32)
    new_id[rank] = np.arange(1, len(ids) + 1, dtype=np.int32)
    new_id[counts < min_points] = -1
    out[seg] = new_id[inv]
    return out
