"""UNIT's pseudo-label layout (valeoai/UNIT, ``assets/segments_gridsample``): per window, ids 1..K
numbered by size, and which window's file each scan of a sequence gets."""

from __future__ import annotations

import numpy as np

from .windows import nearest_window, window_bounds


def renumber_window(values: np.ndarray) -> tuple[np.ndarray, int]:
    """The ids of one window's points renumbered 1..K by decreasing point count (ties: the lower
    id first), one-to-one; ground (0) and noise (< 0, written −1) stay. Returns (ids as int64, K).

    values: (N,) int, sequence-long ids (any positive values) over the scans of one window.
    """
    values = np.asarray(values).astype(np.int64, copy=False)
    out = np.where(values < 0, -1, values)
    seg = values > 0
    if not seg.any():
        return out, 0
    ids, inverse, counts = np.unique(values[seg], return_inverse=True, return_counts=True)
    order = np.lexsort((ids, -counts))  # biggest first, then by id
    new = np.empty(len(ids), dtype=np.int64)
    new[order] = np.arange(1, len(ids) + 1)
    out[seg] = new[inverse.reshape(-1)]
    return out, len(ids)


def scan_windows(n_scans: int, window: int, stride: int) -> list[int]:
    """For each scan of a sequence, the window (index within the sequence) whose file it gets: the
    one window holding it when windows do not overlap, else the one whose centre is nearest (ties:
    the earlier), as the link stage takes its ids."""
    bounds = window_bounds(n_scans, window, stride)
    return [nearest_window(bounds, s) for s in range(n_scans)]
