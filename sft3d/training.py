"""Workflows of ``sft3d train`` and ``sft3d infer``: run the stage, then say what came out."""

from __future__ import annotations

import shutil
from pathlib import Path

from .errors import PipelineError
from .pipeline import ExecutorSpec, Pipeline
from .pipeline.progress import Progress

MODEL_FILES = ("weights.safetensors", "config.json")


def train_model(pipe: Pipeline, progress: Progress, spec: ExecutorSpec = ExecutorSpec()) -> dict:
    """Run ``train`` (and whatever it needs: pseudo-labels, synthetic sequences); its summary."""
    pipe.run("train", spec, None, progress)
    art = pipe.artifact("train")
    summary = dict(art.manifest()["summary"])
    summary["model"] = str(art.unit_dir("model") / "model")
    summary["artifact"] = str(art.path)
    return summary


def export_model(pipe: Pipeline, out: Path) -> int:
    """Copy the current ``train`` artifact's model (weights + config) into ``out``; files written."""
    art = pipe.artifact("train")
    if not art.is_complete():
        raise PipelineError(f"train is {pipe.status_of('train').label()} for the current configuration: "
                            "run `sft3d train` first")
    out.mkdir(parents=True, exist_ok=True)
    src = art.unit_dir("model") / "model"
    for name in MODEL_FILES:
        shutil.copyfile(src / name, out / name)
    return len(MODEL_FILES)


def infer_sequences(pipe: Pipeline, progress: Progress, spec: ExecutorSpec = ExecutorSpec()) -> dict:
    """Run ``infer`` over the dataset; its summary, with the scores when the dataset has labels."""
    p = pipe.params["infer"]
    if not p.model_digest:
        raise PipelineError("no trained model: run `sft3d train` first (same store and data) or give --model DIR")
    from .train.modelfile import read_model_config

    read_model_config(Path(p.model))  # a broken model folder fails here, before any unit starts
    pipe.run("infer", spec, None, progress)
    art = pipe.artifact("infer")
    summary = dict(art.manifest()["summary"])
    summary.update({"model": p.model, "artifact": str(art.path)})
    dataset = pipe.dataset.open()
    if all(dataset.sequence(s).has_labels for s in dataset.sequence_ids):
        from .scoring import run_eval

        summary["scores"] = run_eval(pipe, "infer", None).summary()
    return summary
