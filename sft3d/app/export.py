"""``sft3d export``: a stage's per-point values as one file per scan (and dataset trees)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PipelineError
from ..io.export import (
    UNIT_MAX_ID,
    UNIT_PATH_WORDS,
    check_no_other_folders,
    check_unit_out,
    encode_unit,
    export_scans,
    unit_file_name,
    unit_place,
    write_folders_aside,
    write_unit_tree,
)
from ..ops.unit_layout import renumber_window, scan_windows
from ..ops.windows import window_bounds
from ..pipeline import Pipeline
from ..stages.protocols import TreeExport
from ..stages.synth import TREE_ENTRIES, tree_files
from ..stages.training import SequenceSource, synthetic_sources
from .common import point_values, require_complete
from .export_dir import claim, export_source, writing_into
from .last import Chosen, with_last
from .project import Options, RunConfig, open_pipeline


@dataclass
class ExportResult:
    files: int
    trees: int  # scans written as a dataset tree (stages whose output is a dataset)
    note: str = ""  # which artifact, when it is the last run's rather than the default configuration's


def export(opts: Options | RunConfig, stage: str, out_dir: Path, fmt: str = "seg", force: bool = False) -> ExportResult:
    """``fmt`` "unit": see ``export_unit``. Export the artifact of the given options, or (given no --set / --config) of the last run, into
    ``out_dir`` (empty, or holding an export of the same stage and dataset, unless ``force``); given a
    run configuration (a workflow exporting what it just built), that configuration's."""
    if fmt == "unit":
        return export_unit(opts.options if isinstance(opts, RunConfig) else opts, stage, out_dir, force)
    chosen = with_last(opts, stage) if isinstance(opts, Options) else Chosen(opts.options)
    pipe = open_pipeline(opts if isinstance(opts, RunConfig) else chosen.opts)
    require_complete(pipe, stage)
    claim(Path(out_dir), export_source(pipe, stage), force)
    st = pipe.stages[stage]
    out = Path(out_dir).resolve()
    with writing_into(out):
        n = export_scans(point_values(pipe, stage), Path(out_dir), fmt)
        trees = st.export_tree(pipe.context(stage), pipe.units(stage), out) if isinstance(st, TreeExport) else 0
    return ExportResult(n, trees, chosen.note)


# Datasets whose UNIT layout is written: SemanticKITTI trees (the simulator's ``sim`` preset included),
# nuScenes (its LIDAR_TOP sweeps and key frames) and PandaSet (one sensor's points)
UNIT_DATASETS = ("semantickitti", "nuscenes", "pandaset")
# PandaSet: UNIT's two readers, one per sensor, read ROOT/assets/<this>/<segments>/<scene>/lidar/
PANDASET_FOLDERS = {"64": "pandar_64", "gt": "pandar_gt"}


def export_unit(opts: Options, stage: str, out_dir: Path, force: bool = False) -> ExportResult:
    """The link stage's pseudo-labels in UNIT's layout (valeoai/UNIT, read by its ``LidarDataset``),
    OUT being ``ROOT/assets/segments_gridsample`` (PandaSet: ``ROOT/assets/pandar_64/segments_gridsample``
    or ``pandar_gt``): SemanticKITTI ``OUT/<seq>/<scan>_<w>.seg``, nuScenes
    ``OUT/{samples|sweeps}/LIDAR_TOP/<sweep file without .bin>_<w>.seg``, PandaSet
    ``OUT/<scene>/lidar/<NN>_<w>.seg`` (one sensor's points). int16 per point in the scan
    file's order, ``w`` the aggregate window counted over the exported sequences in order (overlapping
    windows: the window whose centre is nearest the scan, the one link took the scan's ids from), in
    each window the linked ids renumbered 1..K by size (0 ground, −1 noise). Refuses (one line, nothing
    written) what UNIT's reader would misread; see ``io.export.check_unit_out``."""
    if stage == "synth":
        return export_synth_unit(opts, out_dir, force)
    if stage != "link":
        raise PipelineError(
            f"--format unit exports the link stage's pseudo-labels (sft3d export link) or the synthetic sequences "
            f"(sft3d export synth), not {stage!r}"
        )
    chosen = with_last(opts, stage)
    pipe = open_pipeline(chosen.opts)
    adapter = pipe.dataset.identity.get("adapter")
    if adapter not in UNIT_DATASETS:
        raise PipelineError(
            f"--format unit: the {adapter} layout is not written yet (datasets: {', '.join(UNIT_DATASETS)})"
        )
    if adapter == "pandaset":
        _check_pandaset_out(pipe, Path(out_dir))
    require_complete(pipe, stage)
    sequences = pipe.units(stage)
    names = _unit_names(pipe, sequences, adapter)
    folders = sorted({folder for per_seq in names.values() for folder, _ in per_seq})
    check_unit_out(Path(out_dir), folders, force, UNIT_PATH_WORDS if adapter == "semantickitti" else ())
    out = Path(out_dir).resolve()
    with writing_into(out):
        n = write_unit_tree(unit_items(pipe, sequences, names), out)
    return ExportResult(n, 0, chosen.note)


