"""Helpers the LiDAR stages share: reading the ground artifact, window units, transforms."""

from __future__ import annotations

import numpy as np

from ..io.ragged import RaggedGroup
from ..ops.frames import to_frame  # noqa: F401  (re-exported for the stages)
from ..ops.windows import window_bounds
from ..pipeline.stage import StageContext


def ground_group(ctx: StageContext, seq_id: str) -> RaggedGroup:
    return ctx.input("ground").group(seq_id)


def sequence_scans(ctx: StageContext, seq_id: str) -> list[str]:
    """The scans of a sequence that the ground stage kept (all usable scans before it has run)."""
    ground = ctx.input("ground")
    if ground.has_unit(seq_id):
        return ground.scans(seq_id)
    return list(ctx.dataset.sequence(seq_id).scan_ids)


def window_unit(seq_id: str, k: int) -> str:
    """The unit name of window k of a sequence, e.g. 00/w0003."""
    return f"{seq_id}/w{k:04d}"


def window_units(ctx: StageContext, window: int, stride: int) -> list[str]:
    units = []
    for seq_id in ctx.dataset.sequence_ids:
        n = len(sequence_scans(ctx, seq_id))
        units += [window_unit(seq_id, k) for k in range(len(window_bounds(n, window, stride)))]
    return units


def parse_window_unit(unit: str) -> tuple[str, int]:
    seq_id, w = unit.split("/")
    return seq_id, int(w[1:])


def size_histogram(values: np.ndarray, edges: tuple) -> dict[str, list]:
    """Counts per bin [e_i, e_i+1) (last bin open), as columns for inspect's tables."""
    bounds = list(edges) + [np.inf]
    labels = [
        (f"{int(a)}" if b - 1 == a else f"{int(a)}–{int(b) - 1}") if np.isfinite(b) else f"≥ {int(a)}"
        for a, b in zip(bounds[:-1], bounds[1:])
    ]
    counts = [int(((values >= a) & (values < b)).sum()) for a, b in zip(bounds[:-1], bounds[1:])]
    if len(values) and values.min() < edges[0]:
        labels.insert(0, f"< {int(edges[0])}")
        counts.insert(0, int((values < edges[0]).sum()))
    return {"bin": labels, "count": counts}
