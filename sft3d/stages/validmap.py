"""Stage ``validmap``: per scan, the BEV cells (sequence frame) that hold ground points, and their
ground height — where synthetic objects may stand.

Per sequence: ``validmap.zarr`` (ragged over scans: ``cell`` (M, 2) int32 cell indices
floor(xy / cell), ``height`` (M,) float32 mean ground z in metres, sequence frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from ..io.ragged import RaggedGroup, RaggedWriter
from ..ops.validmap import ValidMapLookup, ground_cells
from ..params import StageParams
from ..pipeline.stage import Reader, Stage, StageContext
from .common import ground_group, to_frame


class ValidMapParams(StageParams):
    """BEV grid per scan in the sequence frame; a cell is valid when it holds ground points.

    0.5 m: at 20–30 m a 64-beam scan's ground rings are ~0.5–1 m apart, so finer cells leave the
    road riddled with holes between rings, and coarser ones smear curbs and road edges. Bounds: cells
    of 1 cm (finer than any LiDAR's range noise) to 100 m, point counts within a scan's (≤ 10 M)."""

    cell: float = Field(0.5, ge=0.01, le=100)  # metres
    min_points: int = Field(1, ge=1, le=10_000_000)  # ground points for a cell to be valid


GROUP = "validmap.zarr"


class ValidMapReader(Reader):
    """Per sequence: ``validmap.zarr`` (``cell`` (M, 2) int32 valid BEV cells and ``height`` (M,) float32
    mean ground height, ragged over the kept scans; attrs ``scans``, ``cell`` (metres))."""

    def group(self, seq_id: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(seq_id) / GROUP)

    def maps(self, seq_id: str) -> SequenceValidMaps:
        return SequenceValidMaps(self.group(seq_id))


class SequenceValidMaps:
    """One sequence's valid maps, opened once: ``lookup(i)`` for scan index ``i``."""

    def __init__(self, group: RaggedGroup):
        self.group = group
        self.cell = float(group.attrs["cell"])
        self.scans = list(group.attrs["scans"])

    def lookup(self, i: int) -> ValidMapLookup:
        return ValidMapLookup(self.group.scan("cell", i), self.group.scan("height", i), self.cell)


class ValidMapStage(Stage):
    name = "validmap"
    upstream = ("ground",)
    code_version = 1
    Params = ValidMapParams
    Reader = ValidMapReader
    description = "BEV cells with ground per scan, and their ground height"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ValidMapParams = ctx.params
        g = ground_group(ctx, unit)
        scans = list(g.attrs["scans"])
        seq = ctx.dataset.sequence(unit)
        # streamed scan by scan (a sequence's cells grow with its length: 11 M cells at 4,541 scans),
        # the same files as writing them whole
        writer = RaggedWriter(
            out_dir / GROUP,
            None,
            {"cell": (np.int32, (2,)), "height": (np.float32, ())},
            {"stage": self.name, "sequence": unit, "scans": scans, "cell": p.cell, "fingerprint": ctx.artifact.fp},
            as_whole=True,
        )
        counts = []
        for i, scan in enumerate(scans):
            xyz = to_frame(seq.points(scan)[g.scan("ground", i)], seq.pose(scan))  # ground points only
            c, h = ground_cells(xyz, p.cell, p.min_points)
            writer.add(cell=c, height=h)
            counts.append(len(c))
        writer.close()
        empty = [scans[i] for i, n in enumerate(counts) if n == 0]
        return {
            "n_scans": len(scans),
            "valid_cells_per_scan": round(float(np.mean(counts)), 1),
            "valid_area_m2_per_scan": round(float(np.mean(counts)) * p.cell**2, 1),
            "scans_without_ground": empty,
        }

    def summarize(self, ctx, unit_stats):
        return {
            "n_scans": sum(s["n_scans"] for s in unit_stats.values()),
            "scans_without_ground": sum(len(s["scans_without_ground"]) for s in unit_stats.values()),
            "valid_area_m2_per_scan": round(
                float(np.mean([s["valid_area_m2_per_scan"] for s in unit_stats.values()])), 1
            ),
        }
