"""Stage ``validmap``: per scan, the BEV cells (sequence frame) that hold ground points, and their
ground height — where synthetic objects may stand.

Per unit: ``validmap.zarr`` (ragged over scans: ``cell`` (M, 2) int32 cell indices
floor(xy / cell), ``height`` (M,) float32 mean ground z in metres, sequence frame). A unit is a whole
sequence, or with ``chunk_scans = N`` one of the chunks of ≤ N consecutive scans of a longer sequence
(``00/c0003``, as ground's chunks): every scan's map depends on that scan alone, so the chunks that
``ValidMapReader.maps`` composes hold exactly the whole-sequence values.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from ..io.ragged import RaggedGroup, RaggedParts, RaggedWriter
from ..ops.validmap import ValidMapLookup, ground_cells
from ..params import StageParams
from ..pipeline.stage import Stage, StageContext
from .common import (
    ChunkedReader,
    chunk_range,
    chunk_units,
    ground_group,
    parse_unit,
    ragged_sequence,
    to_frame,
)


class ValidMapParams(StageParams):
    """BEV grid per scan in the sequence frame; a cell is valid when it holds ground points.

    0.5 m: at 20–30 m a 64-beam scan's ground rings are ~0.5–1 m apart, so finer cells leave the
    road riddled with holes between rings, and coarser ones smear curbs and road edges. Bounds: cells
    of 1 cm (finer than any LiDAR's range noise) to 100 m, point counts within a scan's (≤ 10 M)."""

    cell: float = Field(0.5, ge=0.01, le=100)  # metres
    min_points: int = Field(1, ge=1, le=10_000_000)  # ground points for a cell to be valid
    # Scans per unit: 0 runs each sequence in one unit; N > 0 splits a sequence of more than N kept
    # scans into ceil(S / N) units of consecutive scans (as ground.chunk_scans does), the same maps
    chunk_scans: int = Field(0, ge=0, le=1_000_000)

    # added after artifacts were made: at this value every sequence is one unit, as before
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"chunk_scans": 0}


GROUP = "validmap.zarr"


class ValidMapReader(ChunkedReader):
    """Per unit: ``validmap.zarr`` (``cell`` (M, 2) int32 valid BEV cells and ``height`` (M,) float32
    mean ground height, ragged over the unit's scans; attrs ``scans``, ``cell`` (metres), a chunk's
    ``chunk``). ``group`` and ``maps`` read a whole sequence, whether it is one unit or several chunks."""

    UNIT_FILE = GROUP

    def group(self, seq_id: str) -> RaggedGroup | RaggedParts:
        """A sequence's maps over its kept scans (a chunked sequence's units composed in order)."""
        return ragged_sequence([self.unit_dir(u) / GROUP for u in self.units_of(seq_id)])

    def maps(self, seq_id: str) -> SequenceValidMaps:
        return SequenceValidMaps(self.group(seq_id))


class SequenceValidMaps:
    """One sequence's valid maps, opened once: ``lookup(i)`` for scan index ``i``."""

    def __init__(self, group: RaggedGroup | RaggedParts):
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
        return chunk_units(ctx, ctx.params.chunk_scans)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ValidMapParams = ctx.params
        seq_id = parse_unit(unit)[0]
        g = ground_group(ctx, seq_id)
        all_scans = list(g.attrs["scans"])
        start, end, chunk_attrs = chunk_range(unit, len(all_scans), p.chunk_scans)
        scans = all_scans[start:end]
        seq = ctx.dataset.sequence(seq_id)
        # streamed scan by scan (a sequence's cells grow with its length: 11 M cells at 4,541 scans),
        # the same files as writing them whole
        attrs = {"stage": self.name, "sequence": seq_id, "scans": scans, "cell": p.cell, "fingerprint": ctx.artifact.fp}
        writer = RaggedWriter(
            out_dir / GROUP,
            None,
            {"cell": (np.int32, (2,)), "height": (np.float32, ())},
            {**attrs, **chunk_attrs},
            as_whole=True,
        )
        counts = []
        for i, scan in enumerate(scans, start):
            xyz = to_frame(seq.points(scan)[g.scan("ground", i)], seq.pose(scan))  # ground points only
            c, h = ground_cells(xyz, p.cell, p.min_points)
            writer.add(cell=c, height=h)
            counts.append(len(c))
        writer.close()
        empty = [scans[i] for i, n in enumerate(counts) if n == 0]
        stats: dict[str, Any] = {
            "n_scans": len(scans),
            "valid_cells_per_scan": round(float(np.mean(counts)), 1),
            "valid_area_m2_per_scan": round(float(np.mean(counts)) * p.cell**2, 1),
            "scans_without_ground": empty,
        }
        if chunk_attrs:  # a chunk's exact count, so that the summary is the whole sequence's
            stats.update(chunk_attrs, valid_cells=int(sum(counts)))
        return stats

    def summarize(self, ctx, unit_stats):
        return {
            "n_scans": sum(s["n_scans"] for s in unit_stats.values()),
            "scans_without_ground": sum(len(s["scans_without_ground"]) for s in unit_stats.values()),
            "valid_area_m2_per_scan": round(float(np.mean(_area_per_scan(unit_stats, ctx.params.cell))), 1),
        }


def _area_per_scan(unit_stats: dict[str, dict], cell: float) -> list[float]:
    """Each sequence's valid area per scan (m²), in unit order: a whole sequence's unit says it, a
    chunked sequence's is its chunks' cells over its scans (what its whole-sequence unit computes)."""
    per_seq: dict[str, list[dict]] = {}
    for unit, s in unit_stats.items():
        per_seq.setdefault(parse_unit(unit)[0], []).append(s)
    areas = []
    for parts in per_seq.values():
        if "chunk" not in parts[0]:
            areas.append(parts[0]["valid_area_m2_per_scan"])
            continue
        n = sum(s["n_scans"] for s in parts)
        areas.append(round(float(sum(s["valid_cells"] for s in parts) / n) * cell**2, 1))
    return areas
