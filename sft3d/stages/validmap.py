"""Stage ``validmap``: per scan, the BEV cells (sequence frame) that hold ground points, and their
ground height — where synthetic objects may stand.

Per sequence: ``validmap.zarr`` (ragged over scans: ``cell`` (M, 2) int32 cell indices
floor(xy / cell), ``height`` (M,) float32 mean ground z in metres, sequence frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import ValidMapParams
from ..io.ragged import RaggedGroup, offsets_from_counts, write_ragged
from ..ops.bev import pack_cells, unpack_cells
from ..pipeline.stage import Stage, StageContext
from .common import ground_group, to_frame

GROUP = "validmap.zarr"


def ground_cells(xyz: np.ndarray, cell: float, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) int32 cells and (M,) float32 mean heights of (N, 3) ground points."""
    if len(xyz) == 0:
        return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
    u, inv, counts = np.unique(pack_cells(np.floor(xyz[:, :2] / cell)), return_inverse=True, return_counts=True)
    height = np.bincount(inv, weights=xyz[:, 2]) / counts
    ok = counts >= min_points
    cells = unpack_cells(u)[ok]
    return cells.astype(np.int32), height[ok].astype(np.float32)


class ValidMapLookup:
    """Fast membership and height queries on one scan's valid cells."""

    def __init__(self, cells: np.ndarray, height: np.ndarray, cell: float):
        self.cell = cell
        self.cells = cells
        keys = pack_cells(cells)
        order = np.argsort(keys)
        self.keys = keys[order]
        self.height = height[order]

    def query(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(valid (n,) bool, height (n,) float, NaN where invalid) at (n, 2) positions."""
        xy = np.atleast_2d(xy)
        if len(self.keys) == 0:
            return np.zeros(len(xy), bool), np.full(len(xy), np.nan)
        k = pack_cells(np.floor(xy / self.cell))
        pos = np.minimum(np.searchsorted(self.keys, k), len(self.keys) - 1)
        valid = self.keys[pos] == k
        return valid, np.where(valid, self.height[pos], np.nan)

    def centers(self) -> np.ndarray:
        """(M, 2) centres of the valid cells."""
        return (self.cells.astype(np.float64) + 0.5) * self.cell


def read_validmap(artifact, seq_id: str) -> tuple[RaggedGroup, float]:
    g = RaggedGroup(artifact.unit_dir(seq_id) / GROUP)
    return g, float(g.attrs["cell"])


def lookup(g: RaggedGroup, i: int, cell: float) -> ValidMapLookup:
    return ValidMapLookup(g.scan("cell", i), g.scan("height", i), cell)


class ValidMapStage(Stage):
    name = "validmap"
    upstream = ("ground",)
    code_version = 1
    Params = ValidMapParams
    description = "BEV cells with ground per scan, and their ground height"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ValidMapParams = ctx.params
        g = ground_group(ctx, unit)
        scans = list(g.attrs["scans"])
        seq = ctx.dataset.sequence(unit)
        cells, heights, counts = [], [], []
        for i, scan in enumerate(scans):
            xyz = to_frame(seq.points(scan)[g.scan("ground", i)], seq.pose(scan))  # ground points only
            c, h = ground_cells(xyz, p.cell, p.min_points)
            cells.append(c)
            heights.append(h)
            counts.append(len(c))
        write_ragged(out_dir / GROUP, {"cell": np.concatenate(cells), "height": np.concatenate(heights)},
                     offsets_from_counts(counts),
                     {"stage": self.name, "sequence": unit, "scans": scans, "cell": p.cell, "fingerprint": ctx.artifact.fp})
        empty = [scans[i] for i, n in enumerate(counts) if n == 0]
        return {"n_scans": len(scans), "valid_cells_per_scan": round(float(np.mean(counts)), 1),
                "valid_area_m2_per_scan": round(float(np.mean(counts)) * p.cell ** 2, 1), "scans_without_ground": empty}

    def summarize(self, ctx, unit_stats):
        return {"n_scans": sum(s["n_scans"] for s in unit_stats.values()),
                "scans_without_ground": sum(len(s["scans_without_ground"]) for s in unit_stats.values()),
                "valid_area_m2_per_scan": round(float(np.mean([s["valid_area_m2_per_scan"] for s in unit_stats.values()])), 1)}
