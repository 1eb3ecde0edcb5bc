"""``sft3d export``: a stage's per-point values as one file per scan (and dataset trees)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..io.export import export_scans
from ..stages.protocols import TreeExport
from .common import point_values, require_complete
from .export_dir import claim, export_source, writing_into
from .last import with_last
from .project import Options, open_pipeline


@dataclass
class ExportResult:
    files: int
    trees: int  # scans written as a dataset tree (stages whose output is a dataset)
    note: str = ""  # which artifact, when it is the last run's rather than the default configuration's


def export(opts: Options, stage: str, out_dir: Path, fmt: str = "seg", force: bool = False) -> ExportResult:
    """Export the artifact of the given options, or (given no --set / --config) of the last run, into
    ``out_dir`` (empty, or holding an export of the same stage and dataset, unless ``force``)."""
    chosen = with_last(opts, stage)
    pipe = open_pipeline(chosen.opts)
    require_complete(pipe, stage)
    claim(Path(out_dir), export_source(pipe, stage), force)
    st = pipe.stages[stage]
    out = Path(out_dir).resolve()
    with writing_into(out):
        n = export_scans(point_values(pipe, stage), Path(out_dir), fmt)
        trees = st.export_tree(pipe.context(stage), pipe.units(stage), out) if isinstance(st, TreeExport) else 0
    return ExportResult(n, trees, chosen.note)
