"""Stage ``objects``: the object database — linked tracks that look like objects, as temporal snippets.

Per unit: ``objects.parquet`` (one row per object), ``object_frames.parquet`` (one row per
object frame) and ``points.zarr`` (the point pool, ragged over object frames: ``xyzi`` (P, 4) float32 —
x, y relative to the object's first-frame BEV box centre, z above the local ground, intensity).

A unit is a whole sequence, or with ``chunk_scans = N`` one of the chunks of ≤ N consecutive scans of a
longer sequence (``00/c0003``, as ground's chunks). A chunk owns the tracks that the link stage started
in a window beginning in its scans (link numbers tracks in the order of those windows, so a chunk's
tracks all come before the next chunk's) and reads the scans they span, past its own end where a track
goes on. ``ObjectsReader`` composes a chunked sequence: its chunks' rows in order, object ids and pool
rows counted on from the chunks before — the whole-sequence run's tables and pool, row for row.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
from pydantic import Field

from ..io.ragged import RaggedGroup, RaggedParts, RaggedWriter, offsets_from_counts
from ..io.tables import OBJECT_FRAMES_SCHEMA, OBJECTS_SCHEMA, read_table, write_table
from ..ops.snippets import build_snippet, choose_spans, group_labels, track_extents
from ..ops.windows import window_bounds
from ..params import StageParams
from ..pipeline.stage import Stage, StageContext
from .common import (
    ChunkedReader,
    chunk_range,
    chunk_units,
    parse_unit,
    ragged_sequence,
    sequence_scans,
    size_histogram,
    to_frame,
)


class ObjectsParams(StageParams):
    """Which linked tracks become object snippets.

    The defaults were chosen on simulated scans against their ground truth
    (docs/results/notes/synthetic.md, "The object filters").

    Bounds: counts within a scan's points (≤ 10 M) and a sequence's scans (≤ 100,000), sizes within
    what stands on a road (1 km long, 100 m high)."""

    min_points: int = Field(30, ge=1, le=10_000_000)  # per frame
    min_frames: int = Field(3, ge=1, le=100_000)  # consecutive frames, each with min_points
    max_extent: float = Field(6.0, gt=0, le=1000)  # metres, longest side of the BEV box in any frame (walls, buildings)
    max_height: float = Field(2.5, gt=0, le=100)  # metres above the local ground (trees, facades)
    min_height: float = Field(0.5, ge=0, le=100)  # metres: flatter segments are ground remnants, curbs, road markings
    # Scans per unit: 0 runs each sequence in one unit; N > 0 splits a sequence of more than N kept
    # scans into ceil(S / N) units (as ground.chunk_scans does), each owning the tracks that start in
    # it: the same database, composed by the reader
    chunk_scans: int = Field(0, ge=0, le=1_000_000)

    # added after artifacts were made: at this value every sequence is one unit, as before
    NEUTRAL_DEFAULTS: ClassVar[dict[str, Any]] = {"chunk_scans": 0}


POOL = "points.zarr"
OBJECTS_TABLE = "objects.parquet"
FRAMES_TABLE = "object_frames.parquet"


class ObjectsReader(ChunkedReader):
    """Per unit: ``objects.parquet`` (one row per object snippet), ``object_frames.parquet`` (one row
    per frame of a snippet: boxes, counts, ``pool_index``) and ``points.zarr`` (``xyzi`` (N, 4) float32
    points in the object frame, one ragged row per snippet frame; a chunk's attrs ``chunk``).
    ``objects``, ``frames`` and ``pool`` read a whole sequence, whether it is one unit or several
    chunks (ids 1..n and pool rows over the sequence, as its whole-sequence unit numbers them)."""

    UNIT_FILE = POOL

    def unit_objects(self, unit: str) -> pa.Table:
        """One unit's objects table as written (a chunk's ids count from 1)."""
        return read_table(self.unit_dir(unit) / OBJECTS_TABLE)

    def objects(self, seq_id: str) -> pa.Table:
        tables = [self.unit_objects(u) for u in self.units_of(seq_id)]
        if len(tables) == 1:
            return tables[0]
        first_ids = offsets_from_counts([t.num_rows for t in tables])
        return pa.concat_tables([_shifted(t, object=first_ids[k]) for k, t in enumerate(tables)])

    def frames(self, seq_id: str) -> pa.Table:
        units = self.units_of(seq_id)
        if len(units) == 1:
            return read_table(self.unit_dir(units[0]) / FRAMES_TABLE)
        first_ids = offsets_from_counts([self.unit_objects(u).num_rows for u in units])
        tables = [read_table(self.unit_dir(u) / FRAMES_TABLE) for u in units]
        first_rows = offsets_from_counts([t.num_rows for t in tables])  # one pool row per frame
        return pa.concat_tables(
            [_shifted(t, object=first_ids[k], pool_index=first_rows[k]) for k, t in enumerate(tables)]
        )

    def pool(self, seq_id: str) -> RaggedGroup | RaggedParts:
        return ragged_sequence([self.unit_dir(u) / POOL for u in self.units_of(seq_id)], concat_attrs=())

    def database(self, sequences: list[str]) -> Database:
        """Every snippet of these sequences, with its frames' boxes and point rows."""
        return Database(self, sequences)


