"""The online tracker (sft3d/ops/tracking.py) on hand-made scans, without torch: query ids, linking,
split-off parts, merges and joins, the memory of missed objects, and the per-scan labeler."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.ops.tracking import (
    LinkingTracker,
    OnlineOptions,
    QueryTracker,
    ScanLabeler,
    join_segments,
    merge_queries,
    most_frequent_partner,
    query_parts,
)
from sft3d.pipeline.runner import fingerprinted_params
from sft3d.stages.infer import InferParams


def test_tracker_gives_released_slots_new_ids():
    tr = QueryTracker(jump=10.0)
    xyz = np.array([[0.0, 0, 0], [0, 0, 0], [5, 0, 0], [5, 1, 0]])
    first = tr.assign(np.array([0, 0, 1, 1]), xyz)  # query 0 is ground (most frequent on scan 0)
    assert first.tolist() == [0, 0, 1, 1]
    assert tr.assign(np.array([0, 0, 1, 1]), xyz).tolist() == [0, 0, 1, 1]  # same place: same id
    tr.release([1])
    assert tr.assign(np.array([0, 0, 1, 1]), xyz).tolist() == [0, 0, 2, 2]  # re-seeded: a new id


def test_linking_tracker_keeps_an_object_handed_to_another_query():
    """Scan 0: query 0 ground, query 1 a 2 m box at x = 0, query 2 a box at x = 20. Scan 1: the first
    box (moved 0.2 m) is owned by query 3, and query 1 now owns points 40 m away. "link" keeps the box's
    id through the hand-over, and query 1 — its id taken by the link — gets a new one; the query rule
    gives the handed-over box a new id instead."""
    rng = np.random.default_rng(0)

    def box(x, n=50):
        return np.column_stack([rng.uniform(x, x + 2, n), rng.uniform(0, 2, n), np.zeros(n)])

    ground = np.column_stack([rng.uniform(-30, 30, (300, 2)), np.zeros(300)])
    scan0 = np.concatenate([ground, box(0.0), box(20.0)])
    q0 = np.repeat([0, 1, 2], [300, 50, 50])
    scan1 = np.concatenate([ground, box(0.2), box(20.0), box(40.0)])
    q1 = np.repeat([0, 3, 2, 1], [300, 50, 50, 50])
    link, query = LinkingTracker(jump=10.0), QueryTracker(jump=10.0)
    for tr in (link, query):
        first = tr.assign(q0, scan0)
        assert np.unique(first[:300]).tolist() == [0] and first[300] == 1 and first[350] == 2
    linked, plain = link.assign(q1, scan1), query.assign(q1, scan1)
    assert np.unique(linked[:300]).tolist() == [0]
    assert np.unique(linked[300:350]).tolist() == [1]  # the box keeps its id on its new query
    assert np.unique(linked[350:400]).tolist() == [2]  # the other box: linked, its own id anyway
    assert np.unique(linked[400:]).tolist() == [3]  # query 1's new points: a new id
    assert np.unique(plain[400:]).tolist() == [3]  # the query rule: query 1 jumped 40 m, a new id
    assert np.unique(plain[300:350]).tolist() == [4]  # and the box on its new query another


def test_query_parts_split_a_mask_into_its_connected_patches():
    """Query 1 owns two patches 10 m apart (the one with more points is its main part), query 2 one
    patch, query 0 is ground; voxels 0.3 m apart connect within 1 m, across queries they do not."""
    line = lambda x0, n: np.column_stack([x0 + 0.3 * np.arange(n), np.zeros(n), np.zeros(n)])  # noqa: E731
    xyz = np.concatenate([line(0, 5), line(10, 3), line(1.5, 4) + [0, 0.5, 0], line(-5, 6)])
    vq = np.repeat([1, 1, 2, 0], [5, 3, 4, 6])
    weight = np.concatenate([np.ones(5), np.full(3, 4.0), np.ones(4), np.ones(6)])  # the far patch: 12 points
    parts = query_parts(vq, xyz, weight, 1.0, ground=0)
    assert parts[:5].tolist() == [1] * 5  # the lighter patch of query 1 (5 points) split off
    assert parts[5:8].tolist() == [0] * 3  # the heavier (12 points) keeps the query
    assert parts[8:12].tolist() == [0] * 4  # query 2: touches query 1's first patch, stays whole
    assert parts[12:].tolist() == [0] * 6  # ground is never split
    assert (query_parts(vq, xyz, weight, 20.0, ground=0) == 0).all()  # one patch each within 20 m


def test_merge_joins_queries_that_claim_each_others_segments():
    """Query 0 is ground (voxels 0–1). Queries 1 (voxels 2–4) and 2 (voxels 5–6) each have a positive
    logit on every voxel of the other: one object won by two queries → one segment, query 1's (the
    lower number). Query 3 (voxel 7) is claimed by query 1 but claims none of query 1's voxels: it stays.
    Query 4 claims half of ground's voxels and ground all of its own: ground is never merged."""
    vq = np.array([0, 0, 1, 1, 1, 2, 2, 3, 4])
    logits = np.full((9, 5), -1.0)
    logits[np.arange(9), vq] = 5.0  # each voxel's own query
    logits[2:5, 2] = 1.0  # query 2 claims all of query 1's voxels …
    logits[5:7, 1] = 1.0  # … and query 1 all of query 2's
    logits[7, 1] = 1.0  # query 1 claims query 3's voxel; query 3 claims nothing of query 1's
    logits[0, 4], logits[8, 0] = 1.0, 1.0
    merged = merge_queries(logits, vq, ground=0, share=0.5)
    assert merged.tolist() == [0, 0, 1, 1, 1, 1, 1, 3, 4]
    # query 2 claims 2 of query 1's 3 voxels: merged at share 0.6, not at 0.7
    logits[4, 2] = -1.0
    assert merge_queries(logits, vq, 0, 0.6).tolist() == [0, 0, 1, 1, 1, 1, 1, 3, 4]
    assert merge_queries(logits, vq, 0, 0.7).tolist() == vq.tolist()
    # the lower-numbered query keeps the segment even when the other is heavier (numbers are stable
    # from scan to scan, weights are not)
    heavy2 = np.array([0, 0, 1, 2, 2, 2, 2, 3, 4])
    logits2 = np.full((9, 5), -1.0)
    logits2[np.arange(9), heavy2] = 5.0
    logits2[2, 2] = logits2[3:7, 1] = 1.0
    assert merge_queries(logits2, heavy2, 0, 0.5).tolist() == [0, 0, 1, 1, 1, 1, 1, 3, 4]


