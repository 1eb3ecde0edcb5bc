"""Stage ``link``: window-local segments → sequence-long track ids ("++" linking).

Non-overlapping windows: segments in the last scan of window k and the first scan of window k+1,
both in the sequence frame, are linked when their BEV convex hulls have IoU > ``iou_threshold``,
one-to-one (Hungarian). Overlapping windows: by point IoU over the scans the two windows share.
Unlinked segments start new tracks; ground (0) and noise (−1) never link.

Per sequence: ``labels.zarr`` (ragged over the sequence's scans: ``track`` (N,) int32) and
``links.parquet`` (every window-local segment and the track it became).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field

from ..io.ragged import RaggedGroup, RaggedWriter
from ..io.tables import LINKS_SCHEMA, read_table, write_table
from ..ops.linking import boundary_links, overlap_links
from ..ops.windows import nearest_window, window_bounds
from ..params import StageParams
from ..pipeline.stage import Reader, Stage, StageContext
from .common import sequence_scans, size_histogram, to_frame, window_unit


class LinkParams(StageParams):
    """Window-local segments → sequence-long ids ("++" linking). ``min_points`` is bounded by a scan's
    points (≤ 10 M)."""

    iou_threshold: float = Field(0.5, ge=0, le=1)  # BEV convex-hull IoU (or point IoU with overlapping windows) to link
    # a segment needs this many points in the boundary scan to be linked
    min_points: int = Field(5, ge=0, le=10_000_000)
    # Move each hull of window k by its segment's centroid step between the window's last two scans
    # before comparing it with window k+1's first scan: moving objects then overlap themselves.
    # False: the plain rule (no motion model).
    motion_compensation: bool = True


LABELS = "labels.zarr"
LINKS_TABLE = "links.parquet"


class LinkReader(Reader):
    """Per sequence: ``labels.zarr`` (``track`` (N,) int32 sequence-long ids over the kept scans; attrs
    ``scans``) and ``links.parquet`` (every window-local segment and the track it became)."""

    def labels(self, seq_id: str) -> RaggedGroup:
        return RaggedGroup(self.unit_dir(seq_id) / LABELS)

    def links(self, seq_id: str) -> dict[str, list]:
        return read_table(self.unit_dir(seq_id) / LINKS_TABLE).to_pydict()


class LinkStage(Stage):
    name = "link"
    upstream = ("cluster",)
    code_version = 2
    Params = LinkParams
    Reader = LinkReader
    description = "window-local segments linked into sequence-long tracks"

    def units(self, ctx: StageContext) -> list[str]:
        return list(ctx.dataset.sequence_ids)

    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        p: LinkParams = ctx.params
        agg = ctx.upstream_params["aggregate"]
        seq_id = unit
        cluster = ctx.input("cluster")
        scans = sequence_scans(ctx, seq_id)
        bounds = window_bounds(len(scans), agg.window, agg.stride)
        wins = [window_unit(seq_id, k) for k in range(len(bounds))]
        nearest = [nearest_window(bounds, s) for s in range(len(scans))]
        seq = ctx.dataset.sequence(seq_id)
        overlapping = agg.stride < agg.window

        def scan_xy(i: int) -> np.ndarray:
            return to_frame(seq.points(scans[i]), seq.pose(scans[i]))[:, :2]

        writer = RaggedWriter(
            out_dir / LABELS,
            [seq.n_points(s) for s in scans],
            {"track": (np.int32, ())},
            {"stage": self.name, "sequence": seq_id, "scans": scans, "fingerprint": ctx.artifact.fp},
        )
        rows: dict[str, list] = {f.name: [] for f in LINKS_SCHEMA}
        next_track = 1
        n_links = 0
        prev_g: RaggedGroup | None = None
        prev_lut: np.ndarray | None = None
        # windows one after the other, holding only two at a time (a long sequence has >100 windows)
        for k, u in enumerate(wins):
            g = cluster.segments(u)
            n_local = max(0, int(g["segment"].max())) if g.offsets[-1] else 0
            lut = np.zeros(n_local + 1, dtype=np.int64)
            ious: dict[int, float] = {}
            if k > 0 and n_local:
                links = _window_links(p, overlapping, bounds, k, prev_g, g, scan_xy)
                for a_id, b_id, iou in links:
                    lut[b_id] = prev_lut[a_id]
                    ious[b_id] = iou
                n_links += len(links)
            for local in range(1, n_local + 1):
                if lut[local] == 0:
                    lut[local] = next_track
                    next_track += 1
                for key, value in zip(
                    ("sequence", "window", "segment", "track", "linked", "iou"),
                    (seq_id, k, local, int(lut[local]), local in ious, ious.get(local)),
                ):
                    rows[key].append(value)
            # every scan whose nearest window this is gets its sequence-long ids now
            for s in range(bounds[k][0], bounds[k][1]):
                if nearest[s] == k:
                    v = g.scan("segment", s - bounds[k][0]).astype(np.int64)
                    writer.add(track=np.where(v > 0, lut[np.maximum(v, 0)], v).astype(np.int32))
            prev_g, prev_lut = g, lut
        writer.close()
        write_table(out_dir / LINKS_TABLE, rows, LINKS_SCHEMA)
        return {
            "n_windows": len(wins),
            "n_local_segments": len(rows["segment"]),
            "n_links": n_links,
            "n_tracks": next_track - 1,
        }

    def summarize(self, ctx, unit_stats):
        keys = ("n_windows", "n_local_segments", "n_links", "n_tracks")
        return {k: int(sum(s[k] for s in unit_stats.values())) for k in keys}

    def inspect_extra(self, artifact, units):
        """Tracks per sequence, and track lengths in scans."""
        reader = LinkReader(artifact)
        per_seq = {"sequence": [], "tracks": [], "linked_segments": [], "longest_track_scans": []}
        lengths_all = []
        for seq_id in units:
            g = reader.labels(seq_id)
            track = g["track"]
            scan_of = np.repeat(np.arange(g.n_scans), np.diff(g.offsets))
            m = track > 0
            pairs = np.unique(track[m].astype(np.int64) * max(g.n_scans, 1) + scan_of[m])
            lengths = np.bincount(pairs // max(g.n_scans, 1))
            lengths = lengths[lengths > 0]
            lengths_all.append(lengths)
            rows = reader.links(seq_id)
            per_seq["sequence"].append(seq_id)
            per_seq["tracks"].append(int(len(lengths)))
            per_seq["linked_segments"].append(int(sum(rows["linked"])))
            per_seq["longest_track_scans"].append(int(lengths.max()) if len(lengths) else 0)
        lengths = np.concatenate(lengths_all) if lengths_all else np.zeros(0)
        return {
            "tracks_per_sequence": per_seq,
            "track_lengths_scans": size_histogram(lengths, (1, 2, 6, 11, 21, 41, 81)),
        }

    def scan_values(self, artifact, units):
        reader = LinkReader(artifact)
        for seq_id in units:
            g = reader.labels(seq_id)
            for i, scan in enumerate(g.attrs["scans"]):
                yield seq_id, scan, g.scan("track", i)


def _window_links(
    p: LinkParams, overlapping: bool, bounds: list, k: int, prev_g: RaggedGroup, g: RaggedGroup, scan_xy
) -> list[tuple[int, int, float]]:
    """Links between windows k − 1 and k: by shared points (overlapping windows) or across the boundary."""
    if overlapping:
        s0, s1 = bounds[k][0], bounds[k - 1][1]
        a = np.concatenate([prev_g.scan("segment", s - bounds[k - 1][0]) for s in range(s0, s1)])
        b = np.concatenate([g.scan("segment", s - bounds[k][0]) for s in range(s0, s1)])
        return overlap_links(a, b, p.iou_threshold, p.min_points)
    else:
        last, first = bounds[k - 1][1] - 1, bounds[k][0]
        before = None
        if p.motion_compensation and last - 1 >= bounds[k - 1][0]:
            before = (scan_xy(last - 1), prev_g.scan("segment", last - 1 - bounds[k - 1][0]))
        a_lab = prev_g.scan("segment", last - bounds[k - 1][0])
        return boundary_links(
            scan_xy(last),
            a_lab,
            scan_xy(first),
            g.scan("segment", 0),
            p.iou_threshold,
            p.min_points,
            before,
            first - last,
        )
