"""Sequence-long ids from the ids of a sequence's chunks, each labelled by its own online run.

A chunk's run starts on warm-up scans before the chunk (written for the last few only: the shared
scans), numbering its ids 1, 2, … in the order it gives them out, as a tracker does: the ids given out
during the warm-up are 1..``born``, the chunk's own scans add ``born`` + 1..``n_local``. Composing
chunk k after chunk k − 1 (whose ids are already sequence-long):

- an id of the warm-up is the earlier id it covers on the shared scans: the two runs labelled the same
  points there, and an id pair whose point IoU exceeds 0.5 is the other's only such partner (more than
  half of each one's points are the other's), so the matches are one to one without an assignment
  problem; the latest shared scan is tried first, then earlier ones for what is still unmatched (an
  object missing on the last scan);
- every other id gets a fresh one, above every id an earlier chunk used: those born in the chunk in
  their order (so that a chunk that continues the earlier numbering keeps it), then the unmatched ids
  of the warm-up that the chunk's own scans hold.

Label values: 0 ground (never an id), ids ≥ 1."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MATCH_IOU = 0.5  # above 0.5 each id has at most one partner


def overlap_matches(
    prev: np.ndarray, local: np.ndarray, prev_free: np.ndarray, local_free: np.ndarray
) -> dict[int, int]:
    """``{local id: prev id}`` for the pairs of ids whose point IoU over one scan exceeds :data:`MATCH_IOU`.

    ``prev``, ``local``: (N,) int labels of the same N points by two runs; only ids in ``local_free``
    and ``prev_free`` (sorted int arrays) take part (0 never does)."""
    a = np.isin(local, local_free) & (local > 0)
    b = np.isin(prev, prev_free) & (prev > 0)
    both = a & b
    if not both.any():
        return {}
    loc_ids, loc_n = np.unique(local[a], return_counts=True)
    prev_ids, prev_n = np.unique(prev[b], return_counts=True)
    pairs, n = np.unique(np.stack([local[both], prev[both]], 1).astype(np.int64), axis=0, return_counts=True)
    size_l = loc_n[np.searchsorted(loc_ids, pairs[:, 0])]
    size_p = prev_n[np.searchsorted(prev_ids, pairs[:, 1])]
    iou = n / (size_l + size_p - n)
    keep = iou > MATCH_IOU
    return {int(x): int(y) for x, y in pairs[keep]}


def chunk_id_map(
    shared_prev: Sequence[np.ndarray],
    shared_local: Sequence[np.ndarray],
    born: int,
    n_local: int,
    kept: np.ndarray,
    first_fresh: int,
) -> tuple[np.ndarray, int]:
    """(``n_local`` + 1,) int32: each local id of a chunk → its sequence-long id (0 → 0), and the first
    id still free after it.

    ``shared_prev`` / ``shared_local``: the shared scans, oldest first, each (N_s,) int labels of the
    same points, by the chunks before (sequence-long ids) and by this chunk's warm-up (local ids).
    ``born``: the largest local id given out during the warm-up; ``n_local``: the largest local id of
    the chunk (≥ ``born``); ``kept``: the warm-up's ids (≤ ``born``) on the chunk's own scans;
    ``first_fresh``: the first id no earlier chunk used. Local ids neither matched nor on the chunk's
    own scans map to 0 (no written scan holds them)."""
    if not 0 <= born <= n_local:
        raise ValueError(f"need 0 <= born ({born}) <= n_local ({n_local})")
    lut = np.zeros(n_local + 1, dtype=np.int32)
    matched: dict[int, int] = {}
    for prev, local in zip(reversed(shared_prev), reversed(shared_local)):
        if len(prev) != len(local):
            raise ValueError(f"a shared scan has {len(prev)} points in one chunk and {len(local)} in the next")
        free_local = np.setdiff1d(np.arange(1, born + 1), np.fromiter(matched, np.int64, len(matched)))
        free_prev = np.setdiff1d(np.unique(prev[prev > 0]), np.fromiter(matched.values(), np.int64, len(matched)))
        matched.update(overlap_matches(prev, local, free_prev, free_local))
    for loc, glob in matched.items():
        lut[loc] = glob
    n_born = n_local - born
    lut[born + 1 :] = first_fresh + np.arange(n_born, dtype=np.int32)
    unmatched = np.setdiff1d(np.asarray(kept, dtype=np.int64), np.fromiter(matched, np.int64, len(matched)))
    lut[unmatched] = first_fresh + n_born + np.arange(len(unmatched), dtype=np.int32)
    return lut, first_fresh + n_born + len(unmatched)
