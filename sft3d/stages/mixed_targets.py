"""The second round's targets mixed from two teachers: the pseudo-labels' large instances kept over the
model's own labels (``retrain.keep_pseudo_points``).

The round-1 model beats its pseudo-labels on the small instances and loses on the large ones, which it
cuts into parts (docs/results/self_training.md): so a round may take the pseudo-labels where they are
the better teacher. An instance is kept whole or not at all — by its largest scan in the sequence, not
scan by scan, so that one object never changes teacher (and id) from one scan to the next."""

from __future__ import annotations

import functools

import numpy as np

from ..pipeline.stage import StageContext
from .training import SequenceSource, real_sources


def kept_instances(pseudo_scans: list[np.ndarray], min_points: int) -> np.ndarray:
    """Which pseudo-label ids to keep: ``(max_id + 1,) bool``, True for an instance (id > 0) with more
    than ``min_points`` points in at least one scan of ``pseudo_scans`` (each (N,) int, sequence-long
    ids; 0 ground, −1 noise)."""
    top = max((int(t.max()) for t in pseudo_scans if len(t)), default=0)
    largest = np.zeros(max(top, 0) + 1, np.int64)
    for t in pseudo_scans:
        ids = t[t > 0].astype(np.int64)
        if len(ids):
            np.maximum(largest, np.bincount(ids, minlength=len(largest)), out=largest)
    kept = largest > min_points
    kept[0] = False
    return kept


def mixed_targets(pseudo: np.ndarray, model: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """One scan's targets: (N,) int64 — the pseudo-label id on the points of a kept instance, else the
    model's id shifted past every pseudo-label id (``len(kept)`` added; so the two never share an id),
    else 0 (no instance). ``pseudo``, ``model``: (N,) int ids of the same points (> 0 an instance)."""
    pseudo = pseudo.astype(np.int64)
    model = model.astype(np.int64)
    if pseudo.shape != model.shape:
        raise ValueError(f"{len(pseudo)} pseudo-labels against {len(model)} model labels for one scan")
    on_kept = (pseudo > 0) & kept[np.clip(pseudo, 0, len(kept) - 1)]
    return np.where(on_kept, pseudo, np.where(model > 0, model + len(kept), 0))


def _scan_targets(pseudo, model, kept: np.ndarray, i: int) -> np.ndarray:
    return mixed_targets(pseudo.scan("track", i), model.scan("track", i), kept)


def mixed_sources(ctx: StageContext, min_points: int, model_stage: str = "relabel") -> list[SequenceSource]:
    """One source per sequence, as ``training.real_sources`` of ``model_stage``, with ``mixed_targets``
    of link's pseudo-labels and ``model_stage``'s labels (the same scans, checked)."""
    pseudo_labels = ctx.input("link")

    def targets_of(seq_id: str, model) -> functools.partial:
        pseudo = pseudo_labels.labels(seq_id)
        if list(model.attrs["scans"]) != list(pseudo.attrs["scans"]):
            raise ValueError(f"sequence {seq_id}: {model_stage}'s labels are not over link's scans")
        kept = kept_instances(pseudo.split("track"), min_points)
        return functools.partial(_scan_targets, pseudo, model, kept)

    return real_sources(ctx, model_stage, targets_of)
