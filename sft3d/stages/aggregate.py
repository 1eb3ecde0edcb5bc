"""Stage ``aggregate``: windows of scans in the sequence frame → 4D grid cells and the point → cell map.

Per window ``<seq>/w<k>``: ``points.zarr`` (ragged over the window's scans: ``cell`` (N,) int32, the
point's non-ground cell or −1 for points in ground cells) and ``cells.zarr`` (the non-ground cells:
``xyzt`` (C, 4) float32 — x, y, z metres in the sequence frame (z × z_scale) and t = mean frame ×
time_scale —, ``ego`` (C,) bool within the ego filter, ``n_points`` (C,) int32).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from ..errors import ConfigError, InputError, Sft3dError
from ..io.ragged import RaggedGroup, offsets_from_counts, write_ragged
from ..ops.voxel import GridRangeError, cells_from_keys, elliptic_ego_distance, grid_reach, pack_keys, point_cells
from ..ops.windows import window_bounds
from ..params import StageParams
from ..pipeline.stage import Reader, Stage, StageContext
from .common import ground_group, parse_window_unit, to_frame, window_units


class AggregateParams(StageParams):
    """Windows of scans in the sequence frame, grouped into 4D cells (the reference's grid_sample).

    Every point (ground included) goes into a cell; a cell's ground flag and ego distance are those
    of its first point, as in the reference.

    Bounds: a window holds every point of its scans in memory (40 KITTI scans ≈ 5 M points; the bound
    of 1,000 scans ≈ 125 M), cells are at least 1 cm (finer than any LiDAR's range noise; the packed
    cell keys hold z within ±41 m and x, y within ±10 km at 1 cm), distances within 100 m of the sensor."""

    window: int = Field(40, ge=1, le=1000)  # scans per window
    stride: int = Field(40, ge=1, le=1000)  # scans between window starts (< window: overlapping windows)
    voxel: float = Field(0.05, ge=0.01, le=100)  # metres, x, y and z
    frames_per_cell: int = Field(5, ge=1, le=1000)
    time_scale: float = Field(0.03, ge=0, le=100)  # the 4th coordinate is (mean frame index in the window) × time_scale
    # z of the cell means is multiplied by this for clustering, after gridding on raw metres (nuScenes: 0.25)
    z_scale: float = Field(1.0, gt=0, le=100)
    # non-ground cells nearer the sensor than this (metres of ‖((x − ego_center_x) · ego_x_scale, y)‖,
    # sensor frame) are the ego vehicle: SemanticKITTI's ellipse; nuScenes' preset is a 2 m circle; 0: off
    ego_radius: float = Field(2.2, ge=0, le=100)
    ego_center_x: float = Field(0.5, ge=-100, le=100)
    ego_x_scale: float = Field(0.75, gt=0, le=100)
    # False: no grid, every point is its own cell (TARL-Seg's full-resolution clustering)
    grid: bool = True
    # "sequence": the sequence frame (the reference's); "last": the frame of the window's last scan (TARL)
    frame: Literal["sequence", "last"] = "sequence"


def _grid_error(e: GridRangeError, pts: np.ndarray, p: AggregateParams, scan_file: Path) -> Sft3dError:
    """Who is to blame for a point beyond the cell grid: the parameters when even the scan's own points
    (sensor frame) or the window's frames do not fit, else the scan's pose (the points fit the grid
    at the sensor, the pose carries them out of it: not in metres, or far from the sequence's start)."""
    if e.axis == "time":
        return ConfigError(
            f"aggregate.window={p.window} with aggregate.frames_per_cell={p.frames_per_cell}: {e} "
            f"(a window of at most {int(e.reach)} scans at this frames_per_cell, or a larger frames_per_cell)"
        )
    near = np.abs(pts[:, :3]).max(axis=0).astype(np.float64)  # per axis, in the sensor frame
    axis = "xyz".index(e.axis)
    if near[axis] > e.reach:
        need = float((near / grid_reach(1.0, p.frames_per_cell)[:3]).max())  # the voxel every axis fits
        return ConfigError(
            f"aggregate.voxel={p.voxel:g}: the cell grid reaches only ±{e.reach:.3g} m in {e.axis}, and "
            f"{scan_file} has points {near[axis]:.1f} m from the sensor: a larger aggregate.voxel (this scan "
            f"alone needs about {need:.2g} m or more)"
        )
    return InputError(scan_file, f"{e} (is the pose in metres?)")


POINTS = "points.zarr"
CELLS = "cells.zarr"


class AggregateReader(Reader):
    """Per window unit: ``points.zarr`` (``cell`` (N,) int32 point → non-ground cell, −1 in ground cells;
    attrs ``start``, ``end``, ``scans``) and ``cells.zarr`` (the non-ground cells: ``xyzt``, ``ego``,
    ``n_points``)."""

    def points(self, unit: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(unit) / POINTS)

    def cells(self, unit: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(unit) / CELLS)


class AggregateStage(Stage):
    name = "aggregate"
    upstream = ("ground",)
    code_version = 3  # 3: grid keys on raw z (z_scale only scales the cell means)
    Params = AggregateParams
    Reader = AggregateReader
    description = "windows of scans in one frame, grouped into 4D cells"

    def units(self, ctx: StageContext) -> list[str]:
        return window_units(ctx, ctx.params.window, ctx.params.stride)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: AggregateParams = ctx.params
        seq_id, k = parse_window_unit(unit)
        g = ground_group(ctx, seq_id)
        scans = list(g.attrs["scans"])
        start, end = window_bounds(len(scans), p.window, p.stride)[k]
        seq = ctx.dataset.sequence(seq_id)
        # "last": every scan in the frame of the window's last scan (rigid, so clusters are the same)
        to_window = np.linalg.inv(seq.pose(scans[end - 1])) if p.frame == "last" else np.eye(4)
        origin = (to_window @ seq.pose(scans[start]))[:3, 3]
        keys, rel, frames, ground, ego_d, counts = [], [], [], [], [], []
        for i in range(start, end):
            pts = seq.points(scans[i])
            mask = g.scan("ground", i)  # this window's scans only, not the sequence's whole mask
            if len(mask) != len(pts):
                raise InputError(seq.scan_file(scans[i]), f"{len(pts)} points but the ground artifact has {len(mask)}")
            xyz = to_frame(pts, to_window @ seq.pose(scans[i]))
            frame = np.full(len(pts), i - start, dtype=np.int16)
            try:
                keys.append(pack_keys(xyz, frame, p.voxel, p.frames_per_cell))
            except GridRangeError as e:
                raise _grid_error(e, pts, p, seq.scan_file(scans[i])) from None
            # float32 relative to the window origin: 60 MB instead of 120 for 5 M points, µm precision
            rel.append((xyz - origin).astype(np.float32))
            frames.append(frame)
            ground.append(mask)
            ego_d.append(
                elliptic_ego_distance(pts[:, :2].astype(np.float64), p.ego_center_x, p.ego_x_scale).astype(np.float32)
            )
            counts.append(len(pts))
        if sum(counts) == 0:
            raise InputError(seq.scan_file(scans[start]).parent, f"window {unit} has no points")
        if p.grid:
            cells = cells_from_keys(
                np.concatenate(keys), np.concatenate(rel), np.concatenate(frames), p.time_scale, p.z_scale, origin
            )
        else:
            cells = point_cells(np.concatenate(rel), np.concatenate(frames), p.time_scale, p.z_scale, origin)
        ground_pts = np.concatenate(ground)
        cell_ground = ground_pts[cells.first]  # the reference's rule: the first point decides
        cell_ego = (
            (np.concatenate(ego_d)[cells.first] < p.ego_radius)
            if p.ego_radius > 0
            else np.zeros(len(cells.first), bool)
        )
        keep = ~cell_ground
        ng_index = np.full(len(keep), -1, dtype=np.int64)
        ng_index[keep] = np.arange(int(keep.sum()))
        point_cell = ng_index[cells.point_cell].astype(np.int32)
        attrs = {
            "stage": self.name,
            "sequence": seq_id,
            "window": k,
            "start": start,
            "end": end,
            "scans": scans[start:end],
            "fingerprint": ctx.artifact.fp,
        }
        write_ragged(out_dir / POINTS, {"cell": point_cell}, offsets_from_counts(counts), attrs)
        n_ng = int(keep.sum())
        write_ragged(
            out_dir / CELLS,
            {"xyzt": cells.xyzt[keep], "ego": cell_ego[keep], "n_points": cells.count[keep].astype(np.int32)},
            np.array([0, n_ng], dtype=np.int64),
            attrs,
        )
        return {
            "n_scans": end - start,
            "n_points": int(sum(counts)),
            "n_cells": int(len(keep)),
            "n_nonground_cells": n_ng,
            "n_ego_cells": int(cell_ego[keep].sum()),
        }

    def summarize(self, ctx, unit_stats):
        keys = ("n_scans", "n_points", "n_cells", "n_nonground_cells", "n_ego_cells")
        out = {k: int(sum(s[k] for s in unit_stats.values())) for k in keys}
        out["n_windows"] = len(unit_stats)
        return out
