"""Stage ``objects``: the object database — linked tracks that look like objects, as temporal snippets.

Per sequence: ``objects.parquet`` (one row per object), ``object_frames.parquet`` (one row per
object frame) and ``points.zarr`` (the point pool, ragged over object frames: ``xyzi`` (P, 4) float32 —
x, y relative to the object's first-frame BEV box centre, z above the local ground, intensity).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from ..config.model import StageParams
from ..io.ragged import RaggedGroup, offsets_from_counts, write_ragged
from ..io.tables import OBJECT_FRAMES_SCHEMA, OBJECTS_SCHEMA, read_table, write_table
from ..ops.boxes import min_area_box
from ..pipeline.stage import Reader, Stage, StageContext
from .common import sequence_scans, size_histogram, to_frame


class ObjectsParams(StageParams):
    """Which linked tracks become object snippets.

    Defaults measured on 80 simulated scans against their ground truth (README): of 259 tracks with
    ≥ 3 frames, 63 are mostly things; extent ≤ 6 m, height 0.5–2.5 m keeps 97 tracks, 56 % of them
    things and 86 % of all things (extent ≤ 12 m: 45 % / 97 %; height ≤ 4 m: 45 % / 86 %)."""

    min_points: int = Field(30, ge=1)  # per frame
    min_frames: int = Field(3, ge=1)  # consecutive frames, each with min_points
    max_extent: float = Field(6.0, gt=0)  # metres, longest side of the BEV box in any frame (walls, buildings)
    max_height: float = Field(2.5, gt=0)  # metres above the local ground (trees, facades)
    min_height: float = Field(0.5, ge=0)  # metres: flatter segments are ground remnants, curbs, road markings

POOL = "points.zarr"
OBJECTS_TABLE = "objects.parquet"
FRAMES_TABLE = "object_frames.parquet"


class ObjectsReader(Reader):
    """Per sequence: ``objects.parquet`` (one row per object snippet), ``object_frames.parquet`` (one row
    per frame of a snippet: boxes, counts, ``pool_index``) and ``points.zarr`` (``xyzi`` (N, 4) float32
    points in the object frame, one ragged row per snippet frame)."""

    def objects(self, seq_id: str):
        return read_table(self.unit_dir(seq_id) / OBJECTS_TABLE)

    def frames(self, seq_id: str):
        return read_table(self.unit_dir(seq_id) / FRAMES_TABLE)

    def pool(self, seq_id: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(seq_id) / POOL)

    def database(self, sequences: list[str]) -> "Database":
        """Every snippet of these sequences, with its frames' boxes and point rows."""
        return Database(self, sequences)


class Database:
    """Every object snippet of the objects artifact: per object its frames' boxes and point rows."""

    def __init__(self, reader: "ObjectsReader", sequences: list[str]):
        self.keys: list[tuple[str, int]] = []
        self.boxes: list[np.ndarray] = []
        self.pool_rows: list[np.ndarray] = []
        self.pools: dict[str, RaggedGroup] = {}
        for seq_id in sequences:
            objects = reader.objects(seq_id).column("object").to_numpy()
            if len(objects) == 0:
                continue
            t = reader.frames(seq_id)
            col = {name: t.column(name).to_numpy() for name in
                   ("object", "frame", "box_x", "box_y", "box_length", "box_width", "box_yaw", "pool_index")}
            order = np.lexsort((col["frame"], col["object"]))
            obj_sorted = col["object"][order]
            cuts = np.flatnonzero(np.diff(obj_sorted)) + 1
            boxes = np.stack([col[c] for c in ("box_x", "box_y", "box_length", "box_width", "box_yaw")], 1)[order]
            rows = col["pool_index"][order]
            self.pools[seq_id] = reader.pool(seq_id)
            for ids, b, r in zip(np.split(obj_sorted, cuts), np.split(boxes, cuts), np.split(rows, cuts)):
                self.keys.append((seq_id, int(ids[0])))
                self.boxes.append(b.astype(np.float64))
                self.pool_rows.append(r)

    def __len__(self) -> int:
        return len(self.keys)

    def points(self, k: int, frame: int) -> np.ndarray:
        seq_id, _ = self.keys[k]
        return self.pools[seq_id].scan("xyzi", int(self.pool_rows[k][frame]))




@dataclass
class _Groups:
    order: np.ndarray  # indices that sort the labels
    starts: np.ndarray  # start of each label's run in that order
    counts: np.ndarray