def test_most_frequent_partner_by_hand_and_beyond_packed_keys():
    """a = 3: b 5 twice, 2 once → 5 (2 times); a = 1: b 8 and 4 once each → the smaller, 4; a = 7:
    b 0 once. The same pairs shifted past what one int64 packs (b ≥ 2**21, a ≥ 2**42, negatives)
    give the same answer through the other path."""
    a = np.array([3, 1, 3, 7, 1, 3], dtype=np.int64)
    b = np.array([5, 8, 2, 0, 4, 5], dtype=np.int64)
    pa, pb, n = most_frequent_partner(a, b)
    assert (pa.tolist(), pb.tolist(), n.tolist()) == ([1, 3, 7], [4, 5, 0], [1, 2, 1])
    for da, db in ((0, 1 << 21), (1 << 42, 0), (-10, 0), (0, -3)):
        qa, qb, m = most_frequent_partner(a + da, b + db)
        assert (qa.tolist(), qb.tolist(), m.tolist()) == ([1 + da, 3 + da, 7 + da], [4 + db, 5 + db, db], [1, 2, 1])
    assert all(len(x) == 0 for x in most_frequent_partner(a[:0], b[:0]))


def test_join_segments_on_one_previous_id_by_hand():
    """BEV cells of 0.5 m. The previous scan: id 7 on cells (0, 0) and (1, 0), id 9 on cell (10, 0)
    (9 twice against one 7: the majority's), ground (0) on cell (0, 1). This scan: segments 4 and 6
    each all on id 7's cells → one, segment 4's (the lower number); segment 8 on id 9's alone stays;
    segment 10 has half its points on id 7's; ground stays ground."""
    prev_xy = np.array([[0.25, 0.25], [0.75, 0.25], [0.8, 0.3], [5.25, 0.25], [5.3, 0.3], [5.2, 0.2], [0.2, 0.7]])
    prev = np.array([7, 7, 7, 9, 9, 7, 0])
    xy = np.array([[0.2, 0.2], [0.3, 0.3], [0.7, 0.2], [5.2, 0.2], [0.6, 0.1], [9.0, 9.0], [0.25, 0.75], [0.3, 0.3]])
    seg = np.array([4, 4, 6, 8, 10, 10, 12, 0])
    assert join_segments(seg, xy, prev_xy, prev, 0.8).tolist() == [4, 4, 4, 8, 10, 10, 12, 0]
    assert join_segments(seg, xy, prev_xy, prev, 0.5).tolist() == [4, 4, 4, 8, 4, 4, 12, 0]
    # segment 12 lies on a ground cell (no id): never joined; nothing on one id twice: unchanged
    assert join_segments(np.array([4, 12]), xy[[0, 6]], prev_xy, prev, 0.5).tolist() == [4, 12]
    assert join_segments(seg, xy, prev_xy, np.zeros(7, dtype=int), 0.1).tolist() == seg.tolist()
    # 6 m cells: segment 8 lies on cell (0, 0) too, where id 7 has 4 points against id 9's 2: joined
    assert join_segments(seg, xy, prev_xy, prev, 0.8, cell=6.0).tolist() == [4, 4, 4, 4, 10, 10, 4, 0]