class Database:
    """Every object snippet of the objects artifact: per object its frames' boxes (object frame), point
    rows, source scans and ground heights, and where its object frame lies in its source sequence."""

    def __init__(self, reader: ObjectsReader, sequences: list[str]):
        self.keys: list[tuple[str, int]] = []
        self.boxes: list[np.ndarray] = []  # (F, 5) per object, object frame
        self.pool_rows: list[np.ndarray] = []
        self.scans: list[list[str]] = []  # the source scan of each frame
        self.ground_z: list[np.ndarray] = []  # (F,) the local ground height of each frame, metres
        self.origins: list[np.ndarray] = []  # (2,) the object frame's origin in the source sequence frame
        self.pools: dict[str, RaggedGroup | RaggedParts] = {}
        self._prefetched: dict[tuple[int, int], np.ndarray] = {}
        for seq_id in sequences:
            objects = reader.objects(seq_id).select(["object", "origin_x", "origin_y"]).to_pydict()
            if len(objects["object"]) == 0:
                continue
            origin_of = {o: (x, y) for o, x, y in zip(objects["object"], objects["origin_x"], objects["origin_y"])}
            t = reader.frames(seq_id)
            numeric = ("object", "frame", "box_x", "box_y", "box_length", "box_width", "box_yaw", "pool_index")
            col = {name: t.column(name).to_numpy() for name in (*numeric, "ground_z")}
            scan_col = np.array(t.column("scan").to_pylist())
            order = np.lexsort((col["frame"], col["object"]))
            obj_sorted = col["object"][order]
            cuts = np.flatnonzero(np.diff(obj_sorted)) + 1
            boxes = np.stack([col[c] for c in ("box_x", "box_y", "box_length", "box_width", "box_yaw")], 1)[order]
            parts = zip(
                np.split(obj_sorted, cuts),
                np.split(boxes, cuts),
                np.split(col["pool_index"][order], cuts),
                np.split(scan_col[order], cuts),
                np.split(col["ground_z"][order], cuts),
            )
            self.pools[seq_id] = reader.pool(seq_id)
            for ids, b, r, sc, gz in parts:
                self.keys.append((seq_id, int(ids[0])))
                self.boxes.append(b.astype(np.float64))
                self.pool_rows.append(r)
                self.scans.append(sc.tolist())
                self.ground_z.append(gz.astype(np.float64))
                self.origins.append(np.array(origin_of[int(ids[0])], np.float64))

    def __len__(self) -> int:
        return len(self.keys)

    def points(self, k: int, frame: int) -> np.ndarray:
        """(n, 4) float32 object-frame points (x, y from the origin, z above the local ground, intensity)."""
        got = self._prefetched.get((k, frame))
        if got is not None:
            return got
        seq_id, _ = self.keys[k]
        return self.pools[seq_id].scan("xyzi", int(self.pool_rows[k][frame]))

    def prefetch(self, wanted: Iterable[tuple[int, int]]) -> None:
        """Read the points of these ``(object, frame)`` pairs now, in pool order, and keep them for
        ``points``: a pool too big to be read whole is read a chunk at a time, and objects taken in
        random order would decode a chunk for nearly every frame (≈ 40 ms each at 4,541 scans)."""
        rows = sorted({(self.keys[k][0], int(self.pool_rows[k][f]), k, f) for k, f in wanted})
        for seq_id, row, k, f in rows:
            self._prefetched[(k, f)] = self.pools[seq_id].scan("xyzi", row).copy()  # not a view of a chunk

    def recorded_points(self, k: int, frame: int) -> np.ndarray:
        """(n, 4) float64: the frame's points where they were recorded (source sequence frame, metres)
        and their intensity."""
        pts = self.points(k, frame).astype(np.float64)
        pts[:, 0] += self.origins[k][0]
        pts[:, 1] += self.origins[k][1]
        pts[:, 2] += self.ground_z[k][frame]
        return pts

    def recorded_boxes(self, k: int) -> np.ndarray:
        """(F, 5) the frames' BEV boxes where they were recorded (source sequence frame)."""
        boxes = self.boxes[k].copy()
        boxes[:, :2] += self.origins[k]
        return boxes


