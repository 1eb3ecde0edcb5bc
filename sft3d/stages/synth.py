"""Stage ``synth``: synthetic sequences — database objects pasted, collision-free, into base windows.

Paper mode: each scan is its base scan's ground points (label 0) plus objects at their recorded place
relative to the sensor; scene mode (the default since it trains the better model,
docs/results/dev/synth_mode/synth_mode.md): the whole base scene with its pseudo-labels plus objects on
random valid cells. Each mode is one placement strategy (``ops.synthesis``); ``run_unit`` reads the base
window and the object database, lets the strategy place, composes each scan alike in both modes
(``ops.placement.compose_scan``) and writes.

Per synthetic sequence ``s<k>``: ``scans.zarr`` (ragged over its scans: ``points`` (N, 4) float32
sensor frame, ``label`` (N,) int32 — base labels (ground 0; scene mode: the base pseudo-labels), pasted
objects with new ids —, ``synthetic`` (N,) bool; attrs: mode, base sequence, base scans, sensor poses
in the base sequence frame) and ``placements.parquet`` (per pasted object and frame). The unit record's
stats hold the per-scan counts (tried, accepted, objects, pasted points) and the seconds per scan.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..data.synthetic import SCANS, SyntheticDataset
from ..errors import PipelineError
from ..io.ragged import RaggedGroup, offsets_from_counts, write_ragged
from ..io.tables import PLACEMENTS_SCHEMA, read_table, write_table
from ..ops.placement import ComposedScan, compose_scan
from ..ops.synthesis import (
    BaseScan,
    ObjectSnippets,
    PaperPlacement,
    Placed,
    PlacementStrategy,
    ScenePlacement,
    place_objects,
)
from ..params import StageParams
from ..pipeline.safefs import check_name, mkdirs
from ..pipeline.stage import Reader, Stage, StageContext
from .common import ground_group, refuse_unless_it_fits, sequence_scans


class SynthParams(StageParams):
    """Synthetic sequences: database objects pasted into base windows of real (or simulated) scans.

    ``mode = "paper"`` (PCSS as SFT3D describes it): a synthetic scan is its base scan's ground points
    plus objects pasted where they were recorded relative to their sensor, up to ``n_objects`` per scan;
    the ValidMap and the boxes already placed (padded by ``box_padding``) only reject. ``mode = "scene"``
    (sft3d's extension): the whole base scene is kept and ``n_objects`` are tried per synthetic
    sequence, each on a random valid cell with a random yaw and scale, clear of the base scene.

    Bounds: a synthetic sequence is built in memory (its scans, the objects pasted into them: checked
    against the memory free before it is built) and written to the store (~2.6 MB per 124k-point scan:
    10,000 sequences of 40 scans ≈ 1 TB); 10,000 objects is 10× the largest N_s of the paper's Table V
    (1,000); scales, margins and cells within what a road scene holds (10×, 100 m, from 1 cm)."""

    # the default recipe's (sft3d's extension): on the development sequence, 3 seeds, models trained on
    # scene-mode sequences scored S_assoc^temp 35.2 ± 2.4 against 29.7 ± 3.4 (docs/results/dev/synth_mode/synth_mode.md)
    mode: Literal["paper", "scene"] = "scene"
    # paper: at most this many objects in each scan (N_s); scene: objects tried per synthetic sequence
    # (with replacement beyond the database size)
    n_objects: int = Field(600, ge=0, le=10_000)
    n_sequences: int = Field(1, ge=1, le=10_000)
    length: int = Field(40, ge=1, le=1000)  # scans per synthetic sequence
    seed: int = Field(0, ge=0, le=2**32 - 1)
    box_padding: float = Field(0.1, ge=0, le=10)  # paper: metres added on every side of a box in the collision test
    scale_min: float = Field(0.9, gt=0, le=10)  # scene only
    scale_max: float = Field(1.1, gt=0, le=10)  # scene only
    # range-image line of sight between base and pasted points; unset: on in scene mode, off in paper
    # mode (the paper pastes without it)
    occlusion: bool | None = None
    occlusion_margin: float = Field(0.25, ge=0, le=100)  # metres nearer another surface must be to hide a point
    ego_clearance: float = Field(3.0, ge=0, le=100)  # scene only: metres kept free around the sensor
    obstacle_cell: float = Field(0.2, ge=0.01, le=100)  # scene only: metres, BEV raster of the base's non-ground points
    # True: PCSS, each object pasted as its temporal snippet, frame after frame; False: plain per-scan
    # copy-paste (the paper's Table VIII baseline), each object one frame of its snippet in one scan
    snippets: bool = True

    @model_validator(mode="after")
    def _scales(self) -> SynthParams:
        if self.scale_min > self.scale_max:
            raise ValueError(f"synth.scale_min ({self.scale_min}) must be ≤ synth.scale_max ({self.scale_max})")
        return self

    @property
    def occlusion_on(self) -> bool:
        return self.mode == "scene" if self.occlusion is None else self.occlusion


PLACEMENTS_TABLE = "placements.parquet"


# Bytes per point of a synthetic sequence while it is built: its scans (float32 x, y, z, intensity,
# int32 label, bool synthetic) held scan by scan and once more concatenated, and the base scans read
SEQUENCE_BYTES_PER_POINT = 2 * (16 + 4 + 1) + 16 + 4


def _check_sequence_memory(unit: str, p: SynthParams, db, placements: list, base_points: list[int]) -> None:
    """Refuse, with one line, a synthetic sequence that cannot fit: its base scans' points and every
    placed object's points in every scan it is in (an upper bound: occlusion only hides some)."""
    n = sum(base_points)
    for pl in placements:
        seq_id = db.keys[pl.source][0]
        per_frame = np.diff(db.pools[seq_id].offsets)[db.pool_rows[pl.source][: len(pl.boxes)]]
        first, last = max(0, -pl.t0), min(len(pl.boxes), len(base_points) - pl.t0)
        n += int(per_frame[first:last].sum())
    refuse_unless_it_fits(
        n * SEQUENCE_BYTES_PER_POINT,
        f"synth.n_objects={p.n_objects}: the {len(base_points)} scans of synthetic sequence {unit} ({n:,} points)",
        "lower synth.n_objects or synth.length",
    )


class SynthReader(Reader):
    """Per synthetic sequence (``s000`` …): ``scans.zarr`` (``points`` (N, 4) float32 sensor frame,
    ``label`` (N,) int32 pseudo-labels and pasted ids, ``synthetic`` (N,) bool; attrs ``base_sequence``,
    ``base_scans``, ``poses``, ``notes``; the format ``data.synthetic`` reads) and ``placements.parquet``."""

    def scans(self, unit: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(unit) / SCANS)

    def placements(self, unit: str) -> dict[str, list]:
        return read_table(self.unit_dir(unit) / PLACEMENTS_TABLE).to_pydict()

    def dataset(self, units: list[str] | None = None) -> SyntheticDataset:
        """The synthetic sequences through the dataset interface."""
        return SyntheticDataset(self.artifact.path, units)


class SynthStage(Stage):
    name = "synth"
    upstream = ("objects", "validmap", "link")
    # 2: paper mode (the default), long snippets cut at the window's ends in scene mode; 3: scene mode's
    # obstacle cells of x ≥ 0 (sequence frame) were decoded 2³² cells away (ops.bev.unpack_cells), so
    # pasted objects were kept clear of the base scene only where x < 0
    code_version = 3
    Params = SynthParams
    Reader = SynthReader
    description = "synthetic sequences with pasted objects"

    def units(self, ctx: StageContext) -> list[str]:
        return [f"s{k:03d}" for k in range(ctx.params.n_sequences)]

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: SynthParams = ctx.params
        strategy = placement_strategy(p)
        k = int(unit[1:])
        rng = np.random.default_rng([p.seed, k])
        window = _base_window(ctx, k, p.length, rng)
        t_start = time.perf_counter()
        base, valid, first_id = _read_base(ctx, window, strategy)
        db = ctx.input("objects").database(list(ctx.dataset.sequence_ids))
        placed = place_objects(strategy, _object_snippets(ctx, db, strategy.recorded), base, valid, rng, first_id)
        _check_sequence_memory(unit, p, db, placed.placements, [len(b.points) for b in base])
        # every frame pasted into the window, read in pool order (scan t pastes frame t − t0)
        db.prefetch(
            (pl.source, f)
            for pl in placed.placements
            for f in range(max(0, -pl.t0), min(len(pl.boxes), window.length - pl.t0))
        )
        object_points = db.recorded_points if strategy.recorded else db.points
        scans = [compose_scan(*_compose_args(b, t, placed, object_points, valid[t], p)) for t, b in enumerate(base)]
        rows = _placement_rows(unit, scans, placed.placements, db.keys)
        _write(out_dir, scans, rows, self._attrs(ctx, window, base, placed.notes))
        stats = _unit_stats(p, window, len(db), placed, scans, rows)
        stats["timing"] = {"seconds_per_scan": (time.perf_counter() - t_start) / window.length}
        return stats

    def _attrs(self, ctx: StageContext, window: BaseWindow, base: list[BaseScan], notes: list[str]) -> dict:
        """The synthetic sequence's provenance (its Zarr group's attrs)."""
        return {
            "stage": self.name,
            "mode": ctx.params.mode,
            "base_sequence": window.sequence,
            "base_scans": window.scans,
            "poses": [b.pose.tolist() for b in base],
            "notes": notes,
            "fingerprint": ctx.artifact.fp,
        }

    def summarize(self, ctx, unit_stats):
        rej: dict[str, int] = {}
        for s in unit_stats.values():
            for key, v in s["rejected"].items():
                rej[key] = rej.get(key, 0) + v
        scans = sum(s["n_scans"] for s in unit_stats.values())
        return {
            "mode": ctx.params.mode,
            "n_sequences": len(unit_stats),
            "n_accepted": sum(s["n_accepted"] for s in unit_stats.values()),
            "n_sampled": sum(s["n_sampled"] for s in unit_stats.values()),
            "objects_per_scan": sum(sum(s["per_scan"]["objects"]) for s in unit_stats.values()) / max(scans, 1),
            "synthetic_point_share": sum(s["pasted_points"] for s in unit_stats.values())
            / max(sum(s["points"] for s in unit_stats.values()), 1),
            "rejected": rej,
            "notes": sorted({n for s in unit_stats.values() for n in s["notes"]}),
        }

    def inspect_extra(self, artifact, units):
        """Placements per synthetic sequence: tried, accepted, objects per scan, the share of pasted
        points, seconds per scan, and the rejections by reason."""
        rows: dict[str, list] = {
            "sequence": [],
            "mode": [],
            "base": [],
            "tried": [],
            "accepted": [],
            "objects/scan": [],
            "max objects/scan": [],
            "pasted points %": [],
            "s/scan": [],
        }
        reasons: dict[str, list] = {}
        for u in units:
            st = artifact.unit_record(u)["stats"]
            rows["sequence"].append(u)
            rows["mode"].append(st["mode"])
            rows["base"].append(f"{st['base_sequence']} from scan {st['base_start']}")
            rows["tried"].append(st["n_sampled"])
            rows["accepted"].append(st["n_accepted"])
            per = st["per_scan"]["objects"]
            rows["objects/scan"].append(round(float(np.mean(per)), 2))
            rows["max objects/scan"].append(int(max(per)))
            rows["pasted points %"].append(round(100 * st["pasted_points"] / max(st["points"], 1), 2))
            rows["s/scan"].append(round(artifact.unit_record(u)["timing"]["seconds_per_scan"], 3))
            for k, v in st["rejected"].items():
                reasons.setdefault(k, []).append(v)
        for k, v in reasons.items():
            rows[f"rejected: {k}"] = v
        return {"placements": rows}

    def scan_values(self, artifact, units):
        for unit in units:
            g = SynthReader(artifact).scans(unit)
            for i in range(g.n_scans):
                yield unit, f"{i:06d}", g.scan("label", i)

    def export_tree(self, ctx: StageContext, units: list[str], out: Path) -> int:
        """Each synthetic sequence as a SemanticKITTI tree ``out/sequences/<unit>/`` (see ``tree_files``)."""
        from ..io.export import write_file

        n = 0
        for folder, name, data in tree_files(ctx, units, {u: u for u in units}):
            d = out / folder
            mkdirs(out, d)
            write_file(out, d / name, data)
            n += name.endswith(".bin")
        return n


def placement_strategy(p: SynthParams) -> PlacementStrategy:
    """The mode's placement strategy with its parameters."""
    if p.mode == "paper":
        return PaperPlacement(p.n_objects, p.box_padding, p.snippets)
    return ScenePlacement(p.n_objects, (p.scale_min, p.scale_max), p.ego_clearance, p.obstacle_cell, p.snippets)


@dataclass(frozen=True)
class BaseWindow:
    """The base scans of synthetic sequence k: ``length`` scans of ``sequence`` from its ``start``-th
    (``indices`` into the sequence's kept scans, ``scans`` their names)."""

    sequence: str
    start: int
    scans: list[str]

    @property
    def length(self) -> int:
        return len(self.scans)

    @property
    def indices(self) -> range:
        return range(self.start, self.start + self.length)


def _base_window(ctx: StageContext, k: int, length: int, rng: np.random.Generator) -> BaseWindow:
    """Synthetic sequence k's base: the dataset's sequences in turn, a window at a random start."""
    seqs = list(ctx.dataset.sequence_ids)
    base_id = seqs[k % len(seqs)]
    scans = sequence_scans(ctx, base_id)
    length = min(length, len(scans))
    start = int(rng.integers(0, len(scans) - length + 1))
    if length == 0:
        raise PipelineError(f"s{k:03d}: no base scans (sequence {base_id} has none)")
    return BaseWindow(base_id, start, scans[start : start + length])


def _read_base(ctx: StageContext, window: BaseWindow, strategy: PlacementStrategy) -> tuple[list[BaseScan], list, int]:
    """What each base scan keeps (the strategy's choice), its ValidMap, and the first id free for pasted
    objects: above every base pseudo-label id of the window, in both modes."""
    seq = ctx.dataset.sequence(window.sequence)
    labels = ctx.input("link").labels(window.sequence)
    ground = ground_group(ctx, window.sequence)
    valid_maps = ctx.input("validmap").maps(window.sequence)
    base, valid, top = [], [], 0
    for name, i in zip(window.scans, window.indices):
        track = labels.scan("track", i)
        top = max(top, int(track.max(initial=0)))
        base.append(strategy.base_scan(seq.points(name), track, ground.scan("ground", i), seq.pose(name)))
        valid.append(valid_maps.lookup(i))
    return base, valid, top + 1


def _object_snippets(ctx: StageContext, db, recorded: bool) -> ObjectSnippets:
    """The database's snippets in the frame the strategy reads them: object frame, or where they were
    recorded with the poses of the scans that saw them (read from their source sequences)."""
    if not recorded:
        return ObjectSnippets(db.boxes)
    sources = {q: ctx.dataset.sequence(q) for q in {key[0] for key in db.keys}}
    poses = [np.stack([sources[key[0]].pose(s) for s in scans]) for key, scans in zip(db.keys, db.scans)]
    return ObjectSnippets([db.recorded_boxes(j) for j in range(len(db))], poses, db.origins)


def _compose_args(base: BaseScan, t: int, placed: Placed, object_points, valid, p: SynthParams) -> tuple:
    """``compose_scan``'s arguments for scan t: the base scan, every placement, the line-of-sight options."""
    return (
        base.points,
        base.labels,
        base.pose,
        t,
        placed.placements,
        object_points,
        valid,
        p.occlusion_on,
        p.occlusion_margin,
    )


def _placement_rows(unit: str, scans: list[ComposedScan], placements: list, keys: list) -> dict[str, list]:
    """``placements.parquet``'s columns: one row per pasted object and scan it is in."""
    rows: dict[str, list] = {f.name: [] for f in PLACEMENTS_SCHEMA}
    for t, scan in enumerate(scans):
        for pl, f, ground_z in scan.pasted:
            src_seq, src_obj = keys[pl.source]
            b = pl.boxes[f]
            values = {
                "synthetic_sequence": unit,
                "instance": pl.instance,
                "source_sequence": src_seq,
                "source_object": src_obj,
                "frame": f,
                "scan": t,
                "x": float(pl.position[0]),
                "y": float(pl.position[1]),
                "ground_z": ground_z,
                "yaw": pl.yaw,
                "scale": pl.scale,
                "box_x": float(b[0]),
                "box_y": float(b[1]),
                "box_length": float(b[2]),
                "box_width": float(b[3]),
                "box_yaw": float(b[4]),
                "n_points": int(scan.n_per_group[pl.instance - placements[0].instance + 1]),
            }
            for key, v in values.items():
                rows[key].append(v)
    return rows


def _write(out_dir: Path, scans: list[ComposedScan], rows: dict[str, list], attrs: dict) -> None:
    """``scans.zarr`` (the scans concatenated, ragged) and ``placements.parquet``."""
    write_ragged(
        out_dir / SCANS,
        {
            "points": np.concatenate([s.points for s in scans]),
            "label": np.concatenate([s.labels for s in scans]),
            "synthetic": np.concatenate([s.synthetic for s in scans]),
        },
        offsets_from_counts([len(s.points) for s in scans]),
        attrs,
    )
    write_table(out_dir / PLACEMENTS_TABLE, rows, PLACEMENTS_SCHEMA)


def _unit_stats(
    p: SynthParams, window: BaseWindow, n_database: int, placed: Placed, scans: list[ComposedScan], rows: dict
) -> dict:
    """The unit record's stats: what was tried, accepted and rejected, and the counts per scan."""
    counts = [len(s.points) for s in scans]
    n_pasted = [int(s.synthetic.sum()) for s in scans]
    present = np.bincount(np.asarray(rows["scan"], np.int64), minlength=window.length)
    return {
        "mode": p.mode,
        "base_sequence": window.sequence,
        "base_start": window.start,
        "n_scans": window.length,
        "n_database": n_database,
        "n_sampled": placed.n_sampled,
        "n_accepted": len(placed.placements),
        "rejected": placed.reasons,
        "notes": placed.notes,
        "hidden_base_points": sum(s.hidden_base for s in scans),
        "hidden_pasted_points": sum(s.hidden_pasted for s in scans),
        "pasted_points": int(sum(n_pasted)),
        "points": int(sum(counts)),
        "per_scan": {
            # paper mode: objects tried for entry at each scan, entries accepted at each scan
            "requested": placed.requested.tolist() if placed.requested is not None else None,
            "accepted": placed.accepted.tolist() if placed.accepted is not None else None,
            "objects": present.tolist(),  # objects in each scan (placed there, visible or not)
            "pasted_points": n_pasted,
            "points": counts,
        },
    }


TREE_ENTRIES = ("velodyne", "labels", "poses.txt", "calib.txt", "times.txt")  # what tree_files puts in a sequence


def tree_files(ctx: StageContext, units: list[str], names: dict[str, str]) -> Iterator[tuple[str, str, bytes]]:
    """``(folder, file name, bytes)`` of each synthetic sequence ``unit`` as a SemanticKITTI tree under
    ``sequences/<names[unit]>/``: velodyne/*.bin ((N, 4) little-endian float32, the scan as ``train``
    reads it), labels/*.label (exact ground truth of the pasted objects, semantic 10, instance in the
    high bits; base points 0 = unlabeled), poses.txt (camera frame, relative to the first scan),
    calib.txt (the base sequence's Tr), times.txt (the base scans' times), a sequence at a time."""
    from ..data.semantickitti import metadata_files, read_calib_tr
    from ..sim.writer import SIM_TR

    synthetic = SynthReader(ctx.artifact).dataset(units)
    for unit in units:
        seq = synthetic.sequence(unit)
        base = ctx.dataset.sequence(seq.group.attrs["base_sequence"])
        calib = getattr(base, "dir", None)
        tr = read_calib_tr(calib / "calib.txt") if calib is not None and (calib / "calib.txt").is_file() else SIM_TR
        d = f"sequences/{check_name(names[unit], 'sequence name')}"
        for scan in seq.scan_ids:
            name = check_name(scan, "scan name", d)
            yield f"{d}/velodyne", f"{name}.bin", seq.points(scan).astype("<f4").tobytes()
            yield f"{d}/labels", f"{name}.label", seq.labels(scan).astype("<u4").tobytes()
        times = np.array([base.time(s) for s in seq.group.attrs["base_scans"]])
        for name, data in metadata_files(seq.poses(), times, tr).items():
            yield d, name, data
