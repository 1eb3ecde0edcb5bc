"""Stage ``pretrain``: training's stage 1 — single augmented scans of the pipeline's pseudo-labels
(``link``) — as an artifact of its own, so that training variants that differ only in stage-2
parameters (PCSS, FTS, DWL's motion and consistency terms, …) share it, as a build shares a library.

Its parameters are derived from ``train.*`` (``PretrainParams.derive``): exactly the fields stage 1
reads (``STAGE1_FIELDS``, from the lists in ``training`` that sort every ``train.*`` field by the
stage that reads it), so its fingerprint changes with those and with nothing else. One unit,
``model``: ``state.pt`` (the weights, the optimizer, the metric rows, the step and torch's RNG at the
end of stage 1, in the checkpoint format: a digest header, JSON and safetensors; no pickle) and
``metrics.parquet``. Checkpoints go to ``model.work/`` as for ``train``; ``train`` continues from
``state.pt`` exactly as one uninterrupted run over both stages would.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, create_model
from pydantic.fields import FieldInfo

from ..io.tables import TRAIN_METRICS_SCHEMA, write_table
from ..params import StageParams
from ..pipeline.stage import StageContext
from .training import (
    BOTH_STAGES,
    METRICS_TABLE,
    STAGE1_ONLY,
    STEP_SPLIT,
    UNIT,
    TrainingReader,
    TrainingStage,
    TrainParams,
    loss_by_stage,
    real_sources,
    run_training,
    train_config,
)

STATE = "state.pt"


# The ``train.*`` fields stage 1 reads, copied as they are (``STAGE1_ONLY`` and ``BOTH_STAGES``, in
# ``TrainParams``' order, but the step split, which stage 1 reads as its own ``steps``)
STAGE1_FIELDS: tuple[str, ...] = tuple(
    name for name in TrainParams.model_fields if name in STAGE1_ONLY + BOTH_STAGES and name not in STEP_SPLIT
)


class PretrainBase(StageParams):
    """What stage 1 reads of ``train.*`` (set them there: ``--set train.lr=…``): each field is
    ``train``'s, with its type, default and bounds (``STAGE1_ONLY`` and ``BOTH_STAGES`` in
    sft3d/stages/training.py list them); ``steps`` is stage 1's share of ``train.steps``
    (``round(steps × stage1_fraction)``)."""

    derived_from: ClassVar[str] = "train"
    # train's, for the fields that are stage 1's: at these values the earlier runs' fingerprints stay theirs
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {
        k: v for k, v in TrainParams.NEUTRAL_DEFAULTS.items() if k in STAGE1_FIELDS
    }

    steps: int = Field(300, ge=0, le=10_000_000, description="`round(train.steps × train.stage1_fraction)`")

    @classmethod
    def derive(cls, train: TrainParams) -> PretrainBase:
        return cls(
            steps=int(round(train.steps * train.stage1_fraction)), **{k: getattr(train, k) for k in STAGE1_FIELDS}
        )

    def as_train_params(self) -> TrainParams:
        """The ``train.*`` values that make a run of exactly stage 1 (every stage-2 parameter at its
        default, which stage 1 never reads)."""
        return TrainParams(
            **{k: getattr(self, k) for k in STAGE1_FIELDS},
            steps=max(self.steps, 1),
            stage1_fraction=1.0 if self.steps else 0.0,
        )


def _as_in_train(name: str) -> FieldInfo:
    info = copy.copy(TrainParams.model_fields[name])  # type, default and bounds
    info.description = f"`train.{name}`"
    return info


# the pretrain stage's parameters: ``PretrainBase`` and a copy of each of ``STAGE1_FIELDS``
PretrainParams: type[PretrainBase] = create_model(  # type: ignore[call-overload]
    "PretrainParams",
    __base__=PretrainBase,
    __module__=__name__,
    __doc__=PretrainBase.__doc__,
    **{name: (TrainParams.model_fields[name].annotation, _as_in_train(name)) for name in STAGE1_FIELDS},
)


class PretrainReader(TrainingReader):
    """``model/state.pt`` (stage 1's end state) and ``model/metrics.parquet`` (one row per step)."""

    def state_path(self) -> Path:
        return self.unit_dir(UNIT) / STATE


class PretrainStage(TrainingStage):
    name = "pretrain"
    upstream = ("link",)
    code_version = 1
    Params = PretrainParams
    Reader = PretrainReader
    description = "training's stage 1 (single augmented scans), shared by every stage-2 variant"

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        from ..train.loop import write_checkpoint

        p: PretrainBase = ctx.params
        trainer, rows, timing = run_training(
            ctx, unit, train_config(p.as_train_params()), real_sources(ctx), [], p.steps
        )
        write_checkpoint(out_dir / STATE, trainer.state())
        write_table(out_dir / METRICS_TABLE, rows, TRAIN_METRICS_SCHEMA)
        loss = np.asarray(rows["loss"], dtype=np.float64)
        return {"steps": len(loss), "loss_by_stage": loss_by_stage(loss, np.asarray(rows["stage"])), "timing": timing}