class ObjectsStage(Stage):
    name = "objects"
    upstream = ("link", "validmap")
    code_version = 2  # 2: the object frame's origin recorded (origin_x, origin_y)
    Params = ObjectsParams
    Reader = ObjectsReader
    description = "object snippets from linked pseudo-label tracks"

    def units(self, ctx: StageContext) -> list[str]:
        return chunk_units(ctx, ctx.params.chunk_scans)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: ObjectsParams = ctx.params
        seq_id = parse_unit(unit)[0]
        seq = ctx.dataset.sequence(seq_id)
        scans = sequence_scans(ctx, seq_id)
        link = ctx.input("link")
        labels = link.labels(seq_id)
        windows_of: dict[int, set] = {}
        links = link.links(seq_id)
        for w, t in zip(links["window"], links["track"]):
            windows_of.setdefault(t, set()).add(w)
        del links
        start, end, chunk_attrs = chunk_range(unit, len(scans), p.chunk_scans)
        owned, reach = None, (0, len(scans))
        if chunk_attrs:
            agg = ctx.upstream_params["aggregate"]
            bounds = window_bounds(len(scans), agg.window, agg.stride)
            owned, reach = _owned_tracks(windows_of, bounds, start, end)

        # pass 1: per (track, scan) point counts and a lower bound of the BEV box length, to choose
        # snippets (and drop walls) before gathering any points
        counts = _track_counts(seq, scans, labels, p.min_points, reach, owned)
        spans, n_extent = choose_spans(counts, p.min_frames, p.max_extent)
        n_tracks = len(counts)
        del counts
        rejected = {"extent": n_extent, "height": 0, "flat": 0}

        # pass 2: gather each candidate's points scan by scan and cut its snippet as soon as its span
        # ends; a kept snippet's points wait in a spill file (object ids follow the track order, known
        # only when every candidate is cut), so memory holds the tracks in view, not the sequence
        kept: dict[int, _Kept] = {}
        with tempfile.TemporaryFile(dir=out_dir) as spill:
            spilled = 0
            for t, frs in _gather(seq, scans, labels, ctx.input("validmap").maps(seq_id), spans):
                why, snip = build_snippet(frs, p.max_extent, p.max_height, p.min_height)
                if why is not None:
                    rejected[why] += 1
                    continue
                duration = max(seq.time(scans[frs[-1][0]]) - seq.time(scans[frs[0][0]]), 1e-9)
                kept[t] = _Kept(
                    offset=spilled,
                    counts=[len(rel) for rel in snip.points],
                    scans=[fr[0] for fr in frs],
                    frames=snip.frames,
                    row={
                        "track": t,
                        "first_scan": scans[frs[0][0]],
                        "last_scan": scans[frs[-1][0]],
                        "n_frames": len(frs),
                        "n_points": int(sum(len(f[1]) for f in frs)),
                        "max_extent": snip.max_extent,
                        "max_height": snip.max_height,
                        "motion_x": snip.motion[0],
                        "motion_y": snip.motion[1],
                        "speed": float(np.hypot(*(snip.last[:2] - snip.first[:2])) / duration),
                        "windows": sorted(windows_of.get(t, set())),
                        "origin_x": snip.origin[0],
                        "origin_y": snip.origin[1],
                    },
                )
                for rel in snip.points:
                    spill.write(rel.tobytes())
                    spilled += rel.nbytes
            n_objects = len(kept)

            attrs = {"stage": self.name, "sequence": seq_id, "fingerprint": ctx.artifact.fp, **chunk_attrs}
            pool_counts = _write_database(out_dir, seq_id, scans, kept, spill, attrs)
        stats: dict[str, Any] = {
            "n_tracks": n_tracks,
            "n_candidates": len(spans),
            "n_objects": n_objects,
            "rejected": rejected,
            "n_frames": len(pool_counts),
            "n_points": int(sum(pool_counts)),
        }
        if chunk_attrs:  # and the scans it read: its own [start, end), then on to where its tracks end
            stats["chunk"] = {**chunk_attrs["chunk"], "end": end, "read_to": reach[1], "tracks": len(owned)}
        return stats

    def inspect_extra(self, artifact, units):
        """Objects by size (longest BEV side) and by motion (mean speed)."""
        reader = ObjectsReader(artifact)
        tables = [reader.unit_objects(u) for u in units]
        ext = np.concatenate([t.column("max_extent").to_numpy() for t in tables]) if tables else np.zeros(0)
        speed = np.concatenate([t.column("speed").to_numpy() for t in tables]) if tables else np.zeros(0)
        frames = np.concatenate([t.column("n_frames").to_numpy() for t in tables]) if tables else np.zeros(0)
        by_motion = {
            "motion": ["static (< 0.5 m/s)", "slow (0.5–3 m/s)", "fast (≥ 3 m/s)"],
            "count": [int((speed < 0.5).sum()), int(((speed >= 0.5) & (speed < 3)).sum()), int((speed >= 3).sum())],
        }
        return {
            "objects_by_extent_dm": size_histogram(ext * 10, (5, 10, 20, 30, 45, 60)),
            "objects_by_motion": by_motion,
            "objects_by_frames": size_histogram(frames, (3, 5, 10, 20, 40)),
        }

    def summarize(self, ctx, unit_stats):
        rej = {}
        for s in unit_stats.values():
            for k, v in s["rejected"].items():
                rej[k] = rej.get(k, 0) + v
        return {
            "n_objects": sum(s["n_objects"] for s in unit_stats.values()),
            "n_frames": sum(s["n_frames"] for s in unit_stats.values()),
            "n_points": sum(s["n_points"] for s in unit_stats.values()),
            "n_candidates": sum(s["n_candidates"] for s in unit_stats.values()),
            "rejected": rej,
        }


