"""Stage ``infer``: a trained model run online over every sequence of the dataset (scan t sees only
scans ≤ t). Writes per sequence ``labels.zarr`` in the schema of ``link`` (ragged ``track`` (N,) int32:
ground 0, instances ≥ 1, ids stable while a query's centroid does not jump), so ``eval``, ``export``,
``view`` and ``compare`` read it like the pseudo-labels. The model comes from ``infer.model`` (a folder
from ``sft3d export train``) or, by default, from this store's current ``train`` artifact; its digest
is a parameter, so a new model is a new artifact."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..config import InferParams
from ..errors import PipelineError
from ..io.ragged import RaggedGroup, RaggedWriter
from ..pipeline.stage import Stage, StageContext

LABELS = "labels.zarr"


class InferStage(Stage):
    name = "infer"
    upstream = ()
    code_version = 1
    Params = InferParams
    description = "a trained model's online instance labels"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        import torch

        from ..train.modelfile import load_model
        from ..train.online import segment_sequence

        p: InferParams = ctx.params
        if not p.model or not p.model_digest:
            raise PipelineError("no model to run: train one first (sft3d train) or give --model DIR")
        model = load_model(Path(p.model), p.device)
        seq = ctx.dataset.sequence(unit)
        writer = RaggedWriter(out_dir / LABELS, None, {"track": (np.int32, ())},
                              {"stage": self.name, "sequence": unit, "fingerprint": ctx.artifact.fp})
        scans: list[str] = []
        ids: set[int] = set()

        def stream():  # readable scans in order (bad ones skipped by the dataset's policy)
            for scan, points, _ in seq.iter_scans():
                scans.append(scan)
                yield points, seq.pose(scan)

        t0 = time.perf_counter()
        for labels in segment_sequence(model, stream(), p.jump, torch.device(p.device)):
            ids.update(np.unique(labels[labels > 0]).tolist())
            writer.add(track=labels)
        writer.group.attrs.update({"scans": scans, "skipped": seq.skipped})  # known only now
        writer.close()
        seconds = time.perf_counter() - t0
        return {"n_scans": len(scans), "n_ids": len(ids), "skipped": list(seq.skipped),
                "timing": {"infer_s": round(seconds, 3), "s_per_scan": round(seconds / max(len(scans), 1), 4)}}

    def summarize(self, ctx, unit_stats):
        return {"n_scans": int(sum(s["n_scans"] for s in unit_stats.values())),
                "n_ids": int(sum(s["n_ids"] for s in unit_stats.values()))}

    def scan_values(self, artifact, units):
        for seq_id in units:
            g = RaggedGroup(artifact.unit_dir(seq_id) / LABELS)
            for i, scan in enumerate(g.attrs["scans"]):
                yield seq_id, scan, g.scan("track", i)
