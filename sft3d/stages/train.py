"""Stage ``train``: the online segmenter trained on the pipeline's pseudo-labels (``link``) and, with
PCSS, the ``synth`` stage's synthetic sequences. Stage 1 (single augmented scans) is the ``pretrain``
stage's artifact; this stage continues from its end state with stage 2 (FTS pairs or chains). One
unit, ``model``; torch is imported inside it.

Writes, in the unit ``model/``: ``model/weights.safetensors`` + ``model/config.json`` (the model that
``sft3d export train`` copies), ``metrics.parquet`` (one row per step of both stages: stage, loss
terms, lr, seconds) and ``loss.png``. Checkpoints go to the unit's working folder ``model.work/``
every ``train.checkpoint_every`` steps, so a killed run resumes from the last one; ``gc`` keeps the
working folder of the current configuration.
"""

from __future__ import annotations

from pathlib import Path

from ..pipeline.stage import StageContext
from .training import (
    ModelReader,
    TrainingStage,
    TrainParams,
    inspect_model,
    real_sources,
    run_training,
    synthetic_sources,
    train_config,
    write_model_unit,
)

TrainReader = ModelReader


class TrainStage(TrainingStage):
    name = "train"
    # synth is an input even when PCSS is off (then unused): the graph is static, and synth is cheap
    # (benchmarks/synth.py: docs/results/notes/synthetic.md)
    upstream = ("link", "synth", "pretrain")
    # 2: the "local" decoder style (FPS-seeded queries with centres, locality, carry refresh)
    # 3: stage 2 hands queries over as inference does (re-seeding, ground slot kept); ground static in MWDO
    # 4: ground back to its measured displacement in MWDO (static ground took every point)
    # 5: stage-2 re-seeding only with train.reseed (off: code_version 2's pairs again)
    # 6: train.reseed re-seeds on the scan a slot emptied (inference's rule, infer code_version 3)
    # 7: the mask losses through one softplus and one sigmoid per layer (the same formulas; float
    #    rounding differs), stage 2's scans prepared once (scan cache)
    # 8: config.json records the weights' sha256 (model format 2); the summary's losses per stage;
    #    stage 1 is the pretrain stage's (the same steps: a run equals version 7's to the bit)
    code_version = 8
    Params = TrainParams
    Reader = TrainReader
    description = "the online segmenter, trained on pseudo-labels and synthetic sequences"

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        """Stage 2 from the ``pretrain`` stage's end state, on the pseudo-labels and the synth stage's
        sequences. The model file records the parameters and the retired ones at the value this code
        trains with (``TrainParams.RETIRED``), so that a run writes the same file as before their
        deletion."""
        from ..train.loop import read_checkpoint

        p: TrainParams = ctx.params
        cfg = train_config(p)
        real = real_sources(ctx)
        synth = synthetic_sources(ctx) if p.pcss and p.synthetic_ratio > 0 else []
        start = read_checkpoint(ctx.input("pretrain").state_path(), cfg.device)  # stage 1's end state
        trainer, rows, timing = run_training(ctx, unit, cfg, real, synth, cfg.steps, start)
        return write_model_unit(out_dir, trainer, rows, timing, {**p.RETIRED, **p.model_dump()}, real, synth)

    def inspect_extra(self, artifact, units):
        return inspect_model(artifact, units)
