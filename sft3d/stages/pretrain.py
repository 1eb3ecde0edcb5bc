"""Stage ``pretrain``: training's stage 1 — single augmented scans of the pipeline's pseudo-labels
(``link``) — as an artifact of its own, so that training variants that differ only in stage-2
parameters (PCSS, FTS, DWL's motion and consistency terms, …) share it, as a build shares a library.

Its parameters are derived from ``train.*`` (``PretrainParams.derive``): exactly what stage 1 reads,
so its fingerprint changes with those and with nothing else. One unit, ``model``: ``state.pt`` (the
weights, the optimizer, the metric rows, the step and torch's RNG at the end of stage 1, in the
checkpoint format: a digest header, JSON and safetensors; no pickle) and ``metrics.parquet``. Checkpoints go to
``model.work/`` as for ``train``; ``train`` continues from ``state.pt`` exactly as one uninterrupted
run over both stages would.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from ..io.tables import TRAIN_METRICS_SCHEMA, write_table
from ..params import StageParams
from ..pipeline.stage import StageContext
from .training import (
    METRICS_TABLE,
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


class PretrainParams(StageParams):
    """What stage 1 reads of ``train.*`` (set them there: ``--set train.lr=…``). ``steps`` is stage 1's
    share of ``train.steps`` (``round(steps × stage1_fraction)``); ``mwdo`` and ``beta`` shape the
    instance weights even on single scans (uniform, but 1 against 1/K). Bounds: ``train.*``'s."""

    derived_from: ClassVar[str] = "train"
    # added after models were trained: at this value the earlier runs' fingerprints stay theirs
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"backbone": "preset"}

    preset: Literal["tiny", "paper"] = "tiny"
    decoder: Literal["preset", "unit", "local"] = "preset"
    backbone: Literal["preset", "tiny", "tiny-deep", "paper"] = "preset"
    steps: int = Field(300, ge=0, le=10_000_000)
    batch_single: int = Field(0, ge=0, le=256)
    lr: float = Field(0.0, ge=0, le=1)
    weight_decay: float = Field(1e-2, ge=0, le=1)
    cls: bool = True
    mwdo: bool = True
    alpha: float = Field(0.6, ge=0, le=1)
    eps: float = Field(0.1, ge=0, le=1)
    beta: float = Field(0.2, ge=1e-6, le=100)  # m², added to every squared displacement (MWDO); ≥ 1 mm²
    min_voxels: int = Field(20, ge=0, le=10_000_000)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    checkpoint_every: int = Field(100, ge=1, le=10_000_000)
    device: str = "cpu"

    @classmethod
    def derive(cls, train: TrainParams) -> PretrainParams:
        own = {k: getattr(train, k) for k in cls.model_fields if k != "steps"}
        return cls(steps=int(round(train.steps * train.stage1_fraction)), **own)

    def as_train_params(self) -> TrainParams:
        """The ``train.*`` values that make a run of exactly stage 1 (every stage-2 parameter at its
        default, which stage 1 never reads)."""
        return TrainParams(
            **{k: getattr(self, k) for k in type(self).model_fields if k != "steps"},
            steps=max(self.steps, 1),
            stage1_fraction=1.0 if self.steps else 0.0,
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

        p: PretrainParams = ctx.params
        trainer, rows, timing = run_training(
            ctx, unit, train_config(p.as_train_params()), real_sources(ctx), [], p.steps
        )
        write_checkpoint(out_dir / STATE, trainer.state())
        write_table(out_dir / METRICS_TABLE, rows, TRAIN_METRICS_SCHEMA)
        loss = np.asarray(rows["loss"], dtype=np.float64)
        return {"steps": len(loss), "loss_by_stage": loss_by_stage(loss, np.asarray(rows["stage"])), "timing": timing}
