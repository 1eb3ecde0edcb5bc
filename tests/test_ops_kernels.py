"""The kernels moved out of the stages (issue 10): exact values on small hand-made inputs."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.ops.segments import SEGMENT_COLUMNS, keep_largest, segment_rows
from sft3d.ops.snippets import build_snippet, choose_spans, group_labels, longest_run, track_extents
from sft3d.ops.validmap import ValidMapLookup, ground_cells


def test_keep_largest_keeps_the_n_biggest_clusters_ties_to_the_lower_id():
    labels = np.array([0, 0, 1, 1, 1, 2, 2, 3, -1])
    np.testing.assert_array_equal(keep_largest(labels, 2), [0, 0, 1, 1, 1, -1, -1, -1, -1])
    np.testing.assert_array_equal(keep_largest(labels, 10), labels)
    np.testing.assert_array_equal(keep_largest(np.full(3, -1), 2), [-1, -1, -1])


def test_segment_rows_counts_points_scans_and_first_last_scan():
    # two scans of 3 points: segment 1 in both, segment 2 in the second only, ground and noise ignored
    seg = np.array([1, 0, -1, 1, 2, 2])
    rows = segment_rows("00", 4, seg, np.array([0, 3, 6]), ["000010", "000011"])
    assert tuple(rows) == SEGMENT_COLUMNS
    assert rows["segment"] == [1, 2] and rows["n_points"] == [2, 2] and rows["n_scans"] == [2, 1]
    assert rows["first_scan"] == ["000010", "000011"] and rows["last_scan"] == ["000011", "000011"]
    assert rows["window"] == [4, 4] and rows["sequence"] == ["00", "00"]
    assert segment_rows("00", 0, np.zeros(3, np.int64), np.array([0, 3]), ["a"])["segment"] == []


def test_ground_cells_and_lookup():
    xyz = np.array([[0.1, 0.1, 1.0], [0.4, 0.2, 3.0], [1.2, 0.1, 5.0], [-0.2, -0.1, 7.0]])
    cells, height = ground_cells(xyz, 0.5, min_points=1)
    got = {tuple(c): h for c, h in zip(cells.tolist(), height.tolist())}
    assert got == {(0, 0): 2.0, (2, 0): 5.0, (-1, -1): 7.0}
    cells2, _ = ground_cells(xyz, 0.5, min_points=2)
    assert cells2.tolist() == [[0, 0]]
    vm = ValidMapLookup(cells, height, 0.5)
    valid, h = vm.query(np.array([[0.3, 0.3], [1.1, 0.4], [5.0, 5.0]]))
    assert valid.tolist() == [True, True, False]
    assert h[:2].tolist() == [2.0, 5.0] and np.isnan(h[2])
    np.testing.assert_allclose(sorted(map(tuple, vm.centers())), [(-0.25, -0.25), (0.25, 0.25), (1.25, 0.25)])
    empty = ValidMapLookup(np.zeros((0, 2), np.int32), np.zeros(0, np.float32), 0.5)
    assert empty.query(np.zeros((2, 2)))[0].tolist() == [False, False]


def test_group_labels_and_longest_run():
    ids, g = group_labels(np.array([5, 3, 5, 3, 9]))
    assert ids.tolist() == [3, 5, 9] and g.counts.tolist() == [2, 2, 1]
    assert sorted(g.rows(1).tolist()) == [0, 2]
    assert longest_run(np.array([1, 2, 3, 7, 8])) == (0, 3)
    assert longest_run(np.array([1, 4, 5, 6])) == (1, 4)
    assert longest_run(np.array([], dtype=np.int64)) == (0, 0)


def test_track_extents_and_spans():
    xy = np.array([[0.0, 0.0], [2.0, 0.0], [5.0, 5.0], [5.0, 6.0], [5.0, 7.0]])
    ext = track_extents(xy, np.array([1, 1, 2, 2, 2]), min_points=2)
    assert [(t, c) for t, c, _ in ext] == [(1, 2), (2, 3)]
    assert ext[0][2] == pytest.approx(2 / np.sqrt(2)) and ext[1][2] == pytest.approx(2 / np.sqrt(2))
    counts = {
        1: {0: (5, 1.0), 1: (5, 1.0), 2: (5, 1.0), 5: (5, 1.0)},  # frames 0–2 qualify
        2: {0: (5, 1.0), 1: (5, 9.0), 2: (5, 1.0)},  # a wall: too long in frame 1
        3: {4: (5, 1.0)},
    }  # too short
    spans, n_extent = choose_spans(counts, min_frames=3, max_extent=6.0)
    assert spans == {1: (0, 3)} and n_extent == 1


def _frame(i, center, n=20, z0=0.0, h=1.5, seed=0):
    rng = np.random.default_rng(seed + i)
    obj = np.column_stack(
        [rng.uniform(-1, 1, n) + center[0], rng.uniform(-0.5, 0.5, n) + center[1], rng.uniform(z0, z0 + h, n)]
    )
    return i, obj, np.full(n, 0.5), obj.mean(0), z0


def test_build_snippet_puts_points_in_the_object_frame_and_rejects_odd_shapes():
    frames = [_frame(3, (10.0, 2.0)), _frame(4, (11.0, 2.0))]
    why, snip = build_snippet(frames, max_extent=6.0, max_height=2.5, min_height=0.5)
    assert why is None and len(snip.points) == 2
    first = snip.points[0]
    assert abs(first[:, 0].min() + first[:, 0].max()) < 1e-5 and abs(first[:, 1].min() + first[:, 1].max()) < 1e-5
    assert first[:, 2].min() >= 0 and first[:, 3].tolist() == [0.5] * 20
    assert snip.motion == pytest.approx((frames[1][3][0] - frames[0][3][0], frames[1][3][1] - frames[0][3][1]))
    assert snip.frames[1]["box_x"] == pytest.approx(1.0, abs=0.2)  # moved 1 m in the object frame
    assert build_snippet([_frame(0, (0, 0), h=4.0)], 6.0, 2.5, 0.5)[0] == "height"
    assert build_snippet([_frame(0, (0, 0), h=0.2)], 6.0, 2.5, 0.5)[0] == "flat"
    assert build_snippet([_frame(0, (0, 0))], 1.0, 2.5, 0.5)[0] == "extent"


def _square(x0, n=50, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, (n, 2)) + [x0, 0.0]


def test_boundary_links_follow_a_moving_segment_only_with_motion_compensation():
    from sft3d.ops.linking import boundary_links

    lab = np.ones(50, np.int64)
    a, before, b = _square(0.0), _square(-1.0, seed=1), _square(2.0, seed=2)  # 1 m per scan, 2 scans on
    assert boundary_links(a, lab, b, lab, 0.5, 5) == []
    links = boundary_links(a, lab, b, lab, 0.5, 5, before=(before, lab), steps=2)
    assert [(x, y) for x, y, _ in links] == [(1, 1)] and links[0][2] > 0.5
    static = boundary_links(a, lab, _square(0.0, seed=3), lab, 0.5, 5)
    assert [(x, y) for x, y, _ in static] == [(1, 1)]


def test_compose_scan_pastes_an_object_frame_on_the_ground_in_the_sensor_frame():
    from sft3d.ops.placement import Placement, compose_scan

    base = np.array([[1.0, 0.0, -1.0, 0.3], [2.0, 0.0, -1.0, 0.3]], np.float32)
    pose = np.eye(4)
    pose[:3, 3] = [100.0, 50.0, 0.0]  # sensor at (100, 50) in the sequence frame
    obj = np.array([[0.0, 0.0, 0.5, 0.9], [1.0, 0.0, 1.0, 0.8]], np.float32)  # object frame, z above ground
    box = np.array([[105.0, 50.0, 2.0, 1.0, 0.0]])
    pl = Placement(instance=7, source=0, t0=0, position=np.array([105.0, 50.0]), yaw=0.0, scale=1.0, boxes=box)
    valid = ValidMapLookup(np.array([[210, 100]], np.int32), np.array([-1.5], np.float32), 0.5)
    out = compose_scan(base, np.array([0, 3]), pose, 0, [pl], lambda s, f: obj, valid, False, 0.25)
    np.testing.assert_allclose(out.points[:2], base)
    np.testing.assert_allclose(out.points[2:, :3], [[5.0, 0.0, -1.0], [6.0, 0.0, -0.5]], atol=1e-5)
    assert out.labels.tolist() == [0, 3, 7, 7] and out.synthetic.tolist() == [False, False, True, True]
    assert out.pasted[0][1:] == (0, -1.5) and out.n_per_group.tolist() == [2, 2]
    later = compose_scan(base, np.array([0, 3]), pose, 1, [pl], lambda s, f: obj, valid, False, 0.25)
    assert len(later.points) == 2 and later.pasted == []  # the snippet has one frame


def test_centroid_links_one_to_one_within_the_radius():
    from sft3d.ops.linking import centroid_links

    # nearest-first would link 1 → 7 (0.45 m) and leave 2 and 8 apart (1.5 m); one to one with the least
    # total distance links both: 1 → 8 (0.5 m) and 2 → 7 (0.55 m). 3 and 9 are 3 m apart: no link
    prev = {1: np.array([0.0, 0.0]), 2: np.array([1.0, 0.0]), 3: np.array([10.0, 0.0])}
    nxt = {7: np.array([0.45, 0.0]), 8: np.array([-0.5, 0.0]), 9: np.array([13.0, 0.0])}
    links = centroid_links(prev, nxt, 1.0)
    assert sorted((a, b) for a, b, _ in links) == [(1, 8), (2, 7)]
    assert [d for _, _, d in sorted(links)] == pytest.approx([0.5, 0.55])
    assert centroid_links(prev, {}, 1.0) == [] and centroid_links(prev, nxt, 0.05) == []


def test_hull_links_same_as_every_pair_of_hulls():
    """The box bound that skips hull clipping changes no link: random boxes and L shapes against the
    plain rule (the IoU of every pair whose boxes meet, then one-to-one above the threshold)."""
    from sft3d.ops.bev import hull_iou
    from sft3d.ops.linking import hull_links, match, segment_hulls, shifted

    rng = np.random.default_rng(4)
    for trial in range(20):

        def scene(n):
            xy, lab = [], []
            for k in range(n):
                c, size = rng.uniform(-10, 10, 2), rng.uniform(0.2, 4, 2)
                xy.append(c + rng.uniform(0, 1, (30, 2)) * size * (rng.uniform(0, 1, (30, 1)) < 0.5 + 0.5 * (k % 2)))
                lab.append(np.full(30, k + 1))
            return np.concatenate(xy), np.concatenate(lab)

        a, b = segment_hulls(*scene(12), 5), segment_hulls(*scene(12), 5)
        moved = {i: shifted(h, rng.uniform(-1, 1, 2)) for i, h in a.items() if i % 3 == 0}
        for thr in (0.1, 0.3, 0.5):
            a_ids, b_ids = sorted(a), sorted(b)
            iou = np.zeros((len(a_ids), len(b_ids)))
            for i, x in enumerate(a_ids):
                for j, y in enumerate(b_ids):
                    for h in [a[x]] + ([moved[x]] if x in moved else []):
                        if np.all(h.lo <= b[y].hi) and np.all(b[y].lo <= h.hi):
                            iou[i, j] = max(iou[i, j], hull_iou(h.poly, b[y].poly, h.area, b[y].area))
            plain = [(a_ids[r], b_ids[c], v) for r, c, v in match(iou, thr)]
            assert hull_links(a, b, thr, moved) == plain, (trial, thr)
