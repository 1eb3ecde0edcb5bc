"""The ground as a height and class raster over the street corridor, and rays against it.

Profile across the street (lateral distance from the road's centre line): road with a slight crown,
a parking strip in some stretches, a 15 cm curb, a sidewalk, then terrain that undulates away from the
sidewalk. Along the street: a gentle grade with slow waves.
"""

from __future__ import annotations

from collections import OrderedDict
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


def _bilinear(fx: np.ndarray, fy: np.ndarray, nx: int, ny: int, corners, safe: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Bilinear height at fractional grid coordinates (fx, fy) of an (nx, ny) grid; NaN outside it.
    ``corners(i, j)`` gives the heights of cells (i, j), (i+1, j), (i, j+1), (i+1, j+1) (arrays of
    global indices); points outside the grid look up the cell ``safe`` instead (one a block holds)."""
    i = np.floor(fx).astype(np.int64)
    j = np.floor(fy).astype(np.int64)
    ok = (i >= 0) & (j >= 0) & (i < nx - 1) & (j < ny - 1)
    i = np.where(ok, i, safe[0])
    j = np.where(ok, j, safe[1])
    u = fx - i
    v = fy - j
    h00, h10, h01, h11 = corners(i, j)
    h = h00 * (1 - u) * (1 - v) + h10 * u * (1 - v) + h01 * (1 - u) * v + h11 * u * v
    return np.where(ok, h, np.nan)


def _index_range(grid: GroundRaster | StreetGround, x: float, y: float, radius: float) -> tuple[int, int, int, int]:
    """Global cell indices [i0, i1) × [j0, j1) of the square of half-size ``radius`` around (x, y)."""
    i0 = max(0, int((x - radius - grid.x0) / grid.res))
    i1 = min(grid.shape[0], int((x + radius - grid.x0) / grid.res) + 1)
    j0 = max(0, int((y - radius - grid.y0) / grid.res))
    j1 = min(grid.shape[1], int((y + radius - grid.y0) / grid.res) + 1)
    return i0, i1, j0, j1


def _nearest_cell(grid: GroundRaster | StreetGround, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global indices of the cells nearest to (x, y), clipped to the grid."""
    i = np.clip(np.rint((np.asarray(x) - grid.x0) / grid.res).astype(np.int64), 0, grid.shape[0] - 1)
    j = np.clip(np.rint((np.asarray(y) - grid.y0) / grid.res).astype(np.int64), 0, grid.shape[1] - 1)
    return i, j


class GroundRaster:
    """Height (metres) and class of the ground on a regular grid in the world frame: a block of it.

    The grid is ``shape`` cells of ``res`` metres from (x0, y0); the block holds the cells from index
    (``i0``, ``j0``) on (all of them by default). Lookups index the grid globally, so a block answers
    bit for bit as the whole grid would, for any point whose cells it holds (a street's ground is built
    in blocks: :class:`StreetGround`)."""

    def __init__(
        self,
        x0: float,
        y0: float,
        res: float,
        height: np.ndarray,
        cls: np.ndarray,
        shape: tuple[int, int] | None = None,
        i0: int = 0,
        j0: int = 0,
    ):
        self.x0, self.y0, self.res = x0, y0, res
        self.height = height.astype(np.float32)
        self.cls = cls.astype(np.uint8)
        self.shape: tuple[int, int] = shape or (int(self.height.shape[0]), int(self.height.shape[1]))
        self.i0, self.j0 = i0, j0

    @classmethod
    def flat(cls, x_range=(-120, 120), y_range=(-120, 120), z: float = 0.0, res: float = 0.5, klass: int = ROAD):
        nx, ny = int((x_range[1] - x_range[0]) / res) + 1, int((y_range[1] - y_range[0]) / res) + 1
        return cls(x_range[0], y_range[0], res, np.full((nx, ny), z), np.full((nx, ny), klass))

    def _corners(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, ...]:
        """Heights of the cells (i, j), (i+1, j), (i, j+1), (i+1, j+1): flat takes, 3–4× faster than
        indexing with two arrays (the bulk of a scan's ground cost)."""
        self._check(i, j)
        m = self.height.shape[1]
        flat = (i - self.i0) * m + (j - self.j0)
        h = self.height.ravel()
        return h.take(flat), h.take(flat + m), h.take(flat + 1), h.take(flat + (m + 1))

    def _check(self, i: np.ndarray, j: np.ndarray, corner: int = 1) -> None:
        """Global cells (i, j) and up to ``corner`` cells beyond them must lie in the block: a cell
        outside it is a bug, which numpy would silently wrap around."""
        if self.height.shape == self.shape or not i.size:
            return
        li, lj = i - self.i0, j - self.j0
        n, m = self.height.shape
        if li.min() < 0 or lj.min() < 0 or li.max() + corner >= n or lj.max() + corner >= m:
            raise ValueError("a ground block was asked for cells it does not hold")

    def near(self, x: float, y: float, radius: float) -> GroundRaster:
        """The ground within ``radius`` of (x, y): this raster itself (it is all in memory)."""
        return self

    # --- lookups -------------------------------------------------------------------------------
    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height; NaN outside the grid."""
        fx = (np.asarray(x) - self.x0) / self.res
        fy = (np.asarray(y) - self.y0) / self.res
        return _bilinear(fx, fy, self.shape[0], self.shape[1], self._corners, (self.i0, self.j0))

    def class_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i, j = _nearest_cell(self, x, y)
        self._check(i, j, corner=0)
        return self.cls[i - self.i0, j - self.j0]

    def local_range(self, x: float, y: float, radius: float) -> tuple[float, float]:
        """Min and max height within a square of half-size ``radius`` around (x, y)."""
        i0, i1, j0, j1 = _index_range(self, x, y, radius)
        win = self.height[i0 - self.i0 : i1 - self.i0, j0 - self.j0 : j1 - self.j0]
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


TILE = 128  # cells along a tile's side (25.6 m at the street's 0.2 m)
CACHED_TILES = 1024  # tiles kept (≈ 80 KB each, ≈ 80 MB in all): one scan's block (± 100 m) spans ≈ 81


class StreetGround:
    """The ground of a street corridor: the grid over ``path``'s bounding box plus ``margin``, built in
    tiles of TILE × TILE cells as lookups reach them and kept in a bounded cache, so that memory is set
    by the sensor's reach, not by the street's length (a 4,541-scan street's whole grid is ≈ 100 M
    cells). Each cell's height and class are computed from its own position alone, so any tiling gives
    the bytes the whole grid gives.

    ``parking`` is a (k, 2) list of [s0, s1) stretches along the path (metres of arc length)."""

    def __init__(
        self,
        path: Path,
        road_center_offset: float,
        profile: StreetProfile,
        parking: np.ndarray,
        rng: np.random.Generator,
        margin: float = 115.0,
        res: float = 0.2,
    ):
        lo = path.xy.min(0) - margin
        hi = path.xy.max(0) + margin
        self.x0, self.y0, self.res = lo[0], lo[1], res
        self.shape = (int(np.ceil((hi[0] - lo[0]) / res)) + 1, int(np.ceil((hi[1] - lo[1]) / res)) + 1)
        self.path, self.offset, self.profile = path, road_center_offset, profile
        self.parking = np.asarray(parking, dtype=np.float64).reshape(-1, 2)
        # smooth undulation of the terrain: a few random plane waves (wave vector (2,) 1/m, phase)
        self.waves = []
        for _ in range(4):
            k = rng.uniform(2 * np.pi / 30, 2 * np.pi / 8) * np.array([np.cos(th := rng.uniform(0, np.pi)), np.sin(th)])
            self.waves.append((k, rng.uniform(0, 2 * np.pi)))
        self._tiles: OrderedDict[tuple[int, int], GroundRaster] = OrderedDict()
        self.tiles_built = 0  # how many tiles were computed (a tile evicted and needed again counts twice)

    # --- tiles ---------------------------------------------------------------------------------
    def _tile(self, ti: int, tj: int) -> GroundRaster:
        tile = self._tiles.get((ti, tj))
        if tile is not None:
            self._tiles.move_to_end((ti, tj))
            return tile
        tile = self._build(ti, tj)
        self._tiles[(ti, tj)] = tile
        if len(self._tiles) > CACHED_TILES:
            self._tiles.popitem(last=False)
        return tile

    def _build(self, ti: int, tj: int) -> GroundRaster:
        """Heights and classes of one tile's cells (the profile across the street, module docstring)."""
        profile, res = self.profile, self.res
        i0, j0 = ti * TILE, tj * TILE
        i1, j1 = min(self.shape[0], i0 + TILE), min(self.shape[1], j0 + TILE)
        X, Y = np.meshgrid(self.x0 + res * np.arange(i0, i1), self.y0 + res * np.arange(j0, j1), indexing="ij")
        x, y = X.ravel(), Y.ravel()
        s, lat = self.path.project(np.stack([x, y], 1))
        lat = lat - self.offset
        a = np.abs(lat)
        along = profile.grade * s + profile.wave_amplitude * np.sin(2 * np.pi * s / profile.wave_length)
        h = along.copy()
        in_road = a < profile.road_half_width
        h += np.where(in_road, profile.crown * (1 - (a / profile.road_half_width) ** 2), 0.0)
        side_walk_w = np.where(lat > 0, profile.sidewalk_left, profile.sidewalk_right)
        beyond = a >= profile.curb
        h += np.where(beyond, profile.curb_height, 0.0)
        terrain = a >= profile.curb + side_walk_w
        waves = np.zeros_like(h)
        for k, phase in self.waves:
            waves += np.sin(k[0] * x + k[1] * y + phase) / 4
        fade = np.clip((a - profile.curb - side_walk_w) / 4.0, 0, 1)  # the waves fade in off the sidewalk
        h += np.where(terrain, profile.terrain_amplitude * waves * fade + 0.02 * fade, 0.0)
        in_parking = np.zeros(len(s), dtype=bool)
        for s0, s1 in self.parking:
            in_parking |= (s >= s0) & (s < s1)
        klass = np.full(len(s), TERRAIN, dtype=np.uint8)
        klass[beyond & ~terrain] = SIDEWALK
        klass[~beyond] = ROAD
        klass[~beyond & ~in_road & in_parking] = PARKING
        shape = (i1 - i0, j1 - j0)
        self.tiles_built += 1
        return GroundRaster(self.x0, self.y0, res, h.reshape(shape), klass.reshape(shape), self.shape, i0, j0)

    def _gather(self, i: np.ndarray, j: np.ndarray, field: str) -> np.ndarray:
        """``field`` ("height" or "cls") of global cells (i, j) (same shapes, inside the grid)."""
        ti, tj = i // TILE, j // TILE
        key = ti * (self.shape[1] // TILE + 1) + tj
        out = np.empty(i.shape, dtype=np.float32 if field == "height" else np.uint8)
        for k in np.unique(key):
            m = key == k
            tile = self._tile(int(ti[m].flat[0]), int(tj[m].flat[0]))
            out[m] = getattr(tile, field)[i[m] - tile.i0, j[m] - tile.j0]
        return out

    def _corners(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, ...]:
        return tuple(self._gather(i + a, j + b, "height") for a, b in ((0, 0), (1, 0), (0, 1), (1, 1)))

    def near(self, x: float, y: float, radius: float) -> GroundRaster:
        """The block of the grid within ``radius`` of (x, y) (one cell more on each side), in memory:
        what one scan's rays look up."""
        i0, i1, j0, j1 = _index_range(self, x, y, radius + 2 * self.res)
        i0, j0 = max(0, i0 - 1), max(0, j0 - 1)
        i1, j1 = min(self.shape[0], i1 + 1), min(self.shape[1], j1 + 1)
        height = np.empty((i1 - i0, j1 - j0), dtype=np.float32)
        cls = np.empty((i1 - i0, j1 - j0), dtype=np.uint8)
        for ti in range(i0 // TILE, (i1 - 1) // TILE + 1):
            for tj in range(j0 // TILE, (j1 - 1) // TILE + 1):
                tile = self._tile(ti, tj)
                a0, a1 = max(i0, tile.i0), min(i1, tile.i0 + tile.height.shape[0])
                b0, b1 = max(j0, tile.j0), min(j1, tile.j0 + tile.height.shape[1])
                sel = (slice(a0 - tile.i0, a1 - tile.i0), slice(b0 - tile.j0, b1 - tile.j0))
                height[a0 - i0 : a1 - i0, b0 - j0 : b1 - j0] = tile.height[sel]
                cls[a0 - i0 : a1 - i0, b0 - j0 : b1 - j0] = tile.cls[sel]
        return GroundRaster(self.x0, self.y0, self.res, height, cls, self.shape, i0, j0)

    # --- lookups (as GroundRaster's, for points anywhere) --------------------------------------
    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height; NaN outside the grid."""
        fx = (np.asarray(x) - self.x0) / self.res
        fy = (np.asarray(y) - self.y0) / self.res
        # only points on the grid are looked up: a safe cell for the others would build a tile for nothing
        inside = (fx >= 0) & (fy >= 0) & (fx < self.shape[0] - 1) & (fy < self.shape[1] - 1)
        out = np.full(np.shape(fx), np.nan)
        out[inside] = _bilinear(fx[inside], fy[inside], self.shape[0], self.shape[1], self._corners)
        return out

    def class_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i, j = _nearest_cell(self, x, y)
        return self._gather(i, j, "cls")

    def local_range(self, x: float, y: float, radius: float) -> tuple[float, float]:
        return self.near(x, y, radius).local_range(x, y, radius)

    def intersect(self, origin: np.ndarray, d: np.ndarray, max_range: float, **kw) -> np.ndarray:
        return self.near(origin[0], origin[1], max_range).intersect(origin, d, max_range, **kw)