def _unit_names(pipe: Pipeline, sequences: list[str], adapter: str) -> dict[str, list[tuple[str, str]]]:
    """Per sequence, (folder, file name) of each kept scan's file. Refuses a sequence with scans the
    ground stage skipped (UNIT's reader expects a file for every scan of the sequence)."""
    ground, agg = pipe.reader("ground"), pipe.params["aggregate"]
    dataset = pipe.context("link").dataset if adapter == "nuscenes" else None
    base, out = 0, {}
    for seq in sequences:
        g = ground.group(seq)
        skipped = list(g.attrs.get("skipped", []))
        if skipped:
            raise PipelineError(
                f"{skipped[0].get('file')}: skipped by the ground stage, and UNIT's reader expects a .seg file for "
                f"every scan ({len(skipped)} skipped in sequence {seq}): repair or remove the scan"
            )
        scans = list(g.attrs["scans"])
        ws = [base + k for k in scan_windows(len(scans), agg.window, agg.stride)]
        sequence = dataset.sequence(seq) if dataset is not None else None
        files = [sequence.scan_file(s) if sequence is not None else None for s in scans]
        places = [unit_place(adapter, seq, s, f) for s, f in zip(scans, files)]
        out[seq] = [(folder, unit_file_name(stem, w)) for (folder, stem), w in zip(places, ws)]
        if adapter == "semantickitti":
            _check_sorting(seq, scans, ws)
        elif adapter == "pandaset" and scans != [f"{i:02d}" for i in range(len(scans))]:
            raise PipelineError(
                f"sequence {seq}: frames {scans[0]!r}…{scans[-1]!r}, and UNIT's PandaSet reader pairs the sorted "
                "segment files with frames 00, 01, … in order"
            )
        base += len(window_bounds(len(scans), agg.window, agg.stride))
    return out


def _check_pandaset_out(pipe: Pipeline, out: Path) -> None:
    """PandaSet: UNIT reads one sensor's points, from the folder of that sensor's reader."""
    sensor = pipe.dataset.identity.get("options", {}).get("sensor", "64")
    if sensor not in PANDASET_FOLDERS:
        raise PipelineError(
            f"--format unit: dataset.sensor={sensor} holds both sensors' points, and UNIT's PandaSet readers read "
            "one: --set dataset.sensor=64 (or gt) for link and export"
        )
    held = Path(out).resolve().parent.name
    other = {v for k, v in PANDASET_FOLDERS.items() if k != sensor}
    if held in other:
        raise PipelineError(
            f"{out}: under {held}/, which UNIT's reader of the other sensor reads, but these are "
            f"dataset.sensor={sensor}'s points: --out ROOT/assets/{PANDASET_FOLDERS[sensor]}/segments_gridsample"
        )


def _check_sorting(seq: str, scans: list[str], ws: list[int]) -> None:
    """SemanticKITTI: UNIT's reader pairs the sorted velodyne listing with the sorted .seg listing."""
    by_seg = sorted(zip(scans, ws), key=lambda sw: unit_file_name(*sw))
    if [s for s, _ in by_seg] != sorted(scans, key=lambda s: f"{s}.bin"):
        raise PipelineError(
            f"sequence {seq}: scan names (e.g. {scans[0]!r}) whose .seg files sort unlike their .bin files; "
            "UNIT's reader pairs them by sorted name (SemanticKITTI's six digits do)"
        )


def unit_items(
    pipe: Pipeline, sequences: list[str], names: dict[str, list[tuple[str, str]]]
) -> Iterator[tuple[str, str, np.ndarray]]:
    """``(folder, file name, (N,) int64 window ids)`` of every scan, one window at a time."""
    labels, agg = pipe.reader("link"), pipe.params["aggregate"]
    base = 0
    for seq in sequences:
        g = labels.labels(seq)
        scans = list(g.attrs["scans"])
        wins = np.asarray(scan_windows(len(scans), agg.window, agg.stride), dtype=np.int64)
        for k in np.unique(wins).tolist():
            idx = np.flatnonzero(wins == k).tolist()
            parts = [g.scan("track", i) for i in idx]
            ids, n_ids = renumber_window(np.concatenate(parts))
            if n_ids > UNIT_MAX_ID:
                raise PipelineError(
                    f"link window {seq}/w{k:04d} (w = {base + k}): {n_ids:,} segments do not fit UNIT's int16 "
                    f".seg files (at most {UNIT_MAX_ID:,}); use smaller aggregate windows or a larger "
                    "cluster.min_cluster_size"
                )
            cuts = np.cumsum([len(p) for p in parts])[:-1]
            for i, part in zip(idx, np.split(ids, cuts)):
                yield (*names[seq][i], part)
        base += len(window_bounds(len(scans), agg.window, agg.stride))