def _owned_tracks(
    windows_of: dict[int, set], bounds: list[tuple[int, int]], start: int, end: int
) -> tuple[np.ndarray, tuple[int, int]]:
    """The tracks a chunk of scans [start, end) owns — those whose first window (where link started
    them) begins in it — sorted, and the scans [start, stop) that hold them (up to their last window's
    end, past the chunk's where a track goes on)."""
    owned = sorted(t for t, ws in windows_of.items() if start <= bounds[min(ws)][0] < end)
    stop = max([end] + [bounds[max(windows_of[t])][1] for t in owned])
    return np.array(owned, np.int64), (start, stop)


def _track_counts(
    seq,
    scans: list[str],
    labels,
    min_points: int,
    scan_range: tuple[int, int] | None = None,
    owned: np.ndarray | None = None,
) -> dict[int, dict[int, tuple[int, float]]]:
    """Per track, per scan index where it has ``min_points``: its points and a lower bound of its BEV
    box length (sequence frame). Over the scans of ``scan_range`` [start, stop) (default: every scan),
    of the tracks in ``owned`` (default: every track)."""
    counts: dict[int, dict[int, tuple[int, float]]] = {}
    for i in range(*(scan_range or (0, len(scans)))):
        tr = labels.scan("track", i)
        m = tr > 0
        if owned is not None:
            m &= np.isin(tr, owned)
        if m.any():
            xy = to_frame(seq.points(scans[i]), seq.pose(scans[i]))[m, :2]
            for t, c, lb in track_extents(xy, tr[m], min_points):
                counts.setdefault(t, {})[i] = (c, lb)
    return counts