def test_a_large_object_won_by_two_queries_keeps_one_id_with_join():
    """A 4 m box is id 1 on scan 0 (query 1); on scan 1 queries 3 and 4 each win half of it, and a
    second box stays on query 2. Without join the halves get two ids; with join both keep id 1, and
    the other box keeps id 2."""
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-30, 30, (300, 2)), np.zeros(300)])

    def box(x0, x1, n):
        return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(0, 2, n), np.zeros(n)])

    scan0 = np.concatenate([ground, box(0, 4, 100), box(8, 10, 50)])
    q0 = np.repeat([0, 1, 2], [300, 100, 50])
    scan1 = np.concatenate([ground, box(0, 2, 50), box(2, 4, 50), box(8, 10, 50)])
    q1 = np.repeat([0, 3, 4, 2], [300, 50, 50, 50])
    for join, halves in ((0.0, 2), (0.8, 1)):
        tr = LinkingTracker(jump=10.0, join=join)
        first = tr.assign(q0, scan0)
        assert np.unique(first[300:400]).tolist() == [1] and np.unique(first[400:]).tolist() == [2]
        second = tr.assign(q1, scan1)
        assert np.unique(second[:300]).tolist() == [0]
        assert len(np.unique(second[300:400])) == halves, join
        assert 1 in second[300:400] and np.unique(second[400:]).tolist() == [2]


def test_merge_off_keeps_the_infer_artifacts_of_earlier_code_current():
    assert "merge" not in fingerprinted_params(InferParams(merge=0.0))  # the artifacts made before it
    assert "link_join" not in fingerprinted_params(InferParams(link_join=0.0))  # off: the artifacts before it
    assert fingerprinted_params(InferParams())["link_join"] == 0.3
    assert "link_join_cell" not in fingerprinted_params(InferParams())  # 0.5 m: link_join's first record
    assert fingerprinted_params(InferParams())["merge"] == 0.7


def test_a_split_off_part_gets_its_own_id_and_keeps_it():
    rng = np.random.default_rng(1)
    pts = lambda x: np.column_stack([rng.uniform(x, x + 2, 60), rng.uniform(0, 2, 60), np.zeros(60)])  # noqa: E731
    ground = np.column_stack([rng.uniform(-30, 30, (400, 2)), np.zeros(400)])
    tr = LinkingTracker(jump=10.0)
    q = np.repeat([0, 1, 1], [400, 60, 60])
    part = np.repeat([0, 0, 1], [400, 60, 60])
    ids = [tr.assign(q, np.concatenate([ground, pts(0), pts(15)]), part) for _ in range(3)]
    for lab in ids:
        assert np.unique(lab[:400]).tolist() == [0]
        assert np.unique(lab[400:460]).tolist() == [1] and np.unique(lab[460:]).tolist() == [2]


def test_an_object_missed_for_two_scans_gets_its_id_back_within_the_memory():
    """A box moving 0.5 m per scan on query 1 is missed on scans 2 and 3 and comes back on scan 4 on
    query 2 where it would be at its last step (x = 2.0): within a memory of 5 scans it is linked by
    its expected centroid and keeps id 1; with no memory it is a new object."""
    rng = np.random.default_rng(2)
    ground = np.column_stack([rng.uniform(-30, 30, (400, 2)), np.zeros(400)])

    def scan(x):
        if x is None:
            return np.repeat([0], 400), ground
        box = np.column_stack([rng.uniform(x, x + 1, 40), rng.uniform(0, 1, 40), np.zeros(40)])
        return np.repeat([0, 1 if x < 1.5 else 2], [400, 40]), np.concatenate([ground, box])

    for memory, back in ((5, 1), (2, 1), (1, 2), (0, 2)):  # missing 2 scans: linked with a memory ≥ 2
        tr = LinkingTracker(jump=10.0, memory=memory)
        labels = [tr.assign(*scan(x)) for x in (0.0, 0.5, None, None, 2.0)]
        assert [np.unique(lab[400:]).tolist() for lab in labels[:2]] == [[1], [1]]
        assert np.unique(labels[4][400:]).tolist() == [back], memory


