"""Association scores against cases computed by hand, and against a plain-loop reading of the definition."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.eval.rules import add_scan, rules_for
from sft3d.ops.association import AssociationEval


def _ev(scans, min_points=(0, 50)):
    """scans: list of (sequence, gt ids, pred ids) with -1 meaning "no prediction"."""
    acc = AssociationEval(min_points)
    for seq, gt, pred in scans:
        gt, pred = np.asarray(gt, np.int64), np.asarray(pred, np.int64)
        acc.add_scan(seq, gt, pred, pred != -1)
    return acc.scores()


def ids(*runs):
    """ids((7, 3), (0, 2)) → [7, 7, 7, 0, 0]"""
    return np.concatenate([np.full(n, v, np.int64) for v, n in runs])


def test_ground_truth_against_itself_is_perfect_unfiltered_but_not_filtered_temporal():
    # object A: 100 points in scan 0, 30 in scan 1 (≤ 50: left out of the filtered ground truth there)
    s0 = ids((1, 100), (0, 20))
    s1 = ids((1, 30), (0, 20))
    pred0 = np.where(s0 == 0, -1, s0)
    pred1 = np.where(s1 == 0, -1, s1)
    r = _ev([("00", s0, pred0), ("00", s1, pred1)])
    assert r["s_assoc_temp"] == r["iou_star"] == r["s_assoc"] == 1.0
    # filtered temporal: |g| = 100, |p| = 130 (predictions keep all points), |p∩g| = 100
    assert r["s_assoc_temp_filtered"] == pytest.approx(100 / 130)
    assert r["iou_star_filtered"] == pytest.approx(100 / 130)
    # filtered scan-wise: scan 0 perfect, scan 1 has no ground truth left
    assert r["s_assoc_filtered"] == 1.0
    assert (r["n_gt"], r["n_gt_filtered"]) == (1, 1)


def test_empty_predictions_score_zero():
    gt = ids((1, 60), (2, 70), (0, 10))
    r = _ev([("00", gt, np.full(len(gt), -1))])
    assert r["s_assoc_temp"] == r["iou_star"] == r["s_assoc"] == 0.0 and r["n_gt"] == 2


def test_one_prediction_covering_two_objects():
    gt = ids((1, 60), (2, 40))
    pred = np.full(100, 9)
    r = _ev([("00", gt, pred)])
    # g1: (1/60)·60·(60/100) = 0.6; g2: (1/40)·40·(40/100) = 0.4
    assert r["s_assoc_temp"] == pytest.approx(0.5)
    assert r["iou_star"] == pytest.approx(0.5)


def test_one_object_split_in_two():
    gt = ids((1, 100))
    pred = ids((5, 70), (6, 30))
    r = _ev([("00", gt, pred)])
    # (1/100)·(70·0.7 + 30·0.3) = 0.58; best IoU 0.7
    assert r["s_assoc_temp"] == pytest.approx(0.58)
    assert r["iou_star"] == pytest.approx(0.7)


def test_prediction_larger_than_the_object():
    gt = ids((1, 50), (0, 50))
    pred = np.full(100, 3)
    r = _ev([("00", gt, pred)])
    assert r["s_assoc_temp"] == pytest.approx(0.5) and r["iou_star"] == pytest.approx(0.5)


def test_ids_reused_across_scans():
    # predicted id 5 is object A in scan 0 and object B in scan 1
    s0_gt, s1_gt = ids((1, 100)), ids((2, 100))
    r = _ev([("00", s0_gt, np.full(100, 5)), ("00", s1_gt, np.full(100, 5))])
    # temporal: |p5| = 200, each object IoU 100/200
    assert r["s_assoc_temp"] == pytest.approx(0.5) and r["iou_star"] == pytest.approx(0.5)
    assert r["s_assoc"] == 1.0  # every scan on its own is perfect


def test_object_present_in_some_scans_only():
    # A in both scans (100 + 100), B only in scan 1 (50 points), half of B predicted as id 2
    s0_gt, s0_pr = ids((1, 100)), ids((1, 100))
    s1_gt = ids((1, 100), (2, 50))
    s1_pr = ids((1, 100), (2, 25), (-1, 25))
    r = _ev([("00", s0_gt, s0_pr), ("00", s1_gt, s1_pr)])
    # B: |g| 50, |p| 25, ∩ 25 → IoU 0.5, S = (1/50)·25·0.5 = 0.25
    assert r["s_assoc_temp"] == pytest.approx((1 + 0.25) / 2)
    assert r["iou_star"] == pytest.approx((1 + 0.5) / 2)
    assert r["s_assoc"] == pytest.approx((1 + 1 + 0.25) / 3)  # (scan, instance) pairs: A@0, A@1, B@1


def test_small_ground_truth_points_take_no_part_in_filtered_intersections():
    # scan: A 60 points, C 40 points (≤ 50), one prediction over all 100
    gt = ids((1, 60), (3, 40))
    r = _ev([("00", gt, np.full(100, 4))])
    # filtered: only A; |p| still 100 → IoU 60/100; S = 0.6
    assert r["s_assoc_temp_filtered"] == pytest.approx(0.6) and r["n_gt_filtered"] == 1
    assert r["s_assoc_temp"] == pytest.approx(0.5) and r["n_gt"] == 2


def test_sequences_are_separate_keys():
    gt = ids((1, 100))
    r = _ev([("00", gt, np.full(100, 5)), ("01", gt, np.full(100, 5))])
    # the same ids in two sequences are two instances, each perfect
    assert r["s_assoc_temp"] == 1.0 and r["n_gt"] == 2


def _brute(scans, m):  # noqa: C901
    """The definition read literally, with dicts and loops (slow, obviously correct)."""
    from collections import defaultdict

    temporal = {}
    scan_sum, scan_n = 0.0, 0
    for seq, gt, pred in scans:
        t = temporal.setdefault(seq, (defaultdict(int), defaultdict(int), defaultdict(int)))
        g_s, p_s, inter = defaultdict(int), defaultdict(int), defaultdict(int)
        for g, p in zip(gt.tolist(), pred.tolist()):
            if p != -1:
                p_s[p] += 1
        counts = defaultdict(int)
        for g in gt.tolist():
            if g:
                counts[g] += 1
        for g, p in zip(gt.tolist(), pred.tolist()):
            if g and counts[g] > m:
                g_s[g] += 1
                if p != -1:
                    inter[(g, p)] += 1
        for d_all, d in zip(t, (g_s, p_s, inter)):
            for k, v in d.items():
                d_all[k] += v

        def score(gs, ps, it):
            total = 0.0
            for g, size in gs.items():
                total += sum(n * n / (size + ps[p] - n) for (gg, p), n in it.items() if gg == g) / size
            return total, len(gs)

        s, n = score(g_s, p_s, inter)
        scan_sum, scan_n = scan_sum + s, scan_n + n
    tot, n = 0.0, 0
    for g_s, p_s, inter in temporal.values():
        s, k = 0.0, 0
        for g, size in g_s.items():
            s += sum(c * c / (size + p_s[p] - c) for (gg, p), c in inter.items() if gg == g) / size
            k += 1
        tot, n = tot + s, n + k
    return tot / n, scan_sum / scan_n


def test_matches_the_literal_definition_on_random_scans():
    rng = np.random.default_rng(3)
    scans = []
    for seq in ("00", "01"):
        for _ in range(5):
            n = 400
            gt = rng.choice([0, 0, 11, 12, 13, 14 << 16 | 10, 99], size=n, p=[0.3, 0.1, 0.2, 0.15, 0.1, 0.1, 0.05])
            pred = rng.choice([-1, 1, 2, 3, 4, 5], size=n)
            scans.append((seq, gt.astype(np.int64), pred.astype(np.int64)))
    for m in (0, 50):
        expected_temp, expected_scan = _brute(scans, m)
        r = _ev(scans, min_points=(m,))
        suffix = "" if m == 0 else "_filtered"
        assert r[f"s_assoc_temp{suffix}"] == pytest.approx(expected_temp, rel=1e-12)
        assert r[f"s_assoc{suffix}"] == pytest.approx(expected_scan, rel=1e-12)


def test_semantickitti_conventions():
    """Classes 0, 1, 52, 99 are dropped; instance = full label; predicted 0 and -1 are no instance."""
    car = np.uint32(10) | (np.uint32(5) << 16)
    lab = np.array([car] * 60 + [40] * 30 + [52 | (7 << 16)] * 20 + [1] * 10, dtype=np.uint32)
    pred = np.array([3] * 60 + [0] * 30 + [3] * 20 + [3] * 10, dtype=np.int64)
    acc = AssociationEval()
    add_scan(acc, rules_for("semantickitti"), "00", lab, pred)
    r = acc.scores()
    # the 30 points of dropped classes (52 with an instance id, 1) vanish from |p| too: perfect
    assert r["n_gt"] == 1 and r["s_assoc_temp"] == 1.0
    # PandaSet: nothing dropped and every predicted label counts, so an all-0 prediction is one segment
    # of 120 points over both instances (car: 60 points, the class-52 one: 20)
    acc2 = AssociationEval()
    add_scan(acc2, rules_for("pandaset"), "00", lab, np.zeros(len(lab), np.int64))
    assert acc2.scores()["n_gt"] == 2
    assert acc2.scores()["s_assoc_temp"] == pytest.approx((60 / 120 + 20 / 120) / 2)