def _groups(labels: np.ndarray) -> tuple[np.ndarray, _Groups]:
    """Distinct labels and where each one's elements are, in one sort (no per-label scan of the array)."""
    order = np.argsort(labels, kind="stable")
    sl = labels[order]
    starts = np.flatnonzero(np.concatenate([[True], sl[1:] != sl[:-1]])) if len(sl) else np.zeros(0, np.int64)
    counts = np.diff(np.append(starts, len(sl)))
    return sl[starts], _Groups(order, starts, counts)


def longest_run(frames: np.ndarray) -> tuple[int, int]:
    """[start, end) indices into sorted ``frames`` of its longest run of consecutive values."""
    if len(frames) == 0:
        return 0, 0
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [len(frames)]])
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


class ObjectsStage(Stage):
    name = "objects"
    upstream = ("link", "validmap")
    code_version = 1
    Params = ObjectsParams
    Reader = ObjectsReader
    description = "object snippets from linked pseudo-label tracks"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ObjectsParams = ctx.params
        seq = ctx.dataset.sequence(unit)
        scans = sequence_scans(ctx, unit)
        link = ctx.input("link")
        labels = link.labels(unit)
        valid_maps = ctx.input("validmap").maps(unit)
        links = link.links(unit)
        windows_of: dict[int, set] = {}
        for w, t in zip(links["window"], links["track"]):
            windows_of.setdefault(t, set()).add(w)

        # pass 1: per (track, scan) point counts and a lower bound of the BEV box length, to choose
        # snippets (and drop walls) before gathering any points
        counts: dict[int, dict[int, tuple[int, float]]] = {}
        for i in range(len(scans)):
            tr = labels.scan("track", i)
            m = tr > 0
            if not m.any():
                continue
            xy = to_frame(seq.points(scans[i]), seq.pose(scans[i]))[m, :2]
            ids, groups = _groups(tr[m])
            lo = np.minimum.reduceat(xy[groups.order], groups.starts)
            hi = np.maximum.reduceat(xy[groups.order], groups.starts)
            # any rectangle around points spanning d along an axis is at least d / √2 long
            length_lb = (hi - lo).max(axis=1) / np.sqrt(2)
            for t, c, lb in zip(ids.tolist(), groups.counts.tolist(), length_lb.tolist()):
                if c >= p.min_points:
                    counts.setdefault(t, {})[i] = (c, lb)
        spans, rejected = {}, {"extent": 0, "height": 0, "flat": 0}
        for t, per_scan in counts.items():
            frames = np.array(sorted(per_scan))
            a, b = longest_run(frames)
            if b - a < p.min_frames:
                continue
            if max(per_scan[int(f)][1] for f in frames[a:b]) > p.max_extent:
                rejected["extent"] += 1
                continue
            spans[t] = (int(frames[a]), int(frames[b - 1]) + 1)
        active: dict[int, list[int]] = {}
        for t, (s0, s1) in spans.items():
            for i in range(s0, s1):
                active.setdefault(i, []).append(t)

        # pass 2: gather each candidate's points scan by scan
        frames_of: dict[int, list] = {t: [] for t in spans}
        for i in sorted(active):
            pts = seq.points(scans[i])
            xyz = to_frame(pts, seq.pose(scans[i]))
            tr = labels.scan("track", i)
            ids, groups = _groups(tr)
            where = dict(zip(ids.tolist(), range(len(ids))))
            vmap = valid_maps.lookup(i)
            for t in active[i]:
                k = where[t]
                rows = groups.order[groups.starts[k]:groups.starts[k] + groups.counts[k]]
                obj = xyz[rows]
                c = obj.mean(0)
                valid, h = vmap.query(c[None, :2])
                ground_z = float(h[0]) if valid[0] else float(obj[:, 2].min())
                frames_of[t].append((i, obj, pts[rows, 3], c, ground_z))

        obj_rows = {f.name: [] for f in OBJECTS_SCHEMA}
        frame_rows = {f.name: [] for f in OBJECT_FRAMES_SCHEMA}
        pool, pool_counts = [], []
        object_id = 0
        for t in sorted(frames_of):
            frs = frames_of[t]
            boxes = [min_area_box(f[1][:, :2]) for f in frs]
            heights = [float(f[1][:, 2].max() - f[4]) for f in frs]
            max_extent = max(b[2] for b in boxes)
            max_height = max(heights)
            if max_extent > p.max_extent:
                rejected["extent"] += 1
                continue
            if max_height > p.max_height:
                rejected["height"] += 1
                continue
            if max_height < p.min_height:
                rejected["flat"] += 1
                continue
            object_id += 1
            first = frs[0][1]
            lo, hi = first[:, :2].min(0), first[:, :2].max(0)
            origin = (lo + hi) / 2  # the first frame's BEV box centre
            for k, ((i, obj, inten, c, gz), box, h) in enumerate(zip(frs, boxes, heights)):
                rel = np.empty((len(obj), 4), dtype=np.float32)
                rel[:, 0] = obj[:, 0] - origin[0]
                rel[:, 1] = obj[:, 1] - origin[1]
                rel[:, 2] = obj[:, 2] - gz
                rel[:, 3] = inten
                values = {
                    "sequence": unit, "object": object_id, "frame": k, "scan": scans[i], "n_points": len(obj),
                    "centroid_x": float(c[0]), "centroid_y": float(c[1]), "centroid_z": float(c[2]), "ground_z": gz,
                    "aabb_min_x": float(rel[:, 0].min()), "aabb_min_y": float(rel[:, 1].min()),
                    "aabb_max_x": float(rel[:, 0].max()), "aabb_max_y": float(rel[:, 1].max()),
                    "box_x": float(box[0] - origin[0]), "box_y": float(box[1] - origin[1]), "box_length": float(box[2]),
                    "box_width": float(box[3]), "box_yaw": float(box[4]), "height": h, "pool_index": len(pool_counts),
                }
                for key, v in values.items():
                    frame_rows[key].append(v)
                pool.append(rel)
                pool_counts.append(len(rel))
            c0, c1 = frs[0][3], frs[-1][3]
            duration = max(seq.time(scans[frs[-1][0]]) - seq.time(scans[frs[0][0]]), 1e-9)
            values = {
                "sequence": unit, "object": object_id, "track": t, "first_scan": scans[frs[0][0]],
                "last_scan": scans[frs[-1][0]], "n_frames": len(frs), "n_points": int(sum(len(f[1]) for f in frs)),
                "max_extent": max_extent, "max_height": max_height, "motion_x": float(c1[0] - c0[0]),
                "motion_y": float(c1[1] - c0[1]), "speed": float(np.hypot(*(c1[:2] - c0[:2])) / duration),
                "windows": sorted(windows_of.get(t, set())),
            }
            for key, v in values.items():
                obj_rows[key].append(v)
        write_table(out_dir / OBJECTS_TABLE, obj_rows, OBJECTS_SCHEMA)
        write_table(out_dir / FRAMES_TABLE, frame_rows, OBJECT_FRAMES_SCHEMA)
        write_ragged(out_dir / POOL, {"xyzi": np.concatenate(pool) if pool else np.zeros((0, 4), np.float32)},
                     offsets_from_counts(pool_counts), {"stage": self.name, "sequence": unit, "fingerprint": ctx.artifact.fp})
        return {"n_tracks": len(counts), "n_candidates": len(spans), "n_objects": object_id,
                "rejected": rejected, "n_frames": len(pool_counts), "n_points": int(sum(pool_counts))}

    def inspect_extra(self, artifact, units):
        """Objects by size (longest BEV side) and by motion (mean speed)."""
        reader = ObjectsReader(artifact)
        tables = [reader.objects(u) for u in units]
        ext = np.concatenate([t.column("max_extent").to_numpy() for t in tables]) if tables else np.zeros(0)
        speed = np.concatenate([t.column("speed").to_numpy() for t in tables]) if tables else np.zeros(0)
        frames = np.concatenate([t.column("n_frames").to_numpy() for t in tables]) if tables else np.zeros(0)
        by_motion = {"motion": ["static (< 0.5 m/s)", "slow (0.5–3 m/s)", "fast (≥ 3 m/s)"],
                     "count": [int((speed < 0.5).sum()), int(((speed >= 0.5) & (speed < 3)).sum()), int((speed >= 3).sum())]}
        return {"objects_by_extent_dm": size_histogram(ext * 10, (5, 10, 20, 30, 45, 60)), "objects_by_motion": by_motion,
                "objects_by_frames": size_histogram(frames, (3, 5, 10, 20, 40))}

    def summarize(self, ctx, unit_stats):
        rej = {}
        for s in unit_stats.values():
            for k, v in s["rejected"].items():
                rej[k] = rej.get(k, 0) + v
        return {"n_objects": sum(s["n_objects"] for s in unit_stats.values()),
                "n_frames": sum(s["n_frames"] for s in unit_stats.values()),
                "n_points": sum(s["n_points"] for s in unit_stats.values()),
                "n_candidates": sum(s["n_candidates"] for s in unit_stats.values()), "rejected": rej}
