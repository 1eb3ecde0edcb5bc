"""Association scores of a per-point instance labelling against ground truth (UNIT / SFT3D semantics).

For ground-truth instances g and predicted segments s, sizes accumulated over the scans that share an
evaluation key (a sequence for the temporal scores, a scan for the scan-wise ones)::

    S_assoc = 1/|G| Σ_g 1/|g| Σ_{s: s∩g≠∅} |s∩g| · IoU(s, g)        IoU* = 1/|G| Σ_g max_s IoU(s, g)

Per scan, a ground-truth id enters only when it has more than ``min_points`` points in that scan; the
points of smaller ids take no part in sizes or intersections (the filter applies to ground truth only,
so predictions keep counting every point: ground truth scored against itself is below 1.0 filtered).
The overall score is the mean over every (key, g) pair of all keys.

Everything is vectorised per scan (np.unique on ids, never a loop over points or id pairs) and memory is
O(number of ids): per-key tallies are compacted as scans stream in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

COMPACT_EVERY = 128  # scans between compactions of a key's tallies


def _sum_by_id(ids: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique sorted ids and their summed counts."""
    if len(ids) == 0:
        return ids.astype(np.int64), counts.astype(np.int64)
    u, inv = np.unique(ids, return_inverse=True)
    return u, np.bincount(inv, weights=counts, minlength=len(u)).astype(np.int64)


