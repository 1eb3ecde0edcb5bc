"""The engine's commands over the configured pipeline: run, status, verify, inspect, commit, gc."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..pipeline import ExecutorSpec, Shard, Store
from ..pipeline.progress import NullProgress, Progress
from ..pipeline.runner import GcItem, StageStatus
from ..pipeline.verify import ArtifactCheck
from .last import record_last, with_last
from .project import Options, open_pipeline, resolve_run, store_path


@dataclass
class Outcome:
    stage: str
    outcome: str  # fresh | ran | partial
    path: Path


def run(
    opts: Options,
    stage: str,
    spec: ExecutorSpec = ExecutorSpec(),
    shard: str | None = None,
    progress: Progress | None = None,
    redo: tuple[str, ...] = (),
) -> list[Outcome]:
    """Run ``stage`` and whatever it needs upstream (resuming finished units; ``redo``: finished units
    of ``stage`` to compute again, e.g. the damaged ones ``verify`` named)."""
    config = resolve_run(opts)
    pipe = open_pipeline(config)
    outcomes = pipe.run(stage, spec, Shard.parse(shard) if shard else None, progress or NullProgress(), redo)
    if pipe.artifact(stage).is_complete():
        record_last(config, tuple(pipe.closure(stage)))
    return [Outcome(name, o, pipe.artifact(name).path) for name, o in outcomes.items()]


def status(opts: Options) -> list[StageStatus]:
    return open_pipeline(opts).status()


def verify(opts: Options, stage: str | None = None, inputs: bool = False) -> list[ArtifactCheck]:
    """Re-check every byte of the current configuration's artifacts (of ``stage``, or all) against
    the digests their units recorded; ``inputs``: also every dataset file their units read."""
    return open_pipeline(opts).verify([stage] if stage else None, full=True, inputs=inputs)


def inspect(opts: Options, stage: str, fp: str | None = None) -> dict:
    """An artifact's manifest, arrays, tables and statistics (by fingerprint prefix, else the current
    configuration's when dataset options are given, else the only one in the store)."""
    from ..report.inspect import describe, find_artifact

    chosen = with_last(opts, stage) if fp is None and opts.root else None
    if chosen is not None:
        opts = chosen.opts
    pipe = open_pipeline(opts) if fp is None and (opts.root or opts.config) else None
    store = pipe.store if pipe else Store(store_path(opts))
    info = describe(find_artifact(store, stage, fp, pipe))
    if chosen is not None and chosen.note:
        info["note"] = chosen.note
    return info


def commit(opts: Options, stage: str) -> tuple[dict, Path]:
    pipe = open_pipeline(opts)
    with pipe.using([stage]):
        manifest = pipe.commit(stage)
    return manifest, pipe.artifact(stage).path


def gc(opts: Options, dry_run: bool = True, drop_baselines: bool = False) -> list[GcItem]:
    """What the current configuration (and, unless ``drop_baselines``, its baselines) does not use."""
    pipe = open_pipeline(opts)
    keep = []
    if not drop_baselines:
        from ..eval.baselines import BASELINES, baseline_pipeline

        keep = [baseline_pipeline(pipe, b, tuple(opts.sets)) for b in BASELINES.values() if b.reproduced]
    return pipe.gc(dry_run=dry_run, also_keep=keep)
