"""``sft3d synth``: the object database, ValidMap and synthetic sequences."""

from __future__ import annotations

from ..pipeline import ExecutorSpec
from ..pipeline.progress import NullProgress, Progress
from .project import Options, open_pipeline


def synth(
    opts: Options,
    n_objects: int = 600,
    n_synth: int = 1,
    length: int = 40,
    seed: int = 0,
    spec: ExecutorSpec = ExecutorSpec(),
    progress: Progress | None = None,
) -> dict:
    """Build ``n_synth`` synthetic sequences of ``length`` scans; returns the synth stage's summary
    plus ``path`` (its artifact)."""
    extra = (
        f"synth.n_objects={n_objects}",
        f"synth.n_sequences={n_synth}",
        f"synth.length={length}",
        f"synth.seed={seed}",
    )
    pipe = open_pipeline(opts.with_sets(extra))
    pipe.run("synth", spec, None, progress or NullProgress())
    summary = dict(pipe.artifact("synth").manifest()["summary"])
    summary["path"] = str(pipe.artifact("synth").path)
    return summary
