"""Stage ``retrain``: a second round of self-training (sft3d's, beyond the paper). Stage 2 again, on
the labels the round-1 model gives the training sequences online (``relabel``) in place of the
pseudo-labels (or mixed with their large instances: ``keep_pseudo_points``, ``mixed_targets``); the
synthetic sequences stay the ``synth`` stage's (objects from the pseudo-labels' database); every
training setting is ``train.*``'s. It starts from the shared stage 1 of its seed
(``pretrain``: the comparison with ``train`` is then the teacher alone) or from the round-1 model.

Writes what ``train`` writes, in the unit ``model/``: ``model/`` (weights.safetensors + config.json),
``metrics.parquet`` (stage 1's rows, then this round's stage 2) and ``loss.png``; checkpoints in
``model.work/``."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field

from ..params import StageParams
from ..pipeline.stage import StageContext
from .mixed_targets import mixed_sources
from .training import (
    ModelReader,
    TrainingStage,
    TrainParams,
    inspect_model,
    real_sources,
    train_config,
    train_stage2,
)


class RetrainParams(StageParams):
    """The second round (``sft3d run retrain``); its training settings are ``train.*``'s."""

    # where the round starts: "pretrain", stage 1's end state (weights, optimizer, step), as `train`
    # does; "train", the round-1 model's weights (the optimizer's state of stage 1's end, stage 2's
    # learning-rate schedule again)
    init: Literal["pretrain", "train"] = "pretrain"
    steps: int = Field(0, ge=0, le=10_000_000)  # this round's stage-2 steps; 0: as many as train's stage 2
    # the pseudo-labels' instances with more than this many points in their largest scan are kept over
    # the model's labels where they lie (mixed_targets); 0: the model's labels alone
    keep_pseudo_points: int = Field(0, ge=0, le=10_000_000)

    # added after the first retrain artifacts, at the value that reproduces them
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"keep_pseudo_points": 0}


class RetrainStage(TrainingStage):
    name = "retrain"
    upstream = ("relabel", "synth", "pretrain", "train")
    code_version = 1
    Params = RetrainParams
    Reader = ModelReader
    description = "a second round of training, on the trained model's own labels (relabel)"

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: RetrainParams = ctx.params
        tp: TrainParams = ctx.upstream_params["train"]
        cfg = round_config(tp, ctx.upstream_params["pretrain"].steps, p.steps)
        weights = ctx.input("train").model_dir() if p.init == "train" else None
        params = {**tp.model_dump(), "retrain": p.model_dump()}
        if p.keep_pseudo_points:
            real = mixed_sources(ctx, p.keep_pseudo_points)
        else:
            real = real_sources(ctx, "relabel")
        return train_stage2(ctx, unit, out_dir, tp, cfg, real, weights, params)

    def inspect_extra(self, artifact, units):
        return inspect_model(artifact, units)


def round_config(tp: TrainParams, stage1_steps: int, stage2_steps: int):
    """``train.*``'s configuration with stage 1's ``stage1_steps`` and ``stage2_steps`` after them
    (0: train's own stage 2)."""
    import dataclasses

    cfg = train_config(tp)
    if not stage2_steps:
        return cfg
    total = stage1_steps + stage2_steps
    cfg = dataclasses.replace(cfg, steps=total, stage1_fraction=stage1_steps / total)
    assert cfg.stage1_steps == stage1_steps  # the shared stage 1, whatever the split's rounding
    return cfg
