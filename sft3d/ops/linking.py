""" "++" linking: window-local segments → sequence-long tracks, one window boundary at a time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bev import convex_hull, hull_iou, polygon_area


@dataclass
class Hull:
    poly: np.ndarray
    area: float
    lo: np.ndarray
    hi: np.ndarray


def segment_centroids(xy: np.ndarray, labels: np.ndarray) -> dict[int, np.ndarray]:
    """BEV centroid (2,) of every segment (label > 0)."""
    m = labels > 0
    if not m.any():
        return {}
    ids, inv, counts = np.unique(labels[m], return_inverse=True, return_counts=True)
    cx = np.bincount(inv, xy[m, 0]) / counts
    cy = np.bincount(inv, xy[m, 1]) / counts
    return {int(i): np.array([x, y]) for i, x, y in zip(ids, cx, cy)}


def shifted(h: Hull, step: np.ndarray) -> Hull:
    return Hull(h.poly + step, h.area, h.lo + step, h.hi + step)


def segment_hulls(xy: np.ndarray, labels: np.ndarray, min_points: int) -> dict[int, Hull]:
    """BEV convex hull of every segment (label > 0) with at least ``min_points`` points."""
    out = {}
    m = labels > 0
    if not m.any():
        return out
    order = np.argsort(labels[m], kind="stable")
    lab = labels[m][order]
    pts = xy[m][order]
    cuts = np.flatnonzero(np.diff(lab)) + 1
    for chunk_lab, chunk in zip(np.split(lab, cuts), np.split(pts, cuts)):
        if len(chunk) < min_points:
            continue
        poly = convex_hull(chunk)
        out[int(chunk_lab[0])] = Hull(poly, polygon_area(poly), chunk.min(0), chunk.max(0))
    return out


def match(iou: np.ndarray, threshold: float) -> list[tuple[int, int, float]]:
    """One-to-one (Hungarian) pairs (row, col, iou) maximising total IoU among pairs above threshold."""
    if iou.size == 0:
        return []
    # imported here: scipy.optimize takes 0.5 s to import, which every command paid at start-up
    from scipy.optimize import linear_sum_assignment

    eligible = iou > threshold
    cost = np.where(eligible, -iou, 0.0)
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if eligible[r, c]]


def hull_links(
    prev: dict[int, Hull], nxt: dict[int, Hull], threshold: float, prev_moved: dict[int, Hull] | None = None
) -> list[tuple[int, int, float]]:
    """Links (prev id, next id, IoU) between the segments of two consecutive scans in one frame.

    ``prev_moved``: the same hulls moved by each segment's own motion; a pair's IoU is then the
    larger of the two, so moving objects can link without static ones losing anything."""
    a_ids, b_ids = sorted(prev), sorted(nxt)
    iou = np.zeros((len(a_ids), len(b_ids)))
    if not b_ids:
        return []
    # boxes first, all of b at once: hulls are clipped only where the boxes allow an IoU above the
    # threshold (hull ∩ ≤ box ∩, and I / (A + B − I) grows with I), so the links are the same
    b_lo = np.array([nxt[b].lo for b in b_ids])
    b_hi = np.array([nxt[b].hi for b in b_ids])
    b_area = np.array([nxt[b].area for b in b_ids])
    for i, a in enumerate(a_ids):
        candidates = [prev[a]] + ([prev_moved[a]] if prev_moved and a in prev_moved else [])
        for ha in candidates:
            side = np.clip(np.minimum(ha.hi, b_hi) - np.maximum(ha.lo, b_lo), 0.0, None)
            inter = np.minimum(side[:, 0] * side[:, 1], np.minimum(ha.area, b_area))
            union = ha.area + b_area - inter
            bound = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
            for j in np.flatnonzero(bound > threshold - 1e-9).tolist():  # the margin: float ties
                hb = nxt[b_ids[j]]
                iou[i, j] = max(iou[i, j], hull_iou(ha.poly, hb.poly, ha.area, hb.area))
    return [(a_ids[r], b_ids[c], v) for r, c, v in match(iou, threshold)]


def boundary_links(
    a_xy: np.ndarray,
    a_labels: np.ndarray,
    b_xy: np.ndarray,
    b_labels: np.ndarray,
    threshold: float,
    min_points: int,
    before: tuple[np.ndarray, np.ndarray] | None = None,
    steps: int = 1,
    hulls: tuple[dict[int, Hull] | None, dict[int, Hull] | None] = (None, None),
) -> list[tuple[int, int, float]]:
    """Links across a window boundary: segments of window k's last scan (``a``) and window k+1's
    first scan (``b``), BEV points in one frame. ``before``: (xy, labels) of the scan before ``a``; each
    hull of ``a`` is then also tried moved by its segment's centroid step × ``steps`` (scans between
    the two boundary scans), so moving objects link too. None: the plain rule. ``hulls``: ``a``'s and
    ``b``'s :func:`segment_hulls` when the caller has them already (None: computed here)."""
    a_hulls = segment_hulls(a_xy, a_labels, min_points) if hulls[0] is None else hulls[0]
    b_hulls = segment_hulls(b_xy, b_labels, min_points) if hulls[1] is None else hulls[1]
    moved = None
    if before is not None:
        now = segment_centroids(a_xy, a_labels)
        prev = segment_centroids(*before)
        moved = {i: shifted(h, steps * (now[i] - prev[i])) for i, h in a_hulls.items() if i in prev}
    return hull_links(a_hulls, b_hulls, threshold, moved)


def centroid_links(
    prev: dict[int, np.ndarray], nxt: dict[int, np.ndarray], radius: float
) -> list[tuple[int, int, float]]:
    """One-to-one (Hungarian) links (prev id, next id, distance) between segment centroids (2,) closer
    than ``radius`` metres, minimising the total distance."""
    if not prev or not nxt:
        return []
    from scipy.optimize import linear_sum_assignment

    a_ids, b_ids = sorted(prev), sorted(nxt)
    dist = np.linalg.norm(np.array([prev[a] for a in a_ids])[:, None] - np.array([nxt[b] for b in b_ids])[None], axis=2)
    near = dist < radius
    rows, cols = linear_sum_assignment(np.where(near, dist, radius + dist.max()))
    return [(a_ids[r], b_ids[c], float(dist[r, c])) for r, c in zip(rows, cols) if near[r, c]]


def overlap_links(prev: np.ndarray, nxt: np.ndarray, threshold: float, min_points: int) -> list[tuple[int, int, float]]:
    """Links by point IoU between two labellings of the same points (windows that share scans)."""
    sa = np.unique(prev[prev > 0], return_counts=True)
    sb = np.unique(nxt[nxt > 0], return_counts=True)
    a_ids = sa[0][sa[1] >= min_points]
    b_ids = sb[0][sb[1] >= min_points]
    if len(a_ids) == 0 or len(b_ids) == 0:
        return []
    size_a = dict(zip(*sa))
    size_b = dict(zip(*sb))
    both = (prev > 0) & (nxt > 0)
    pairs, inter = np.unique(np.stack([prev[both], nxt[both]], 1), axis=0, return_counts=True)
    ia = {v: i for i, v in enumerate(a_ids.tolist())}
    ib = {v: i for i, v in enumerate(b_ids.tolist())}
    iou = np.zeros((len(a_ids), len(b_ids)))
    for (a, b), n in zip(pairs.tolist(), inter.tolist()):
        if a in ia and b in ib:
            iou[ia[a], ib[b]] = n / (size_a[a] + size_b[b] - n)
    return [(int(a_ids[r]), int(b_ids[c]), v) for r, c, v in match(iou, threshold)]
