"""Stage ``cluster``: HDBSCAN on each window's non-ground cells → window-local segment ids per point.

Per window: ``segments.zarr`` (ragged over the window's scans: ``segment`` (N,) int32 — ground 0,
noise −1, segments 1..K by decreasing size; fewer than ``min_points`` points over the window → −1)
and ``segments.parquet`` (one row per segment).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..config import ClusterParams
from ..io.ragged import RaggedGroup, write_ragged
from ..io.tables import SEGMENTS_SCHEMA, read_table, write_table
from ..ops.clustering import cluster_cells
from ..ops.segments import order_by_size
from ..ops.windows import nearest_window
from ..pipeline.stage import Stage, StageContext
from .aggregate import CELLS, POINTS
from .common import parse_window_unit, size_histogram, window_units

SEGMENTS = "segments.zarr"
SEGMENTS_TABLE = "segments.parquet"


def window_labels(cell_labels: np.ndarray, cell_ego: np.ndarray, point_cell: np.ndarray, min_points: int) -> np.ndarray:
    """Per-point window labels from per-cell cluster labels (−1 noise, 0..K−1).

    Ego cells become noise after clustering (the reference clusters them, then drops them); points
    in ground cells (point_cell −1) are ground (0); segments are renumbered by size.
    """
    seg = np.where(cell_ego, -1, np.where(cell_labels >= 0, cell_labels + 1, -1)).astype(np.int64)
    per_point = np.where(point_cell < 0, 0, seg[np.maximum(point_cell, 0)])
    return order_by_size(per_point, min_points)


class ClusterStage(Stage):
    name = "cluster"
    upstream = ("aggregate",)
    code_version = 1
    Params = ClusterParams
    description = "HDBSCAN on the 4D cells of each window"

    def units(self, ctx: StageContext) -> list[str]:
        agg = ctx.upstream_params["aggregate"]
        return window_units(ctx, agg.window, agg.stride)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ClusterParams = ctx.params
        agg = ctx.upstream_artifact("aggregate").unit_dir(unit)
        cells = RaggedGroup(agg / CELLS)
        points = RaggedGroup(agg / POINTS)
        X = cells["xyzt"]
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
            "segment_point_share": round(sum(s["n_segment_points"] for s in unit_stats.values())
                                         / max(1, sum(s["n_points"] for s in unit_stats.values())), 6),
        }

    def inspect_extra(self, artifact, units):
        """Segment size histogram (points per segment over its window)."""
        tables = [read_table(artifact.unit_dir(u) / SEGMENTS_TABLE) for u in units]
        sizes = np.concatenate([t.column("n_points").to_numpy() for t in tables]) if tables else np.zeros(0)
        return {"segment_sizes": size_histogram(sizes, (50, 100, 200, 500, 1000, 2000, 5000, 10000, 50000))}

    def scan_values(self, artifact, units):
        """Window-local ids, offset per window by the largest id of the sequence's earlier windows (as
        the reference evaluates unlinked runs), so that ids of different windows never collide.
        With overlapping windows each scan comes from the window whose centre is nearest."""
        by_seq: dict[str, list[str]] = {}
        for u in units:
            by_seq.setdefault(parse_window_unit(u)[0], []).append(u)
        for seq_id, wins in by_seq.items():
            wins.sort(key=lambda u: parse_window_unit(u)[1])
            # window bounds and id offsets from the small arrays only; segments one window at a time
            shift, offsets, bounds = 0, [], []
            for u in wins:
                g = RaggedGroup(artifact.unit_dir(u) / SEGMENTS)
                bounds.append((int(g.attrs["start"]), int(g.attrs["end"])))
                offsets.append(shift)
                shift += read_table(artifact.unit_dir(u) / SEGMENTS_TABLE).num_rows  # ids are 1..K
            nearest = [nearest_window(bounds, s) for s in range(bounds[-1][1])]
            for k, u in enumerate(wins):
                g = RaggedGroup(artifact.unit_dir(u) / SEGMENTS)
                for s in range(bounds[k][0], bounds[k][1]):
                    if nearest[s] != k:
                        continue
                    i = s - bounds[k][0]
                    v = g.scan("segment", i).astype(np.int64)
                    v = np.where(v > 0, v + offsets[k], v)
                    yield seq_id, g.attrs["scans"][i], v.astype(np.int32)


def keep_largest(labels: np.ndarray, n: int) -> np.ndarray:
    """Only the ``n`` largest clusters (by cells) stay; the others become noise."""
    if labels.max(initial=-1) < 0:
        return labels
    counts = np.bincount(labels[labels >= 0])
    order = np.lexsort((np.arange(len(counts)), -counts))
    keep = np.zeros(len(counts), dtype=bool)
    keep[order[:n]] = True
    return np.where((labels >= 0) & keep[np.maximum(labels, 0)], labels, -1)


def segment_rows(seq_id: str, window: int, seg: np.ndarray, offsets: np.ndarray, scans: list[str]) -> dict[str, list]:
    """Rows of the segments table from per-point labels of one window."""
    rows: dict[str, list] = {f.name: [] for f in SEGMENTS_SCHEMA}
    if not (seg > 0).any():
        return rows
    n_scan_total = len(offsets) - 1
    scan_of_point = np.repeat(np.arange(n_scan_total), np.diff(offsets))
    m = seg > 0
    counts_all = np.bincount(seg[m])
    ids = np.flatnonzero(counts_all)
    counts = counts_all[ids]
    # (segment, scan) pairs present, through one packed integer per point
    present = np.unique(seg[m].astype(np.int64) * n_scan_total + scan_of_point[m])
    p_seg, p_scan = present // n_scan_total, present % n_scan_total
    first = np.full(ids.max() + 1, np.iinfo(np.int64).max)
    last = np.full(ids.max() + 1, -1)
    np.minimum.at(first, p_seg, p_scan)
    np.maximum.at(last, p_seg, p_scan)
    n_scans = np.bincount(p_seg, minlength=ids.max() + 1)
    for sid, c in zip(ids.tolist(), counts.tolist()):
        rows["sequence"].append(seq_id)
        rows["window"].append(window)
        rows["segment"].append(sid)
        rows["n_points"].append(c)
        rows["n_scans"].append(int(n_scans[sid]))
        rows["first_scan"].append(scans[int(first[sid])])
        rows["last_scan"].append(scans[int(last[sid])])
    return rows
