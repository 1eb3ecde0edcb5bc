"""Stage ``infer``: a trained model run online over every sequence of the dataset (scan t sees only
scans ≤ t), a sequence in one unit or (``infer.chunk_scans``) in chunks of consecutive scans, each run
after a warm-up (stages/online_labels.py). Writes per unit ``labels.zarr`` in the schema of ``link``
(ragged ``track`` (N,) int32: ground 0, instances ≥ 1, ids stable while a query's centroid does not
jump), so ``eval``, ``export``, ``view`` and ``compare`` read it like the pseudo-labels (a chunked
sequence composed by the reader). The model comes from ``infer.model`` (a folder from ``sft3d export
train``) or, by default, from this store's current ``train`` artifact; its digest is a parameter, so a
new model is a new artifact."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from ..errors import PipelineError
from ..pipeline.stage import Stage, StageContext
from .common import dataset_chunk_units
from .online_labels import LabelsReader, OnlineParams, label_sequence, labels_scan_values, summarize_labels


class InferParams(OnlineParams):
    """Online inference with a trained model (``sft3d infer``)."""

    # where the model is (its digest is what counts, so moving the folder keeps the artifact current)
    UNFINGERPRINTED: ClassVar[tuple[str, ...]] = ("model",)

    model: str = ""  # folder with weights.safetensors + config.json; "": this store's current train artifact
    model_digest: str = ""  # filled in from the model's files: a new model is a new artifact


InferReader = LabelsReader  # per sequence: labels.zarr, as link's (a chunked one composed)


class InferStage(Stage):
    name = "infer"
    upstream = ()
    # 2: a slot that owned no voxel was re-seeded on the next scan (no better, within float rounding:
    # docs/results/notes/train_tiny.md); 3: version 1's rule again (its scores to the bit), the ground slot
    # never re-seeded; 4: ids by linking, masks split into their connected parts (infer.ids)
    code_version = 4
    Params = InferParams
    Reader = InferReader
    description = "a trained model's online instance labels"

    def units(self, ctx: StageContext) -> list[str]:
        return dataset_chunk_units(ctx, ctx.params.chunk_scans)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        from ..train.modelfile import load_model

        p: InferParams = ctx.params
        if not p.model:
            raise PipelineError("no model to run: train one first (sft3d train) or give --model DIR")
        model = load_model(Path(p.model), p.device)  # checks the folder: a damaged one is one line here
        if not p.model_digest:
            raise PipelineError(f"{p.model}: the model changed while it was being read; run again")
        return label_sequence(ctx, p, model, unit, out_dir)

    def summarize(self, ctx, unit_stats):
        return summarize_labels(ctx.artifact, unit_stats)

    def scan_values(self, artifact, units):
        return labels_scan_values(artifact, units)
