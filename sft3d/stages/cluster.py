"""Stage ``cluster``: HDBSCAN on each window's non-ground cells → window-local segment ids per point.

Per window: ``segments.zarr`` (ragged over the window's scans: ``segment`` (N,) int32 — ground 0,
noise −1, segments 1..K by decreasing size; fewer than ``min_points`` points over the window → −1)
and ``segments.parquet`` (one row per segment).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from ..io.ragged import RaggedGroup, write_ragged
from ..io.tables import SEGMENTS_SCHEMA, read_table, write_table
from ..ops.clustering import cluster_cells
from ..ops.segments import keep_largest, segment_rows, window_labels
from ..ops.windows import nearest_window
from ..params import StageParams
from ..pipeline.stage import Reader, Stage, StageContext
from .common import parse_window_unit, refuse_unless_it_fits, size_histogram, window_units


class ClusterParams(StageParams):
    """HDBSCAN on a window's non-ground cells.

    method: "sft3d" (exact minimum spanning tree + the library's condensed-tree rules, in numba: the
    same clustering as exact hdbscan, >10× faster: docs/results/notes/pseudolabels.md), "hdbscan" (the library, exact tree),
    "hdbscan-approx" (the library's default approximate tree, which the original scripts ran) or
    "fast_hdbscan".

    Bounds: a window has at most a few million cells; the "sft3d" method holds ``knn`` + 1 neighbours
    of every cell (20 bytes each: 1,000 neighbours of 1 M cells is 20 GB, checked against the memory
    free before the search), and the library methods' cost grows with ``min_samples`` and ``leaf_size``."""

    method: Literal["sft3d", "hdbscan", "hdbscan-approx", "fast_hdbscan"] = "sft3d"
    min_cluster_size: int = Field(300, ge=2, le=10_000_000)  # cells
    min_samples: int = Field(1, ge=1, le=1000)
    min_points: int = Field(50, ge=0, le=100_000_000)  # segments with fewer points over the window become noise (−1)
    knn: int = Field(
        6, ge=1, le=1000
    )  # neighbours per cell that resolve most of the spanning tree's searches ("sft3d"; measured fastest)
    max_segments: int = Field(
        0, ge=0, le=10_000_000
    )  # keep only this many largest clusters (by cells) per window; 0 keeps all (TARL: 50)
    # KD-tree leaf size of the hdbscan library methods, as in the reference
    leaf_size: int = Field(100, ge=1, le=100_000)


SEGMENTS = "segments.zarr"
SEGMENTS_TABLE = "segments.parquet"


# Bytes per neighbour of every cell in the search: "sft3d" holds float64 distances and int64 indices
# (scipy's cKDTree.query) and an int32 copy of the indices; the hdbscan library's core distances the
# first two
NEIGHBOUR_BYTES = {"sft3d": 8 + 8 + 4, "hdbscan": 8 + 8, "hdbscan-approx": 8 + 8, "fast_hdbscan": 8 + 8}


def _check_neighbour_memory(unit: str, n_cells: int, p: ClusterParams) -> None:
    """Refuse a neighbour search that cannot fit (``knn`` + 1 neighbours of every cell), with one line."""
    key, k = ("knn", p.knn) if p.method == "sft3d" else ("min_samples", p.min_samples)
    need = n_cells * (min(k, max(n_cells - 1, 0)) + 1) * NEIGHBOUR_BYTES[p.method]
    refuse_unless_it_fits(
        need, f"cluster.{key}={k}: the neighbours of window {unit}'s {n_cells:,} cells", f"lower cluster.{key}"
    )


class ClusterReader(Reader):
    """Per window unit: ``segments.zarr`` (``segment`` (N,) int32 window-local ids: 0 ground, −1 noise,
    1..K by size; attrs ``start``, ``end``, ``scans``) and ``segments.parquet`` (one row per segment)."""

    def segments(self, unit: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(unit) / SEGMENTS)

    def table(self, unit: str):
        return read_table(self.unit_dir(unit) / SEGMENTS_TABLE)


class ClusterStage(Stage):
    name = "cluster"
    upstream = ("aggregate",)
    code_version = 1
    Params = ClusterParams
    Reader = ClusterReader
    description = "HDBSCAN on the 4D cells of each window"

    def units(self, ctx: StageContext) -> list[str]:
        agg = ctx.upstream_params["aggregate"]
        return window_units(ctx, agg.window, agg.stride)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ClusterParams = ctx.params
        agg = ctx.input("aggregate")
        cells = agg.cells(unit)
        points = agg.points(unit)
        X = cells["xyzt"]
        _check_neighbour_memory(unit, len(X), p)
        t0 = time.perf_counter()
        labels = cluster_cells(X, p.method, p.min_cluster_size, p.min_samples, p.knn, p.leaf_size)
        cluster_s = time.perf_counter() - t0
        if p.max_segments > 0:
            labels = keep_largest(labels, p.max_segments)
        seg = window_labels(labels, cells["ego"], points["cell"], p.min_points)
        attrs = dict(points.attrs)
        attrs.update({"stage": self.name, "fingerprint": ctx.artifact.fp})
        write_ragged(out_dir / SEGMENTS, {"segment": seg}, points.offsets, attrs)
        seq_id, k = parse_window_unit(unit)
        rows = segment_rows(seq_id, k, seg, points.offsets, attrs["scans"])
        write_table(out_dir / SEGMENTS_TABLE, rows, SEGMENTS_SCHEMA)
        return {
            "n_cells": int(len(X)),
            "n_clusters": int(labels.max() + 1) if len(labels) else 0,
            "n_segments": int(seg.max()) if len(seg) and seg.max() > 0 else 0,
            "n_points": int(len(seg)),
            "n_segment_points": int((seg > 0).sum()),
            "n_noise_points": int((seg < 0).sum()),
            "timing": {"clustering_s": round(cluster_s, 3)},
        }

    def summarize(self, ctx, unit_stats):
        return {
            "n_windows": len(unit_stats),
            "n_segments": int(sum(s["n_segments"] for s in unit_stats.values())),
            "n_points": int(sum(s["n_points"] for s in unit_stats.values())),
            "segment_point_share": round(
                sum(s["n_segment_points"] for s in unit_stats.values())
                / max(1, sum(s["n_points"] for s in unit_stats.values())),
                6,
            ),
        }

    def inspect_extra(self, artifact, units):
        """Segment size histogram (points per segment over its window)."""
        reader = ClusterReader(artifact)
        tables = [reader.table(u) for u in units]
        sizes = np.concatenate([t.column("n_points").to_numpy() for t in tables]) if tables else np.zeros(0)
        return {"segment_sizes": size_histogram(sizes, (50, 100, 200, 500, 1000, 2000, 5000, 10000, 50000))}

    def scan_values(self, artifact, units):
        """Window-local ids, offset per window by the largest id of the sequence's earlier windows (as
        the reference evaluates unlinked runs), so that ids of different windows never collide.
        With overlapping windows each scan comes from the window whose centre is nearest."""
        reader = ClusterReader(artifact)
        by_seq: dict[str, list[str]] = {}
        for u in units:
            by_seq.setdefault(parse_window_unit(u)[0], []).append(u)
        for seq_id, wins in by_seq.items():
            wins.sort(key=lambda u: parse_window_unit(u)[1])
            # window bounds and id offsets from the small arrays only; segments one window at a time
            shift, offsets, bounds = 0, [], []
            for u in wins:
                g = reader.segments(u)
                bounds.append((int(g.attrs["start"]), int(g.attrs["end"])))
                offsets.append(shift)
                shift += reader.table(u).num_rows  # ids are 1..K
            nearest = [nearest_window(bounds, s) for s in range(bounds[-1][1])]
            for k, u in enumerate(wins):
                g = reader.segments(u)
                for s in range(bounds[k][0], bounds[k][1]):
                    if nearest[s] != k:
                        continue
                    i = s - bounds[k][0]
                    v = g.scan("segment", i).astype(np.int64)
                    v = np.where(v > 0, v + offsets[k], v)
                    yield seq_id, g.attrs["scans"][i], v.astype(np.int32)
