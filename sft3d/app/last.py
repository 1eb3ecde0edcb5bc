"""What a user ran last: a command that builds a stage records its options per stage in
``<store>/.last/<stage>.json``; export, view, inspect and eval act on that artifact when they are
given no ``--set`` and no ``--config`` of their own (and say so), so the artifact just built is the
one they read, not the default configuration's."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from ..pipeline.safefs import check_name, mkdirs
from ..pipeline.store import write_json_atomic
from .project import Options, RunConfig, store_path

LAST_DIR = ".last"


@dataclass(frozen=True)
class Chosen:
    """The options a read command uses, and the note saying that they came from the last run."""

    opts: Options
    note: str = ""


def _record_path(store: Path, stage: str) -> Path:
    return store / LAST_DIR / f"{check_name(stage, 'stage')}.json"


def _where(opts: Options) -> dict:
    """The dataset options a record applies to (another dataset, root or sequence list: not used)."""
    return {
        "dataset": opts.dataset,
        "root": str(Path(opts.root).resolve()) if opts.root else None,
        "sequences": opts.sequences,
    }


def record_last(run: RunConfig, stages: tuple[str, ...]) -> None:
    """After a successful run: its options built ``stages`` (a read-only store records nothing)."""
    opts = run.options
    doc = {**_where(opts), "sets": list(opts.sets), "config": opts.config}
    root = run.store.resolve()
    for stage in stages:
        try:
            mkdirs(root, root / LAST_DIR)
            write_json_atomic(_record_path(root, stage), doc)
        except OSError:
            return


def with_last(opts: Options, stage: str, what: str | None = None) -> Chosen:
    """``opts`` with the last run of ``stage``'s ``--set`` options when the user gave none; ``what``
    names what the note is about (default ``"STAGE: the artifact"``)."""
    if opts.sets or opts.config:
        return Chosen(opts)
    try:
        doc = json.loads(_record_path(store_path(opts), stage).read_text())
    except (OSError, ValueError):
        return Chosen(opts)
    if {k: doc.get(k) for k in ("dataset", "root", "sequences")} != _where(opts):
        return Chosen(opts)
    if not doc.get("sets") and not doc.get("config"):
        return Chosen(opts)
    chosen = replace(opts, sets=tuple(doc["sets"]), config=doc.get("config"))
    shown = " ".join(f"--set {s}" for s in doc["sets"]) + (f" --config {doc['config']}" if doc.get("config") else "")
    return Chosen(
        chosen,
        f"{what or f'{stage}: the artifact'} of your last run ({shown.strip()}); pass --set or --config to choose another",
    )
