"""The street's centre line: a polyline parameterised by arc length, with projection of points onto it."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

SAMPLE_STEP = 0.5  # metres between path samples


class Path:
    """A 2D polyline resampled every SAMPLE_STEP metres; ``s`` is arc length from its first sample."""

    def __init__(self, xy: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        xy = xy[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        if s[-1] <= 0:
            raise ValueError("a path needs at least two distinct points")
        self.length = float(s[-1])
        self.s = np.arange(0.0, self.length + 1e-9, SAMPLE_STEP)
        self.xy = np.stack([np.interp(self.s, s, xy[:, 0]), np.interp(self.s, s, xy[:, 1])], axis=1)
        d = np.gradient(self.xy, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self._tree = cKDTree(self.xy)

    def point(self, s: np.ndarray) -> np.ndarray:
        """(n, 2) positions at arc lengths ``s``, extrapolated straight beyond the ends."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        sc = np.clip(s, 0.0, self.length)
        p = np.stack([np.interp(sc, self.s, self.xy[:, 0]), np.interp(sc, self.s, self.xy[:, 1])], axis=1)
        h = self.heading_at(sc)
        extra = (s - sc)[:, None]
        return p + extra * np.stack([np.cos(h), np.sin(h)], axis=1)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return np.interp(np.clip(s, 0.0, self.length), self.s, self.heading)

    def offset(self, s: np.ndarray, lateral: np.ndarray | float) -> np.ndarray:
        """(n, 2) points ``lateral`` metres to the left of the path at ``s``."""
        h = self.heading_at(np.atleast_1d(s))
        return self.point(s) + np.asarray(lateral)[..., None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) of (n, 2) points."""
        _, k = self._tree.query(xy)
        return self._along(xy, k)

    def project_near(self, xy: np.ndarray, s_hint: np.ndarray, window: float) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`project`, with each point's nearest sample sought only within ``window`` metres
        of arc length around its ``s_hint`` (n,): where the path comes back to a place it passed, the
        pass the point belongs to, not whichever pass is nearest."""
        xy = np.asarray(xy, dtype=np.float64)
        w = int(np.ceil(window / SAMPLE_STEP))
        centre = np.rint(np.asarray(s_hint, dtype=np.float64) / SAMPLE_STEP).astype(np.int64)
        cand = np.clip(centre[:, None] + np.arange(-w, w + 1), 0, len(self.s) - 1)
        d2 = ((self.xy[cand] - xy[:, None, :]) ** 2).sum(axis=-1)
        return self._along(xy, cand[np.arange(len(xy)), np.argmin(d2, axis=1)])

    def _along(self, xy: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and lateral offset of points ``xy`` (n, 2) from their samples ``k`` (n,)."""
        h = self.heading[k]
        rel = xy - self.xy[k]
        tx, ty = np.cos(h), np.sin(h)
        return self.s[k] + rel[:, 0] * tx + rel[:, 1] * ty, -rel[:, 0] * ty + rel[:, 1] * tx


def generated_path(rng: np.random.Generator, length: float) -> Path:
    """A street that runs straight, then bends (20–60° over 40–90 m), then runs straight again."""
    s = np.arange(0.0, length + SAMPLE_STEP, SAMPLE_STEP)
    bend_start = rng.uniform(0.15, 0.5) * length
    bend_len = rng.uniform(40, 90)
    turn = np.deg2rad(rng.uniform(20, 60)) * rng.choice([-1, 1])
    curvature = np.where((s >= bend_start) & (s < bend_start + bend_len), turn / bend_len, 0.0)
    heading = np.concatenate([[0.0], np.cumsum(curvature[:-1] * SAMPLE_STEP)])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1)[:-1] * SAMPLE_STEP, axis=0)]
    )
    return Path(xy)
