"""``sft3d eval``: score a per-point instance labelling (a pipeline artifact or a folder of exported
files) against a dataset's ground truth, with each dataset's conventions."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..data.base import EvalRules, Sequence
from ..errors import InputError
from ..ops.association import AssociationEval
from ..ops.labels import class_mask

METRIC_KEYS = ("s_assoc_temp", "iou_star", "s_assoc", "s_assoc_temp_filtered", "iou_star_filtered", "s_assoc_filtered")
FILTER_POINTS = 50


def ground_truth_ids(labels: np.ndarray) -> np.ndarray:
    """(N,) int64 instance ids from raw uint32 labels: the full label where instance bits are set, else 0."""
    labels = labels.astype(np.int64)
    return np.where((labels >> 16) != 0, labels, 0)


def add_scan(
    acc: AssociationEval,
    rules: EvalRules,
    sequence: str,
    labels: np.ndarray,
    pred: np.ndarray,
    oracle: OracleIds | None = None,
) -> None:
    """Apply the dataset's conventions to one scan and feed it to the accumulator (with ``oracle``, the
    scan's segments first get the ids of perfect association, :class:`OracleIds`)."""
    keep = ~class_mask(labels, rules.ignore_classes)
    gt = ground_truth_ids(labels[keep])
    p = pred[keep].astype(np.int64)
    valid = ~np.isin(p, rules.no_instance) if rules.no_instance else np.ones(len(p), dtype=bool)
    if oracle is not None:
        p = oracle.relabel(gt, p, valid)
    acc.add_scan(sequence, gt, p, valid)


class OracleIds:
    """Perfect association of given segments: each scan's segments keep their shape, and each gets the
    ground-truth instance it overlaps most as its id (so the same object has one id in every scan);
    a segment whose largest overlap is no instance, or an instance another segment of the scan
    overlaps more, gets an id of its own, never used again. What a tracker could at best make of
    these segments: the score with it, beside the score as predicted, separates the segmentation
    from the association."""

    def __init__(self) -> None:
        self._fresh = 1 << 40  # ids of their own count up from here (ground-truth ids are 32-bit labels)

    def relabel(self, gt: np.ndarray, pred: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(N,) int64 ids: ``pred``'s segments (valid points) renamed; invalid points unchanged."""
        out = pred.copy()
        if not valid.any():
            return out
        seg, seg_of = np.unique(pred[valid], return_inverse=True)
        inst, inst_of = np.unique(gt[valid], return_inverse=True)
        overlap = np.zeros((len(seg), len(inst)), dtype=np.int64)
        np.add.at(overlap, (seg_of, inst_of), 1)
        best = overlap.argmax(1)
        best_n = overlap[np.arange(len(seg)), best]
        names = np.empty(len(seg), dtype=np.int64)
        taken: set[int] = set()
        for s in np.argsort(-best_n, kind="stable"):  # the larger overlap keeps the instance
            g = int(inst[best[s]])
            if g != 0 and g not in taken:
                names[s] = g
                taken.add(g)
            else:
                names[s] = self._fresh
                self._fresh += 1
        out[valid] = names[seg_of]
        return out


def read_prediction_file(path: Path, n_points: int) -> np.ndarray:
    """(N,) int64 predicted ids from a ``.seg`` (int32) or ``.label`` (instance = high 16 bits) file."""
    if not path.is_file():
        raise InputError(path, "prediction file missing for this scan")
    if path.suffix == ".label":
        raw = np.fromfile(path, dtype="<u4")
        pred = (raw >> 16).astype(np.int64)
    else:
        pred = np.fromfile(path, dtype="<i4").astype(np.int64)
    if len(pred) != n_points:
        raise InputError(path, f"{len(pred)} predicted values for {n_points} points")
    return pred


def predictions_from_dir(pred_dir: Path, dataset) -> Iterator[tuple[str, str, np.ndarray]]:
    """``DIR/<sequence>/<scan>.seg`` (or ``.label``) for every scan of the dataset."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "prediction folder not found")
    for seq_id in dataset.sequence_ids:
        seq = dataset.sequence(seq_id)
        d = pred_dir / seq_id
        if not d.is_dir():
            raise InputError(d, "no predictions for this sequence")
        fmt = "seg" if any(d.glob("*.seg")) else "label"
        for scan in seq.scan_ids:
            yield seq_id, scan, read_prediction_file(d / f"{scan}.{fmt}", seq.n_points(scan))


def evaluate(
    dataset,
    predictions: Iterator[tuple[str, str, np.ndarray]],
    rules: EvalRules,
    progress=None,
    oracle_ids: bool = False,
) -> AssociationEval:
    """Score ``(sequence, scan, (N,) ids)`` predictions against the dataset's labels (``oracle_ids``:
    their segments with the ids of perfect association, :class:`OracleIds`)."""
    acc = AssociationEval(min_points=(0, FILTER_POINTS))
    oracle = OracleIds() if oracle_ids else None
    seqs: dict[str, Sequence] = {}
    for seq_id, scan, pred in predictions:
        seq = seqs.get(seq_id) or seqs.setdefault(seq_id, dataset.sequence(seq_id))
        if not seq.has_labels:
            raise InputError(seq.label_file(scan).parent, "no ground-truth labels for this sequence")
        labels = seq.labels(scan)
        if labels is None:
            continue  # a sweep between labelled key frames (nuScenes): aggregated, never scored
        if len(pred) != len(labels):
            raise InputError(seq.label_file(scan), f"{len(labels)} labels but {len(pred)} predicted values")
        add_scan(acc, rules, seq_id, labels, pred, oracle)
        if progress is not None:
            progress(seq_id, scan)
    return acc


def result_rows(acc: AssociationEval, source: str, dataset_identity: dict) -> dict[str, list]:
    """Columns for the metrics table: one row per sequence and one for all of them."""
    rows: dict[str, list] = {k: [] for k in ("scope", *METRIC_KEYS, "n_gt", "n_gt_filtered", "n_scans")}
    scopes = sorted(acc.n_scans) + ["all"]
    for scope in scopes:
        scores = acc.scores(None if scope == "all" else scope)
        rows["scope"].append(scope)
        for k in (*METRIC_KEYS, "n_gt", "n_gt_filtered", "n_scans"):
            rows[k].append(scores[k])
    n = len(scopes)
    rows["source"] = [source] * n
    rows["dataset_root"] = [dataset_identity.get("root", "")] * n
    rows["evaluated_at"] = [time.time()] * n
    return rows


def rules_for(preset: str | None) -> EvalRules:
    """The evaluation rules of a dataset preset (declared by its adapter in ``sft3d/data/``)."""
    from ..data.registry import preset as find_preset

    return find_preset(preset or "semantickitti").rules