def test_online_options_refuse_unknown_rules_and_params_give_theirs():
    with pytest.raises(ValueError, match="carry must be one of"):
        OnlineOptions(carry="skip")
    with pytest.raises(ValueError, match="ids must be one of"):
        OnlineOptions(ids="nearest")
    with pytest.raises(AttributeError):  # frozen: one object for the whole run
        OnlineOptions().jump = 5.0  # type: ignore[misc]
    opts = InferParams(jump=5.0, link_join=0.2, link_join_cell=1.0, ids="query").options()
    assert opts == OnlineOptions(jump=5.0, ids="query", join=0.2, join_cell=1.0)
    assert InferParams().options() == OnlineOptions()  # the same defaults on both sides


def _scan_voxels():
    """Ground voxels 0–7 (query 0), query 1 on two patches 10 m apart (voxels 8–9, 10–11), query 2 on
    voxels 12–13, beside query 1's near patch; two points per voxel. Queries 1 and 2 claim each other's
    near voxels (positive logits)."""
    ground = [[x, y, 0.0] for x in (-5, 5) for y in (-5, -2, 2, 5)]
    vxyz = np.array(ground + [[0.0, 0, 0], [0.3, 0, 0], [10.0, 0, 0], [10.3, 0, 0], [0.6, 0, 0], [0.9, 0, 0]])
    vq = np.array([0] * 8 + [1, 1, 1, 1, 2, 2])
    logits = np.full((14, 3), -1.0)
    logits[np.arange(14), vq] = 5.0
    logits[12:14, 1] = 1.0  # query 1 claims query 2's voxels, and query 2 query 1's near patch
    logits[8:10, 2] = 1.0
    p2v = np.repeat(np.arange(14), 2)
    return vq, p2v, vxyz[p2v], logits, vxyz


def test_scan_labeler_merges_then_splits_then_links():
    """ids "link": queries 1 and 2 claim each other's near segments (4 of query 1's 8 points and all
    of query 2's: at share 0.5 merged into query 1); the merged query's voxels split into the near
    patch (voxels 8–9 and 12–13, the heavier: the main part, query 1's id) and the far one (its own id).
    The paper's rule ("query") does neither: one id per query."""
    vq, p2v, xyz, logits, vxyz = _scan_voxels()
    link = ScanLabeler(OnlineOptions(merge=0.5, split=1.0, join=0.0))
    labels = link.label(vq, p2v, xyz, 0, logits, vxyz)
    assert labels.dtype == np.int32
    assert labels[:16].tolist() == [0] * 16
    near, far = labels[16:20], labels[20:24]
    assert len(set(near.tolist())) == 1 and len(set(far.tolist())) == 1 and near[0] != far[0]
    assert labels[24:].tolist() == [near[0]] * 4  # query 2's voxels: merged into query 1's segment
    query = ScanLabeler(OnlineOptions(ids="query", merge=0.5, split=1.0)).label(vq, p2v, xyz, 0)
    assert query.tolist() == [0] * 16 + [1] * 8 + [2] * 4
    # the same scan again: every id kept (linked by hull to itself)
    assert np.array_equal(link.label(vq, p2v, xyz, 0, logits, vxyz), labels)


def test_scan_labeler_gives_released_slots_new_ids_and_needs_its_arrays():
    vq, p2v, xyz, logits, vxyz = _scan_voxels()
    lab = ScanLabeler(OnlineOptions(ids="query"))
    first = lab.label(vq, p2v, xyz, 0, released=[2])  # query 2 re-seeded on this scan
    again = lab.label(vq, p2v, xyz, 0)
    assert first[24:].tolist() == [2] * 4 and again[24:].tolist() == [3] * 4  # its next points: a new id
    assert again[16:24].tolist() == first[16:24].tolist()
    with pytest.raises(ValueError, match="logits"):
        ScanLabeler(OnlineOptions(merge=0.5)).label(vq, p2v, xyz, 0, None, vxyz)
    with pytest.raises(ValueError, match="centres"):
        ScanLabeler(OnlineOptions(merge=0.0, split=1.0)).label(vq, p2v, xyz, 0)