# UNIT's SemanticKITTI reader lists these sequences of ROOT/sequences (data.train_mode: train, trainval)
UNIT_TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
UNIT_TRAINVAL_SEQUENCES = (*UNIT_TRAIN_SEQUENCES, "08")
UNIT_SEGMENTS = "assets/segments_gridsample"  # under the root: the folder its default config reads


def export_synth_unit(opts: Options, out_dir: Path, force: bool = False) -> ExportResult:
    """The synth stage's synthetic sequences as a root UNIT's SemanticKITTI ``LidarDataset`` trains on
    unchanged (``data.train_dataset.data_dir=ROOT2``): synthetic sequence k (``s000``, …, in order) as
    ``ROOT2/sequences/<NN>/`` (NN = k, two digits: velodyne/, labels/, poses.txt, calib.txt, times.txt,
    as ``sft3d export synth`` writes them) and ``ROOT2/assets/segments_gridsample/<NN>/<scan>_<k>.seg``:
    int16 per point, the targets ``train`` reads for that scan (the base window's pseudo-labels and the
    pasted objects' ids, ``stages.training.synthetic_sources``) renumbered 1..K by size over the
    sequence (one window, w = k; 0 ground, −1 noise). Refuses (one line, nothing written): a ROOT2
    path holding 'sequences' or 'velodyne', more than 32,767 ids in a sequence, a folder of the export
    already holding files (``--force``: replaced when they are an earlier export's), anything else in
    ROOT2/sequences or ROOT2/assets/segments_gridsample. Everything is written aside, then renamed."""
    chosen = with_last(opts, "synth")
    pipe = open_pipeline(chosen.opts)
    require_complete(pipe, "synth")
    units = pipe.units("synth")
    names = {u: f"{k:02d}" for k, u in enumerate(units)}
    root = Path(out_dir)
    check_unit_out(root, [], force)  # the words UNIT's reader edits
    seq_names = list(names.values())
    for parent in ("sequences", UNIT_SEGMENTS):
        check_no_other_folders(root, parent, seq_names)
    check_unit_out(
        root, [f"sequences/{n}" for n in seq_names], force, (), TREE_ENTRIES.__contains__, "earlier export's files"
    )
    check_unit_out(root, [f"{UNIT_SEGMENTS}/{n}" for n in seq_names], force, ())
    sources = synthetic_sources(pipe.context("train"))  # what train reads, one source per synthetic sequence
    by_unit = {src.name.removeprefix("synth/"): src for src in sources}
    n_scans = sum(src.n_scans for src in sources)
    ctx = pipe.context("synth")
    del sources

    def items() -> Iterator[tuple[str, str, bytes]]:
        for k, unit in enumerate(units):  # a sequence at a time: what a source read is let go after it
            yield from _synth_segments(by_unit.pop(unit), unit, names[unit], k)
            yield from tree_files(ctx, [unit], names)

    out = root.resolve()
    with writing_into(out):
        write_folders_aside(out, items(), _synth_unit_folder)
    note = "; ".join(x for x in (chosen.note, _unit_list_note(seq_names)) if x)
    return ExportResult(n_scans, n_scans, note)


def _synth_segments(source: SequenceSource, unit: str, name: str, w: int) -> Iterator[tuple[str, str, bytes]]:
    """The ``.seg`` files of one synthetic sequence (one window, ``w``): its training targets renumbered."""
    parts = [source.targets(i) for i in range(source.n_scans)]
    ids, n_ids = renumber_window(np.concatenate(parts))
    if n_ids > UNIT_MAX_ID:
        raise PipelineError(
            f"synth sequence {unit} (w = {w}, sequences/{name}): {n_ids:,} segments do not fit UNIT's int16 .seg "
            f"files (at most {UNIT_MAX_ID:,}); lower synth.n_objects or synth.length"
        )
    cuts = np.cumsum([len(p) for p in parts])[:-1]
    for scan, part in zip(source.scans, np.split(ids, cuts)):
        yield f"{UNIT_SEGMENTS}/{name}", unit_file_name(scan, w), encode_unit(part)


def _synth_unit_folder(folder: str) -> str:
    """The folder renamed into place: ``sequences/NN`` or ``assets/segments_gridsample/NN``."""
    parts = folder.split("/")
    return "/".join(parts[:2] if parts[0] == "sequences" else parts[:3])


def _unit_list_note(names: list[str]) -> str:
    """What UNIT's hard-coded sequence lists leave out of a root holding these sequence folders."""
    unread = [n for n in names if n not in UNIT_TRAINVAL_SEQUENCES]
    notes = []
    if "08" in names:
        notes.append("UNIT's reader trains on sequence 08 only with data.train_mode=trainval")
    if unread:
        notes.append(
            f"it reads no sequence beyond 10: {len(unread)} of the {len(names)} exported ({unread[0]}…) are not read"
        )
    return "; ".join(notes)
