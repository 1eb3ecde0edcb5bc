"""Stage ``relabel``: the ``train`` stage's model run online over the training sequences themselves
(scan t sees only scans ≤ t), its labels the targets of a second round of training (``retrain``;
sft3d's, beyond the paper). Writes per sequence ``labels.zarr`` in the schema of ``link`` (ragged
``track`` (N,) int32: ground 0, instances ≥ 1), so ``eval --pred-stage relabel`` scores the teacher
on the training sequences beside its pseudo-labels, and ``export`` and ``view`` read it too."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from ..pipeline.stage import Stage, StageContext
from .online_labels import LabelsReader, OnlineParams, label_sequence, labels_scan_values, summarize_labels


class RelabelParams(OnlineParams):
    """How the round-1 model labels the training sequences: the same online rules as ``infer.*``, set
    apart (``relabel.*``) so that scoring with another id rule never changes the labels trained on."""

    # a new stage, every value fingerprinted but those added after its artifacts were made
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"split_grow": 0.0, "split_grow_max": 0.0}


class RelabelStage(Stage):
    name = "relabel"
    upstream = ("train",)
    code_version = 1
    Params = RelabelParams
    Reader = LabelsReader
    description = "the trained model's online labels of the training sequences (self-training's targets)"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        from ..train.modelfile import load_model

        p: RelabelParams = ctx.params
        model = load_model(ctx.input("train").model_dir(), p.device)
        return label_sequence(ctx, p, model, unit, out_dir)

    def summarize(self, ctx, unit_stats):
        return summarize_labels(unit_stats)

    def scan_values(self, artifact, units):
        return labels_scan_values(artifact, units)
