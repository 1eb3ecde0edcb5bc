"""The objects stage streams a sequence (issue 43: memory flat with length): each candidate track is
cut into its snippet when its span ends and its points wait in a spill file until object ids are
known. Its files are byte for byte those of the whole-sequence build it replaced (every candidate
gathered at once, then cut in track order, the pool written whole), which this file keeps as the
reference; and the gather reads scans lazily, holding only the tracks in view."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from conftest import output_files

import sft3d.io.ragged as ragged
from sft3d.io.ragged import offsets_from_counts, write_ragged
from sft3d.io.tables import OBJECT_FRAMES_SCHEMA, OBJECTS_SCHEMA, write_table
from sft3d.ops.snippets import build_snippet, choose_spans, group_labels
from sft3d.stages.common import sequence_scans, to_frame
from sft3d.stages.objects import FRAMES_TABLE, OBJECTS_TABLE, POOL, ObjectsStage, _gather, _track_counts


def _whole_sequence_build(ctx, unit, out_dir) -> dict:  # noqa: C901  (the old code, as it was)
    """The objects stage before it streamed (sft3d at d55ceb4): every candidate's frames gathered for
    the whole sequence, then snippets cut in track order and the pool written whole."""
    p = ctx.params
    seq = ctx.dataset.sequence(unit)
    scans = sequence_scans(ctx, unit)
    link = ctx.input("link")
    labels = link.labels(unit)
    windows_of: dict[int, set] = {}
    links = link.links(unit)
    for w, t in zip(links["window"], links["track"]):
        windows_of.setdefault(t, set()).add(w)
    counts = _track_counts(seq, scans, labels, p.min_points)
    spans, n_extent = choose_spans(counts, p.min_frames, p.max_extent)
    rejected = {"extent": n_extent, "height": 0, "flat": 0}
    valid_maps = ctx.input("validmap").maps(unit)
    active: dict[int, list[int]] = {}
    for t, (s0, s1) in spans.items():
        for i in range(s0, s1):
            active.setdefault(i, []).append(t)
    frames_of: dict[int, list] = {t: [] for t in spans}
    for i in sorted(active):
        pts = seq.points(scans[i])
        xyz = to_frame(pts, seq.pose(scans[i]))
        ids, groups = group_labels(labels.scan("track", i))
        where = dict(zip(ids.tolist(), range(len(ids))))
        vmap = valid_maps.lookup(i)
        for t in active[i]:
            rows = groups.rows(where[t])
            obj = xyz[rows]
            c = obj.mean(0)
            valid, h = vmap.query(c[None, :2])
            ground_z = float(h[0]) if valid[0] else float(obj[:, 2].min())
            frames_of[t].append((i, obj, pts[rows, 3], c, ground_z))
    obj_rows: dict[str, list] = {f.name: [] for f in OBJECTS_SCHEMA}
    frame_rows: dict[str, list] = {f.name: [] for f in OBJECT_FRAMES_SCHEMA}
    pool: list[np.ndarray] = []
    object_id = 0
    for t in sorted(frames_of):
        frs = frames_of[t]
        why, snip = build_snippet(frs, p.max_extent, p.max_height, p.min_height)
        if why is not None:
            rejected[why] += 1
            continue
        object_id += 1
        for k, (fr, rel, values) in enumerate(zip(frs, snip.points, snip.frames)):
            row = {"sequence": unit, "object": object_id, "frame": k, "scan": scans[fr[0]], **values}
            row["pool_index"] = len(pool)
            for key, v in row.items():
                frame_rows[key].append(v)
            pool.append(rel)
        duration = max(seq.time(scans[frs[-1][0]]) - seq.time(scans[frs[0][0]]), 1e-9)
        row = {
            "sequence": unit,
            "object": object_id,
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
        }
        for key, v in row.items():
            obj_rows[key].append(v)
    pool_counts = [len(r) for r in pool]
    write_table(out_dir / OBJECTS_TABLE, obj_rows, OBJECTS_SCHEMA)
    write_table(out_dir / FRAMES_TABLE, frame_rows, OBJECT_FRAMES_SCHEMA)
    write_ragged(
        out_dir / POOL,
        {"xyzi": np.concatenate(pool) if pool else np.zeros((0, 4), np.float32)},
        offsets_from_counts(pool_counts),
        {"stage": "objects", "sequence": unit, "fingerprint": ctx.artifact.fp},
    )
    return {
        "n_tracks": len(counts),
        "n_candidates": len(spans),
        "n_objects": object_id,
        "rejected": rejected,
        "n_frames": len(pool_counts),
        "n_points": int(sum(pool_counts)),
    }


def test_streamed_objects_are_the_whole_sequence_build(sim6_pipeline, tmp_path):
    ctx = sim6_pipeline.context("objects")
    streamed, whole = tmp_path / "streamed", tmp_path / "whole"
    streamed.mkdir()
    whole.mkdir()
    stats = ObjectsStage().run_unit(ctx, "00", streamed)
    assert stats == _whole_sequence_build(ctx, "00", whole)
    files = output_files(streamed)
    assert sorted(files) == sorted(output_files(whole)) and files == output_files(whole)
    assert files == output_files(sim6_pipeline.artifact("objects").unit_dir("00"))  # the pipeline's own run
    assert stats["n_objects"] > 10
    # the case reorders: snippets are cut (and spilled) in another order than their ids
    seq = ctx.dataset.sequence("00")
    scans = sequence_scans(ctx, "00")
    labels = ctx.input("link").labels("00")
    p = ctx.params
    spans, _ = choose_spans(_track_counts(seq, scans, labels, p.min_points), p.min_frames, p.max_extent)
    cut = [t for t, _ in _gather(seq, scans, labels, ctx.input("validmap").maps("00"), spans)]
    assert sorted(cut) == sorted(spans) and cut != sorted(spans)


def test_gather_reads_lazily_and_holds_only_the_tracks_in_view():
    # 6 scans; track 5 on scans 0–2, 2 on 1, 9 on 2–5, 4 on 4–5 (4 points each, x = the scan index)
    spans = {5: (0, 3), 2: (1, 2), 9: (2, 6), 4: (4, 6)}
    per_scan = [[t for t, (a, b) in spans.items() if a <= i < b] for i in range(6)]
    read: list[int] = []

    def points(scan):
        read.append(int(scan))
        n = 4 * (len(per_scan[int(scan)]) + 1)  # and 4 points of no track
        return np.column_stack([np.full(n, float(scan)), np.arange(n), np.zeros(n), np.ones(n)]).astype(np.float32)

    seq = SimpleNamespace(points=points, pose=lambda scan: np.eye(4))
    labels = SimpleNamespace(scan=lambda name, i: np.repeat(np.array([*per_scan[i], 0], np.int32), 4))
    no_ground = SimpleNamespace(query=lambda xy: (np.zeros(len(xy), bool), np.full(len(xy), np.nan)))
    maps = SimpleNamespace(lookup=lambda i: no_ground)
    scans = [f"{i:06d}" for i in range(6)]
    gen = _gather(seq, scans, labels, maps, spans)
    t, frames = next(gen)
    assert t == 2 and read == [0, 1]  # cut at the end of its span, before scan 2 is read
    assert [f[0] for f in frames] == [1] and len(frames[0][1]) == 4
    rest = dict(gen)
    assert list(rest) == [5, 9, 4] and read == [0, 1, 2, 3, 4, 5]  # each scan read once, in order
    for track, frs in rest.items():
        assert [f[0] for f in frs] == list(range(*spans[track]))
        assert all(np.all(f[1][:, 0] == f[0]) and f[4] == 0.0 for f in frs)  # its own points; lowest z


def test_prefetched_points_are_the_pool_rows(sim6_pipeline, monkeypatch):
    # synth reads every frame it pastes in pool order first (a big pool is read a chunk at a time)
    monkeypatch.setattr(ragged, "WHOLE_READ_ROWS", 0)  # this small pool read as a big one
    reader = sim6_pipeline.reader("objects")
    plain, fetched = reader.database(["00"]), reader.database(["00"])
    rng = np.random.default_rng(0)
    wanted = [(int(k), int(rng.integers(0, len(plain.boxes[k])))) for k in rng.permutation(len(plain))[:15]]
    fetched.prefetch(iter(wanted))
    for k, f in wanted:
        got = fetched.points(k, f)
        assert got.flags.owndata  # a copy, not a view holding a decoded chunk alive
        np.testing.assert_array_equal(got, plain.points(k, f))
        np.testing.assert_array_equal(fetched.recorded_points(k, f), plain.recorded_points(k, f))
