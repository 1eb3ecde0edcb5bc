"""``sft3d pseudolabels``: ground → aggregate → cluster → link, export, score, summarise."""

from __future__ import annotations

from pathlib import Path

from ..io.export import export_scans
from ..pipeline import ExecutorSpec
from ..pipeline.progress import NullProgress, Progress
from ..report.summary import pseudolabel_summary
from .common import point_values
from .evaluation import evaluate_stage
from .export_dir import claim, export_source, writing_into
from .last import record_last
from .project import Options, open_pipeline, resolve_run


def pseudolabels(
    opts: Options,
    out_dir: Path,
    fmt: str = "seg",
    spec: ExecutorSpec = ExecutorSpec(),
    progress: Progress | None = None,
    force: bool = False,
) -> dict:
    """Run the pseudo-label stages, export ``link`` to ``out_dir`` and return the run's summary
    (with scores when the dataset has labels)."""
    run = resolve_run(opts)
    pipe = open_pipeline(run)
    claim(Path(out_dir), export_source(pipe, "link"), force)  # before the run: a refusal costs nothing
    pipe.run("link", spec, None, progress or NullProgress())
    record_last(run, tuple(pipe.closure("link")))
    with writing_into(Path(out_dir)):
        n = export_scans(point_values(pipe, "link"), Path(out_dir), fmt)
    scores = None
    dataset = pipe.dataset.open()
    if all(dataset.sequence(s).has_labels for s in dataset.sequence_ids):
        scores = evaluate_stage(pipe, "link").summary()
    summary = pseudolabel_summary(pipe, scores)
    summary["exported"] = {"files": n, "folder": str(out_dir), "format": fmt}
    return summary
