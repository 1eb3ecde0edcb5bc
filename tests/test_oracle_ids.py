"""Scoring with perfect association (`sft3d eval --oracle-ids`): hand-made scans."""

from __future__ import annotations

import numpy as np

from sft3d.data.semantickitti import RULES
from sft3d.eval.rules import FILTER_POINTS, OracleIds, add_scan
from sft3d.ops.association import AssociationEval

CAR, ROAD = 10, 40


def _labels(instances: list[int]) -> np.ndarray:
    """Raw SemanticKITTI labels: instance i > 0 is a car (i << 16 | 10), 0 is road."""
    inst = np.asarray(instances, dtype=np.uint32)
    return np.where(inst > 0, (inst << 16) | CAR, ROAD).astype(np.uint32)


def _score(scans, oracle: bool) -> dict:
    acc = AssociationEval(min_points=(0, FILTER_POINTS))
    o = OracleIds() if oracle else None
    for labels, pred in scans:
        add_scan(acc, RULES, "00", labels, pred, o)
    return acc.scores()


def test_perfect_segments_with_ids_that_change_every_scan():
    # two cars, segmented exactly in both scans, but the tracker swapped their ids between scans
    gt = _labels([1, 1, 1, 2, 2, 0, 0])
    scan0 = np.array([5, 5, 5, 6, 6, 0, 0])
    scan1 = np.array([6, 6, 6, 5, 5, 0, 0])
    as_predicted = _score([(gt, scan0), (gt, scan1)], oracle=False)
    oracle = _score([(gt, scan0), (gt, scan1)], oracle=True)
    assert as_predicted["s_assoc"] == 1.0  # each scan on its own is perfect
    assert as_predicted["s_assoc_temp"] < 1.0  # over time the ids are wrong
    assert oracle["s_assoc_temp"] == 1.0 and oracle["iou_star"] == 1.0


def test_oracle_keeps_each_scans_segments_and_gives_an_instance_to_one_segment_only():
    o = OracleIds()
    gt = np.array([7, 7, 7, 7, 0, 0, 9], dtype=np.int64) << 16
    pred = np.array([1, 1, 1, 2, 3, 3, 4])  # car 7 split in two; a segment on road; car 9
    valid = np.ones(7, dtype=bool)
    out = o.relabel(gt, pred, valid)
    assert out[0] == out[1] == out[2] == 7 << 16  # the larger part of car 7 gets its id
    assert out[3] not in (7 << 16, 9 << 16, 0) and out[4] == out[5] != out[3]  # the others: their own ids
    assert out[6] == 9 << 16
    assert len(np.unique(out)) == len(np.unique(pred))  # no two segments merged
    # ids of their own are never reused in a later scan
    again = o.relabel(gt, pred, valid)
    assert not set(again[[3, 4]]) & set(out[[3, 4]])
    # points that are not predicted as an instance stay as they are
    valid[6] = False
    assert o.relabel(gt, pred, valid)[6] == 4
