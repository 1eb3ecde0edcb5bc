"""Bird's-eye-view geometry: convex hulls of point sets and the IoU of two convex polygons."""

from __future__ import annotations

import numpy as np

_CELL_OFFSET = 1 << 31


def pack_cells(ij: np.ndarray) -> np.ndarray:
    """(N,) int64 keys of (N, 2) integer BEV cell indices (each within ±2^31), one per cell."""
    ij = np.asarray(ij, dtype=np.int64)
    return (ij[:, 0] + _CELL_OFFSET) << 32 | (ij[:, 1] + _CELL_OFFSET)


def unpack_cells(keys: np.ndarray) -> np.ndarray:
    """(N, 2) int64 cell indices of packed keys."""
    # a cell of i ≥ 0 packs into the key's sign bit, which the arithmetic shift carries down: mask it off
    return np.stack([((keys >> 32) & 0xFFFFFFFF) - _CELL_OFFSET, (keys & 0xFFFFFFFF) - _CELL_OFFSET], 1)


def convex_hull(xy: np.ndarray) -> np.ndarray:
    """(H, 2) counter-clockwise hull vertices of (N, 2) points (Qhull; Andrew's monotone chain for
    the degenerate inputs Qhull refuses). Fewer than 3 distinct points, or collinear points, give a
    degenerate hull (area 0)."""
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) >= 8:
        from scipy.spatial import ConvexHull, QhullError

        try:
            return xy[ConvexHull(xy).vertices]  # counter-clockwise in 2D
        except QhullError:
            pass
    return _monotone_chain(xy)


def _monotone_chain(xy: np.ndarray) -> np.ndarray:
    pts = np.unique(xy, axis=0)  # sorted by x, then y
    if len(pts) < 3:
        return pts

    def half(points):
        chain: list[np.ndarray] = []
        for p in points:
            while len(chain) >= 2:
                o, a = chain[-2], chain[-1]
                if (a[0] - o[0]) * (p[1] - o[1]) - (a[1] - o[1]) * (p[0] - o[0]) <= 0:
                    chain.pop()
                else:
                    break
            chain.append(p)
        return chain

    lower = half(pts)
    upper = half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of two convex CCW polygons (Sutherland–Hodgman)."""
    out = [tuple(p) for p in subject]
    n = len(clip)
    for i in range(n):
        if not out:
            break
        a, b = clip[i], clip[(i + 1) % n]
        ex, ey = b[0] - a[0], b[1] - a[1]
        inp, out = out, []

        def side(p):
            return ex * (p[1] - a[1]) - ey * (p[0] - a[0])

        for j in range(len(inp)):
            cur, prev = inp[j], inp[j - 1]
            sc, sp = side(cur), side(prev)
            if sc >= 0:
                if sp < 0:
                    t = sp / (sp - sc)
                    out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
                out.append(cur)
            elif sp >= 0:
                t = sp / (sp - sc)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
    return np.array(out) if out else np.zeros((0, 2))


def hull_iou(a: np.ndarray, b: np.ndarray, area_a: float | None = None, area_b: float | None = None) -> float:
    """IoU of two convex CCW polygons; 0 when either is degenerate."""
    area_a = polygon_area(a) if area_a is None else area_a
    area_b = polygon_area(b) if area_b is None else area_b
    if area_a <= 0 or area_b <= 0:
        return 0.0
    inter = polygon_area(clip_convex(a, b))
    union = area_a + area_b - inter
    return inter / union if union > 0 else 0.0


def box_overlap(a_min, a_max, b_min, b_max) -> bool:
    return bool(np.all(a_min <= b_max) and np.all(b_min <= a_max))
