"""An export folder holds one dataset's export: ``DIR/.sft3d-export.json`` names what was exported
there (stage, dataset adapter and root), and exporting something else into a non-empty folder is an
error unless forced, so exports of two datasets never mix in one ``exports/link/00/``."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

from ..errors import PipelineError, output_error
from ..pipeline import Pipeline
from ..pipeline.store import write_json_atomic

MARKER = ".sft3d-export.json"


def export_source(pipe: Pipeline, stage: str) -> dict:
    ident = pipe.dataset.identity
    return {"stage": stage, "dataset": ident.get("adapter"), "root": ident.get("root")}


def claim(out: Path, source: dict, force: bool = False) -> None:
    """Mark ``out`` as holding ``source``'s export; a non-empty folder holding another one (or
    unmarked files) is refused unless ``force``."""
    out = Path(out)
    with writing_into(out):
        _claim(out, source, force)


def _claim(out: Path, source: dict, force: bool) -> None:
    if out.is_dir() and any(p.name != MARKER for p in out.iterdir()) and not force:
        try:
            held = json.loads((out / MARKER).read_text())
        except (OSError, ValueError):
            held = None
        if held != source:
            known = isinstance(held, dict) and "stage" in held and "root" in held  # a marker anyone may edit
            what = f"the {held['stage']} export of {held['root']}" if known else "files of another export"
            raise PipelineError(
                f"{out}: already holds {what}; choose another --out (e.g. {out}-{source['dataset']}) "
                "or pass --force to write into it anyway"
            )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / MARKER, source)


@contextlib.contextmanager
def writing_into(out: Path) -> Iterator[None]:
    """An I/O failure while writing into the export folder ``out`` (read-only, full, no permission)
    becomes one line that names the file and blames ``--out``, not the store; a failure of a file
    elsewhere (reading the store) is left as it is."""
    try:
        yield
    except OSError as e:
        if not _within(e.filename, out):
            raise
        raise output_error(e, out) from None


def _within(filename, out: Path) -> bool:
    """Whether an OSError's file is ``out``, inside it or one of its parents (made for it), or
    unnamed (a write on an open file)."""
    if filename is None:
        return True
    path, folder = Path(str(filename)).resolve(), Path(out).resolve()
    return path == folder or folder in path.parents or path in folder.parents
