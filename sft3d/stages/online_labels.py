"""A trained model run online for ``infer``: the online parameters, the writing of one sequence's
labels in the schema of ``link`` (``labels.zarr``: ragged ``track`` (N,) int32, ground 0, instances
≥ 1, over the scans in attrs ``scans``) and the reader of those labels."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from ..io.ragged import RaggedGroup, RaggedWriter
from ..params import StageParams
from ..pipeline.stage import Reader, StageContext

LABELS = "labels.zarr"


class OnlineParams(StageParams):
    """How a trained model is run over a sequence, scan t seeing only scans ≤ t.

    Bounds: distances within 1 km of the sensor (split distances within 100 m, cells from 1 cm),
    memories within a sequence's scans (≤ 100,000)."""

    # added after artifacts were made, at the value that changes nothing: earlier artifacts stay current
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"merge": 0.0, "link_join": 0.0, "link_join_cell": 0.5}

    jump: float = Field(10.0, gt=0, le=1000)  # metres: a query whose centroid moves further between scans gets a new id
    # "chain": scan t's output queries feed scan t+1 over the whole sequence (the paper's rule);
    # "hop": scan t+1 gets scan t's queries decoded from the learned ones (what training shows)
    carry: Literal["chain", "hop"] = "chain"
    # FPS-seeded models: a query slot (not ground's) that owns no voxel of a scan starts over, for the next
    # scan, on its coarse voxels farthest from the other queries (objects entering get queries), new id
    reseed: bool = True
    # "link" (sft3d's): each scan's segments linked to earlier ones, first by BEV hull IoU with the previous
    # scan's (as "++" links windows), then by centroid distance, the query's own id as fallback; "query": a
    # query keeps its id while its centroid does not jump (the paper's rule; split and link_* then unused).
    # (the two rules' scores: docs/results/notes/train_tiny.md)
    ids: Literal["query", "link"] = "link"
    link_iou: float = Field(0.3, gt=0, lt=1)  # the least BEV hull IoU that links two segments
    link_radius: float = Field(1.0, ge=0, le=1000)  # metres: then centroids closer than this link (0: hulls only)
    link_memory: int = Field(5, ge=0, le=100_000)  # scans an id may be missing and still be linked by its centroid
    # metres, > 0: a query's voxels split into the parts connected within this distance; the heaviest
    # keeps the query, each other is a segment of its own (0: one segment per query)
    split: float = Field(1.0, ge=0, le=100)
    # > 0, ids "link" only (like split): two queries whose masks each claim (logit > 0) at least this share
    # of the other's segment are one segment, the lower-numbered query's (0: off; labels only, the queries
    # carried are unchanged). The default's record: docs/results/dev/merge/merge.md
    merge: float = Field(0.7, ge=0, le=1)
    # > 0, ids "link" only: segments with at least this share of their points on the BEV cells
    # (link_join_cell) of one id of the previous scan are one segment (a large object's parts, won by several queries,
    # lie on the one id it had); 0: off. The default's record: docs/results/dev/link_join/link_join.md
    link_join: float = Field(0.3, ge=0, le=1)
    link_join_cell: float = Field(0.5, ge=0.01, le=100)  # metres: the BEV cells of link_join
    device: str = "cpu"


class LabelsReader(Reader):
    """Per sequence: ``labels.zarr`` (``track`` (N,) int32 over the scans in attrs ``scans``), as ``link``."""

    def labels(self, seq_id: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(seq_id) / LABELS)


def label_sequence(ctx: StageContext, p: OnlineParams, model: Any, seq_id: str, out_dir: Path) -> dict:
    """Run ``model`` (an ``OnlineSegmenter``) online over sequence ``seq_id`` of the context's dataset
    and write its labels to ``out_dir/labels.zarr``; the unit's stats (scans, ids, skipped, timing)."""
    from ..train import cpu_kernels
    from ..train.online import segment_sequence

    seq = ctx.dataset.sequence(seq_id)
    writer = RaggedWriter(
        out_dir / LABELS,
        None,
        {"track": (np.int32, ())},
        {"stage": ctx.stage, "sequence": seq_id, "fingerprint": ctx.artifact.fp},
    )
    scans: list[str] = []
    ids: set[int] = set()

    def stream():  # readable scans in order (bad ones skipped by the dataset's policy)
        for scan, points, _ in seq.iter_scans():
            scans.append(scan)
            yield points, seq.pose(scan)

    t0 = time.perf_counter()
    for labels in segment_sequence(
        model,
        stream(),
        p.jump,
        p.device,
        p.carry,
        p.reseed,
        p.ids,
        p.link_iou,
        p.link_radius,
        p.link_memory,
        p.split,
        p.merge,
        p.link_join,
        p.link_join_cell,
    ):
        ids.update(np.unique(labels[labels > 0]).tolist())
        writer.add(track=labels)
    writer.group.attrs.update({"scans": scans, "skipped": seq.skipped})  # known only now
    writer.close()
    seconds = time.perf_counter() - t0
    return {
        "n_scans": len(scans),
        "n_ids": len(ids),
        "skipped": list(seq.skipped),
        "timing": {
            "infer_s": round(seconds, 3),
            "s_per_scan": round(seconds / max(len(scans), 1), 4),
            "cpu_kernels": cpu_kernels.active(p.device),
        },
    }


def summarize_labels(unit_stats: dict[str, dict]) -> dict:
    return {
        "n_scans": int(sum(s["n_scans"] for s in unit_stats.values())),
        "n_ids": int(sum(s["n_ids"] for s in unit_stats.values())),
    }


def labels_scan_values(artifact, units):
    """(sequence, scan, (N,) int32 track) of every scan, for ``eval``, ``export`` and ``view``."""
    for seq_id in units:
        g = LabelsReader(artifact).labels(seq_id)
        for i, scan in enumerate(g.attrs["scans"]):
            yield seq_id, scan, g.scan("track", i)