def _sum_by_pair(g: np.ndarray, p: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique (g, p) pairs (sorted by g, then p) and their summed counts."""
    if len(g) == 0:
        e = np.zeros(0, np.int64)
        return e, e.copy(), e.copy()
    order = np.lexsort((p, g))
    g, p, c = g[order], p[order], c[order]
    start = np.ones(len(g), dtype=bool)
    start[1:] = (g[1:] != g[:-1]) | (p[1:] != p[:-1])
    idx = np.flatnonzero(start)
    return g[idx], p[idx], np.add.reduceat(c, idx).astype(np.int64)


@dataclass
class Tally:
    """Sizes and intersections of one evaluation key: |g| per gt id, |p| per predicted id, |p∩g| per pair."""

    gt: list = field(default_factory=list)
    pred: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    n_added: int = 0

    def add(self, gt_ids, gt_sizes, pred_ids, pred_sizes, pair_g, pair_p, pair_n) -> None:
        self.gt.append((gt_ids, gt_sizes))
        self.pred.append((pred_ids, pred_sizes))
        self.pairs.append((pair_g, pair_p, pair_n))
        self.n_added += 1
        if self.n_added % COMPACT_EVERY == 0:
            self.compact()

    def compact(self) -> None:
        def cat(parts, k):
            return np.concatenate([x[k] for x in parts]) if parts else np.zeros(0, np.int64)

        self.gt = [_sum_by_id(cat(self.gt, 0), cat(self.gt, 1))]
        self.pred = [_sum_by_id(cat(self.pred, 0), cat(self.pred, 1))]
        self.pairs = [_sum_by_pair(cat(self.pairs, 0), cat(self.pairs, 1), cat(self.pairs, 2))]

    def score(self) -> Score:
        self.compact()
        (gt_ids, gt_sizes), (pred_ids, pred_sizes), (pg, pp, pn) = self.gt[0], self.pred[0], self.pairs[0]
        return score_from_sizes(gt_ids, gt_sizes, pred_ids, pred_sizes, pg, pp, pn)


@dataclass
class Score:
    """Sums over ground-truth instances, so that scores of several keys add up."""

    sum_assoc: float = 0.0
    sum_max_iou: float = 0.0
    n_gt: int = 0

    def __add__(self, other: Score) -> Score:
        return Score(self.sum_assoc + other.sum_assoc, self.sum_max_iou + other.sum_max_iou, self.n_gt + other.n_gt)

    @property
    def s_assoc(self) -> float:
        return self.sum_assoc / self.n_gt if self.n_gt else float("nan")

    @property
    def iou_star(self) -> float:
        return self.sum_max_iou / self.n_gt if self.n_gt else float("nan")


def score_from_sizes(gt_ids, gt_sizes, pred_ids, pred_sizes, pair_g, pair_p, pair_n) -> Score:
    """S_assoc and IoU* sums from sorted unique ids with sizes and the (g, p, |p∩g|) pairs."""
    n_gt = len(gt_ids)
    if n_gt == 0:
        return Score()
    if len(pair_g) == 0:
        return Score(0.0, 0.0, n_gt)
    gi = np.searchsorted(gt_ids, pair_g)
    pi = np.searchsorted(pred_ids, pair_p)
    inter = pair_n.astype(np.float64)
    iou = inter / (gt_sizes[gi] + pred_sizes[pi] - inter)
    per_gt = np.bincount(gi, weights=inter * iou, minlength=n_gt) / gt_sizes
    best = np.zeros(n_gt)
    np.maximum.at(best, gi, iou)
    return Score(float(per_gt.sum()), float(best.sum()), n_gt)


def scan_tallies(gt: np.ndarray, pred: np.ndarray, pred_valid: np.ndarray, min_points: tuple[int, ...]):
    """Per-scan sizes and intersections, once per ground-truth filter.

    gt: (N,) int64 ground-truth instance ids, 0 = no instance. pred: (N,) int64 predicted ids.
    pred_valid: (N,) bool, False where the prediction means "no instance".
    Returns ``{min_points: (gt_ids, gt_sizes, pred_ids, pred_sizes, pair_g, pair_p, pair_n)}``.
    """
    pred_ids, pred_sizes = np.unique(pred[pred_valid], return_counts=True)
    has_gt = gt != 0
    g_u, g_inv, g_c = np.unique(gt[has_gt], return_inverse=True, return_counts=True)
    both = pred_valid[has_gt]
    gi = g_inv[both]
    pv = pred[has_gt][both]
    p_u, p_inv = np.unique(pv, return_inverse=True)
    codes, pair_n = np.unique(gi.astype(np.int64) * max(len(p_u), 1) + p_inv, return_counts=True)
    pair_gi = codes // max(len(p_u), 1)
    pair_p = p_u[codes % max(len(p_u), 1)] if len(p_u) else np.zeros(0, np.int64)
    out = {}
    for m in min_points:
        keep = g_c > m  # strict, per scan
        pk = keep[pair_gi]
        out[m] = (
            g_u[keep].astype(np.int64),
            g_c[keep].astype(np.int64),
            pred_ids.astype(np.int64),
            pred_sizes.astype(np.int64),
            g_u[pair_gi[pk]].astype(np.int64),
            pair_p[pk].astype(np.int64),
            pair_n[pk].astype(np.int64),
        )
    return out


class AssociationEval:
    """Streams scans in; ``result()`` gives the temporal (per sequence) and scan-wise scores."""

    def __init__(self, min_points: tuple[int, ...] = (0, 50)):
        self.min_points = tuple(min_points)
        self.temporal: dict[tuple[str, int], Tally] = {}
        self.scanwise: dict[tuple[str, int], Score] = {}
        self.n_scans: dict[str, int] = {}
        self._scored: dict[tuple[str, int], tuple[int, Score]] = {}  # (scans added, score) per key

    def add_scan(self, sequence: str, gt: np.ndarray, pred: np.ndarray, pred_valid: np.ndarray) -> None:
        if not (len(gt) == len(pred) == len(pred_valid)):
            raise ValueError(f"length mismatch: gt {len(gt)}, pred {len(pred)}, valid {len(pred_valid)}")
        self.n_scans[sequence] = self.n_scans.get(sequence, 0) + 1
        for m, t in scan_tallies(
            np.asarray(gt, np.int64), np.asarray(pred, np.int64), pred_valid, self.min_points
        ).items():
            self.temporal.setdefault((sequence, m), Tally()).add(*t)
            self.scanwise[(sequence, m)] = self.scanwise.get((sequence, m), Score()) + score_from_sizes(*t)

    def scores(self, sequence: str | None = None) -> dict[str, float]:
        """The six scores (and ground-truth counts) over all sequences, or one."""
        seqs = [sequence] if sequence is not None else sorted(self.n_scans)
        out: dict[str, float] = {}
        for m in self.min_points:
            temporal = sum((self._temporal_score(s, m) for s in seqs), Score())
            scanwise = sum((self.scanwise.get((s, m), Score()) for s in seqs), Score())
            suffix = "" if m == 0 else "_filtered"
            out[f"s_assoc_temp{suffix}"] = temporal.s_assoc
            out[f"iou_star{suffix}"] = temporal.iou_star
            out[f"s_assoc{suffix}"] = scanwise.s_assoc
            out[f"n_gt{suffix}"] = temporal.n_gt
        out["n_scans"] = sum(self.n_scans.get(s, 0) for s in seqs)
        return out

    def _temporal_score(self, seq: str, m: int) -> Score:
        tally = self.temporal.get((seq, m))
        if tally is None:
            return Score()
        cached = self._scored.get((seq, m))
        if cached is None or cached[0] != tally.n_added:
            cached = (tally.n_added, tally.score())
            self._scored[(seq, m)] = cached
        return cached[1]