def _write_database(
    out_dir: Path, seq_id: str, scans: list[str], kept: dict[int, _Kept], spill, attrs: dict
) -> list[int]:
    """The objects (ids 1.. in track order), their frames and the point pool, the points read back from
    the spill file object by object; returns the pool's per-frame point counts."""
    obj_rows: dict[str, list] = {f.name: [] for f in OBJECTS_SCHEMA}
    frame_rows: dict[str, list] = {f.name: [] for f in OBJECT_FRAMES_SCHEMA}
    order = sorted(kept)
    pool_counts = [c for t in order for c in kept[t].counts]
    pool = RaggedWriter(out_dir / POOL, pool_counts, {"xyzi": (np.float32, (4,))}, attrs)
    pool_index = 0
    for object_id, t in enumerate(order, 1):
        k = kept.pop(t)
        points = _read_spill(spill, k.offset, 16 * sum(k.counts)).reshape(-1, 4)
        for rel in np.split(points, np.cumsum(k.counts)[:-1]):
            pool.add(xyzi=rel)
        for f, (i, values) in enumerate(zip(k.scans, k.frames)):
            row = {"sequence": seq_id, "object": object_id, "frame": f, "scan": scans[i], **values}
            row["pool_index"] = pool_index
            pool_index += 1
            for key, v in row.items():
                frame_rows[key].append(v)
        for key, v in {"sequence": seq_id, "object": object_id, **k.row}.items():
            obj_rows[key].append(v)
    pool.close()
    write_table(out_dir / OBJECTS_TABLE, obj_rows, OBJECTS_SCHEMA)
    write_table(out_dir / FRAMES_TABLE, frame_rows, OBJECT_FRAMES_SCHEMA)
    return pool_counts


def _shifted(table: pa.Table, **by: int) -> pa.Table:
    """``table`` with each named integer column raised by its amount (its type and field kept)."""
    import pyarrow.compute as pc

    for name, amount in by.items():
        i = table.schema.get_field_index(name)
        field = table.schema.field(i)
        table = table.set_column(i, field, pc.add(table.column(i), pa.scalar(int(amount), field.type)))
    return table


@dataclass
class _Kept:
    """A kept snippet waiting for its object id: where its points lie in the spill file, its frames'
    point counts, scan indices and table values, and its objects-table row (less sequence and id)."""

    offset: int
    counts: list[int]
    scans: list[int]
    frames: list[dict]
    row: dict


def _read_spill(spill, offset: int, nbytes: int) -> np.ndarray:
    """``nbytes`` of the spill file from ``offset``, as float32."""
    spill.seek(offset)
    buf = bytearray(nbytes)
    if spill.readinto(buf) != nbytes:
        raise OSError(f"the objects stage's spill file {spill.name} ended early")
    return np.frombuffer(buf, np.float32)


def _gather(seq, scans: list[str], labels, valid_maps, spans: dict[int, tuple[int, int]]) -> Iterator[tuple[int, list]]:
    """Each candidate track with its frames ``(scan index, points, intensity, centroid, ground z)``,
    yielded at the last scan of its span, reading every scan once (points in the sequence frame; ground
    z from the ValidMap, else the lowest point). Only the tracks in view at a scan are held."""
    starts: dict[int, list[int]] = {}
    ends: dict[int, list[int]] = {}
    for t, (s0, s1) in spans.items():
        starts.setdefault(s0, []).append(t)
        ends.setdefault(s1 - 1, []).append(t)
    open_tracks: dict[int, list] = {}
    for i in range(min(starts), max(ends) + 1) if spans else ():
        for t in starts.get(i, ()):
            open_tracks[t] = []
        if not open_tracks:
            continue
        pts = seq.points(scans[i])
        xyz = to_frame(pts, seq.pose(scans[i]))
        ids, groups = group_labels(labels.scan("track", i))
        where = dict(zip(ids.tolist(), range(len(ids))))
        vmap = valid_maps.lookup(i)
        for t, frames in open_tracks.items():
            rows = groups.rows(where[t])
            obj = xyz[rows]
            c = obj.mean(0)
            valid, h = vmap.query(c[None, :2])
            ground_z = float(h[0]) if valid[0] else float(obj[:, 2].min())
            frames.append((i, obj, pts[rows, 3], c, ground_z))
        for t in ends.get(i, ()):
            yield t, open_tracks.pop(t)
