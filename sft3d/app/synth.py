"""``sft3d synth``: the object database, ValidMap and synthetic sequences."""

from __future__ import annotations

from pathlib import Path

from ..pipeline import ExecutorSpec
from ..pipeline.progress import NullProgress, Progress
from .last import record_last
from .project import Options, open_pipeline, resolve_run


def synth(
    opts: Options,
    spec: ExecutorSpec = ExecutorSpec(),
    progress: Progress | None = None,
    out_dir: str | None = None,
) -> dict:
    """Build the configuration's synthetic sequences (``synth.*``: the ones ``sft3d train`` trains on;
    the command's options come in as ``--set``s) and export them to ``out_dir``; returns the synth
    stage's summary plus ``path`` (its artifact) and ``exported``."""
    run = resolve_run(opts)
    pipe = open_pipeline(run)
    pipe.run("synth", spec, None, progress or NullProgress())
    record_last(run, tuple(pipe.closure("synth")))
    summary = dict(pipe.artifact("synth").manifest()["summary"])
    summary["path"] = str(pipe.artifact("synth").path)
    if out_dir:
        from .export import export

        res = export(run, "synth", Path(out_dir))
        summary["exported"] = {"folder": str(out_dir), "files": res.files, "tree_scans": res.trees}
    return summary
