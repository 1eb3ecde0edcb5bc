"""``sft3d train``, ``sft3d infer`` and ``sft3d export train``: run the stage, say what
came out."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..errors import ConfigError, PipelineError
from ..pipeline import ExecutorSpec, Pipeline
from ..pipeline.progress import Progress
from ..stages.training import UNIT as TRAIN_UNIT
from .common import require_complete
from .export_dir import writing_into
from .last import Chosen, record_last, with_last
from .project import Options, open_pipeline, resolve_run


def train(opts: Options, progress: Progress, spec: ExecutorSpec = ExecutorSpec()) -> dict:
    """Run ``train`` (and whatever it needs: pseudo-labels, synthetic sequences); its summary, once
    the model it reports is checked byte for byte against what was written."""
    run = resolve_run(opts)
    pipe = open_pipeline(run)
    check_can_train(pipe)
    pipe.run("train", spec, None, progress)
    art = pipe.artifact("train")
    art.check_unit(TRAIN_UNIT)
    record_last(run, tuple(pipe.closure("train")))
    summary = dict(art.manifest()["summary"])
    summary["model"] = str(pipe.reader("train").model_dir())
    summary["artifact"] = str(art.path)
    return summary


def check_can_train(pipe: Pipeline) -> None:
    """What would fail only after the upstream stages (or stage 1) ran, checked before anything runs:
    the device, and scans enough for stage 2's pairs."""
    p = pipe.params["train"]
    check_device(p.device, "train.device")
    if p.steps > pipe.params["pretrain"].steps:  # stage 2 has steps
        dataset = pipe.dataset.open()
        lengths = {s: len(dataset.sequence(s).scan_ids) for s in dataset.sequence_ids}
        if max(lengths.values(), default=0) < 2:
            raise ConfigError(
                f"{pipe.dataset.identity.get('root')}: every sequence has fewer than 2 scans "
                f"({', '.join(f'{s}: {n}' for s, n in lengths.items())}); stage 2 trains on pairs of scans "
                "— give a longer sequence, or --set train.stage1_fraction=1 for single scans only"
            )


def check_device(device: str, option: str) -> None:
    """``cpu`` always; ``cuda[:N]`` only where this torch sees a GPU (torch is imported for it)."""
    if device == "cpu":
        return
    from ..train import device_problem

    problem = device_problem(device)
    if problem:
        raise ConfigError(f"{option}={device}: {problem}")


MODEL_STAGES = ("train",)  # the stages whose artifact is a model (`export` copies it)


def export_trained(opts: Options, out: Path, force: bool = False, stage: str = "train") -> tuple[int, str]:
    """``sft3d export train``: the model of the last run of the stage (given no --set
    / --config), else of the given configuration; files written and the note saying which it was."""
    chosen = with_last(opts, stage)
    return export_model(open_pipeline(chosen.opts), out, force, stage), chosen.note


def export_model(pipe: Pipeline, out: Path, force: bool = False, stage: str = "train") -> int:
    """Copy the current ``stage`` artifact's model (weights + config), checked against the digests the
    store recorded, into ``out``; files written."""
    from ..train.modelfile import copy_model

    require_complete(pipe, stage)
    pipe.artifact(stage).check_unit(TRAIN_UNIT)
    with writing_into(Path(out)):
        return copy_model(pipe.reader(stage).model_dir(), out, force)


@dataclass
class InferResult:
    summary: dict[str, Any]
    eval: Any = None  # an EvalResult when the dataset has labels
    extra: dict = field(default_factory=dict)
    note: str = ""  # which model, when it is the last `sft3d train`'s rather than the default's


def last_model(opts: Options) -> Chosen:
    """``opts`` plus the options of the last `sft3d train` on this data, when the user named no model
    and gave no options of their own (``infer.*`` options, e.g. the device, are theirs to add)."""
    own = [s for s in opts.sets if not s.startswith("infer.")]
    if own or opts.config or any(s.startswith("infer.model=") for s in opts.sets):
        return Chosen(opts)
    chosen = with_last(replace(opts, sets=()), "train", "infer: the model")
    if not chosen.note:
        return Chosen(opts)
    return Chosen(chosen.opts.with_sets(opts.sets), chosen.note)


def infer(opts: Options, progress: Progress, spec: ExecutorSpec = ExecutorSpec()) -> InferResult:
    """Run ``infer`` over the dataset; its summary, and the scores when the dataset has labels.

    Without a model (``infer.model``) and without options of the user's own, the model is the one the
    last `sft3d train` on this data built (the note says so); the options that ran are recorded, so
    that ``eval --pred-stage infer``, ``view infer`` and ``export infer`` read these labels."""
    chosen = last_model(opts)
    run = resolve_run(chosen.opts)
    pipe = open_pipeline(run)
    p = pipe.params["infer"]
    if not p.model:
        raise PipelineError("no trained model: run `sft3d train` first (same store and data) or give --model DIR")
    from ..train.modelfile import load_model

    train = pipe.artifact("train")
    if Path(p.model) == pipe.reader("train").model_dir().resolve():
        train.check_unit(TRAIN_UNIT)  # the store's own model: the store's digests, and how to redo it
    check_device(p.device, "infer.device")
    model = load_model(Path(p.model))  # every check of the folder (digests, shapes, finite weights) first
    if p.carry == "hop" and model.cfg.decoder.query_init != "learned":
        raise PipelineError(
            f"infer.carry=hop needs a model with learned queries (train.decoder=unit); {p.model} seeds them by FPS"
        )
    pipe.run("infer", spec, None, progress)
    record_last(run, ("infer",))
    art = pipe.artifact("infer")
    summary = dict(art.manifest()["summary"])
    summary.update({"model": p.model, "artifact": str(art.path)})
    dataset = pipe.dataset.open()
    result = InferResult(summary, note=chosen.note)
    if all(dataset.sequence(s).has_labels for s in dataset.sequence_ids):
        from .evaluation import evaluate_stage

        result.eval = evaluate_stage(pipe, "infer")
        summary["scores"] = result.eval.summary()
    return result
