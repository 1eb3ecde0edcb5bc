"""``sft3d export``: a stage's per-point values as one file per scan (and dataset trees)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PipelineError
from ..io.export import UNIT_MAX_ID, UNIT_PATH_WORDS, check_unit_out, export_scans, unit_file_name, write_unit_tree
from ..ops.unit_layout import renumber_window, scan_windows
from ..ops.windows import window_bounds
from ..pipeline import Pipeline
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
    """``fmt`` "unit": see ``export_unit``. Export the artifact of the given options, or (given no --set / --config) of the last run, into
    ``out_dir`` (empty, or holding an export of the same stage and dataset, unless ``force``)."""
    if fmt == "unit":
        return export_unit(opts, stage, out_dir, force)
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


# Datasets whose UNIT layout is written: SemanticKITTI trees (the simulator's ``sim`` preset included),
# nuScenes (its LIDAR_TOP sweeps and key frames) and PandaSet (one sensor's points)
UNIT_DATASETS = ("semantickitti", "nuscenes", "pandaset")
# PandaSet: UNIT's two readers, one per sensor, read ROOT/assets/<this>/<segments>/<scene>/lidar/
PANDASET_FOLDERS = {"64": "pandar_64", "gt": "pandar_gt"}
# nuScenes: UNIT's reader finds a file under assets/<segments>/ by the sweep's own folder (these two)
NUSCENES_FOLDERS = ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP")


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
    if stage != "link":
        raise PipelineError(f"--format unit exports the link stage's pseudo-labels, not {stage!r}: sft3d export link")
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
        if adapter == "semantickitti":
            out[seq] = [(seq, unit_file_name(s, w)) for s, w in zip(scans, ws)]
            _check_sorting(seq, scans, ws)
        elif adapter == "pandaset":
            out[seq] = [(f"{seq}/lidar", unit_file_name(s, w)) for s, w in zip(scans, ws)]
            if scans != [f"{i:02d}" for i in range(len(scans))]:
                raise PipelineError(
                    f"sequence {seq}: frames {scans[0]!r}…{scans[-1]!r}, and UNIT's PandaSet reader pairs the sorted "
                    "segment files with frames 00, 01, … in order"
                )
        else:
            sequence = dataset.sequence(seq)
            out[seq] = [_nuscenes_name(Path(sequence.scan_file(s)), w) for s, w in zip(scans, ws)]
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


def _nuscenes_name(f: Path, w: int) -> tuple[str, str]:
    """nuScenes: the sweep file's own folder under the root and its name less ``.bin``, then ``_<w>.seg``."""
    folder = f"{f.parent.parent.name}/{f.parent.name}"
    if folder not in NUSCENES_FOLDERS or not f.name.endswith(".bin"):
        raise PipelineError(
            f"{f}: UNIT's nuScenes reader expects sweep files named *.bin in {' or '.join(NUSCENES_FOLDERS)}"
        )
    return folder, f"{f.name[: -len('.bin')]}_{w}.seg"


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
