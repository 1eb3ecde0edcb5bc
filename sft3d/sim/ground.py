"""The ground as a height and class raster over the street corridor, and rays against it.

Profile across the street (lateral distance from the road's centre line): road with a slight crown,
a parking strip in some stretches, a 15 cm curb, a sidewalk, then terrain that undulates away from the
sidewalk. Along the street: a gentle grade with slow waves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .path import Path

ROAD, PARKING, SIDEWALK, TERRAIN = 0, 1, 2, 3
SEMANTIC = np.array([40, 44, 48, 72], dtype=np.uint16)  # road, parking, sidewalk, terrain
REFLECTANCE = np.array([0.22, 0.24, 0.32, 0.18])


@dataclass(frozen=True)
class StreetProfile:
    road_half_width: float = 4.5  # two lanes of 3.2 m and margins
    strip_width: float = 2.2  # parking (or road) strip before the curb
    curb_height: float = 0.15
    sidewalk_left: float = 3.0
    sidewalk_right: float = 2.5
    crown: float = 0.04  # road centre this much above its edges
    grade: float = 0.01  # rise per metre along the street
    wave_amplitude: float = 0.3
    wave_length: float = 120.0
    terrain_amplitude: float = 0.25

    @property
    def curb(self) -> float:
        return self.road_half_width + self.strip_width


class GroundRaster:
    """Height (metres) and class of the ground on a regular grid in the world frame."""

    def __init__(self, x0: float, y0: float, res: float, height: np.ndarray, cls: np.ndarray):
        self.x0, self.y0, self.res = x0, y0, res
        self.height = height.astype(np.float32)
        self.cls = cls.astype(np.uint8)

    @classmethod
    def flat(cls, x_range=(-120, 120), y_range=(-120, 120), z: float = 0.0, res: float = 0.5, klass: int = ROAD):
        nx, ny = int((x_range[1] - x_range[0]) / res) + 1, int((y_range[1] - y_range[0]) / res) + 1
        return cls(x_range[0], y_range[0], res, np.full((nx, ny), z), np.full((nx, ny), klass))

    @classmethod
    def street(
        cls,
        path: Path,
        road_center_offset: float,
        profile: StreetProfile,
        parking: np.ndarray,
        rng: np.random.Generator,
        margin: float = 115.0,
        res: float = 0.2,
    ) -> GroundRaster:
        """Raster the corridor around ``path``; ``parking`` is a (k, 2) list of [s0, s1) stretches."""
        lo = path.xy.min(0) - margin
        hi = path.xy.max(0) + margin
        nx, ny = int(np.ceil((hi[0] - lo[0]) / res)) + 1, int(np.ceil((hi[1] - lo[1]) / res)) + 1
        gx = lo[0] + res * np.arange(nx)
        gy = lo[1] + res * np.arange(ny)
        X, Y = np.meshgrid(gx, gy, indexing="ij")
        s, lat = path.project(np.stack([X.ravel(), Y.ravel()], 1))
        lat = lat - road_center_offset
        a = np.abs(lat)
        along = profile.grade * s + profile.wave_amplitude * np.sin(2 * np.pi * s / profile.wave_length)
        h = along.copy()
        in_road = a < profile.road_half_width
        h += np.where(in_road, profile.crown * (1 - (a / profile.road_half_width) ** 2), 0.0)
        side_walk_w = np.where(lat > 0, profile.sidewalk_left, profile.sidewalk_right)
        beyond = a >= profile.curb
        h += np.where(beyond, profile.curb_height, 0.0)
        terrain = a >= profile.curb + side_walk_w
        # smooth undulation from a few random plane waves, faded in away from the sidewalk
        waves = np.zeros_like(h)
        for _ in range(4):
            k = rng.uniform(2 * np.pi / 30, 2 * np.pi / 8) * np.array([np.cos(th := rng.uniform(0, np.pi)), np.sin(th)])
            waves += np.sin(k[0] * X.ravel() + k[1] * Y.ravel() + rng.uniform(0, 2 * np.pi)) / 4
        fade = np.clip((a - profile.curb - side_walk_w) / 4.0, 0, 1)
        h += np.where(terrain, profile.terrain_amplitude * waves * fade + 0.02 * fade, 0.0)
        in_parking = np.zeros(len(s), dtype=bool)
        for s0, s1 in np.asarray(parking).reshape(-1, 2):
            in_parking |= (s >= s0) & (s < s1)
        klass = np.full(len(s), TERRAIN, dtype=np.uint8)
        klass[beyond & ~terrain] = SIDEWALK
        klass[~beyond] = ROAD
        klass[~beyond & ~in_road & in_parking] = PARKING
        return cls(lo[0], lo[1], res, h.reshape(nx, ny), klass.reshape(nx, ny))

    # --- lookups -------------------------------------------------------------------------------
    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height; NaN outside the raster."""
        fx = (np.asarray(x) - self.x0) / self.res
        fy = (np.asarray(y) - self.y0) / self.res
        i = np.floor(fx).astype(np.int64)
        j = np.floor(fy).astype(np.int64)
        nx, ny = self.height.shape
        ok = (i >= 0) & (j >= 0) & (i < nx - 1) & (j < ny - 1)
        i = np.where(ok, i, 0)
        j = np.where(ok, j, 0)
        u = fx - i
        v = fy - j
        H = self.height
        h = (
            H[i, j] * (1 - u) * (1 - v)
            + H[i + 1, j] * u * (1 - v)
            + H[i, j + 1] * (1 - u) * v
            + H[i + 1, j + 1] * u * v
        )
        return np.where(ok, h, np.nan)

    def class_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i = np.clip(np.rint((np.asarray(x) - self.x0) / self.res).astype(np.int64), 0, self.cls.shape[0] - 1)
        j = np.clip(np.rint((np.asarray(y) - self.y0) / self.res).astype(np.int64), 0, self.cls.shape[1] - 1)
        return self.cls[i, j]

    def local_range(self, x: float, y: float, radius: float) -> tuple[float, float]:
        """Min and max height within a square of half-size ``radius`` around (x, y)."""
        i0 = max(0, int((x - radius - self.x0) / self.res))
        i1 = min(self.height.shape[0], int((x + radius - self.x0) / self.res) + 1)
        j0 = max(0, int((y - radius - self.y0) / self.res))
        j1 = min(self.height.shape[1], int((y + radius - self.y0) / self.res) + 1)
        win = self.height[i0:i1, j0:j1]
        return float(win.min()), float(win.max())

    def intersect(
        self, origin: np.ndarray, d: np.ndarray, max_range: float, samples: int = 12, refine: int = 8
    ) -> np.ndarray:
        """Range to the ground along world-frame unit rays ``d`` (n, 3) from ``origin``; inf if none.

        The ray can only meet the ground between the local minimum and maximum heights: that range
        is sampled, the first crossing bracketed, then bisected.
        """
        n = len(d)
        t_out = np.full(n, np.inf)
        hmin, hmax = self.local_range(origin[0], origin[1], max_range)
        dz = d[:, 2]
        down = dz < -1e-6
        idx = np.flatnonzero(down)
        if len(idx) == 0:
            return t_out
        dd = d[idx]
        t_lo = (hmax + 0.01 - origin[2]) / dd[:, 2]
        t_hi = np.minimum((hmin - 0.01 - origin[2]) / dd[:, 2], max_range)
        ok = t_lo < t_hi
        idx, dd, t_lo, t_hi = idx[ok], dd[ok], np.maximum(t_lo[ok], 0.0), t_hi[ok]
        ts = t_lo[:, None] + (t_hi - t_lo)[:, None] * np.linspace(0, 1, samples)[None, :]

        def f(t, dd=dd):
            h = self.height_at(
                origin[0] + t * dd[:, [0]] if t.ndim == 2 else origin[0] + t * dd[:, 0],
                origin[1] + t * dd[:, [1]] if t.ndim == 2 else origin[1] + t * dd[:, 1],
            )
            z = origin[2] + t * (dd[:, [2]] if t.ndim == 2 else dd[:, 2])
            return np.where(np.isnan(h), 1.0, z - h)

        below = f(ts) <= 0
        hit = below.any(axis=1)
        k = np.argmax(below, axis=1)
        hit &= k > 0
        idx, dd, ts, k = idx[hit], dd[hit], ts[hit], k[hit]
        rows = np.arange(len(idx))
        a, b = ts[rows, k - 1], ts[rows, k]
        for _ in range(refine):
            m = 0.5 * (a + b)
            under = f(m, dd) <= 0
            b = np.where(under, m, b)
            a = np.where(under, a, m)
        t_out[idx] = 0.5 * (a + b)
        return t_out
