"""One street where the ego's passes meet.

A real trajectory comes back to places it passed (SemanticKITTI 00 drives around blocks and over the
same streets again). A street laid along every pass would stand the buildings, trees and parked cars
of each pass where passes meet, one pass's on top of another's and across another's road: the shapes
within 100 m of the sensor went from 427 a scan (KITTI 00's first 120 poses) to 1,041 on average
over its 4,541 (docs/results/scale.md). Here the street is kept as one:

- no static shape stands on any pass's road corridor (lanes and parking strip: what the ground
  calls road or parking), and no parked car on another pass's lanes;
- a placement (a building, a tree with its crown, a pole with its sign, a parked car) laid from a
  later pass does not go where an earlier pass placed one: an occupancy grid of ``CELL`` metres
  holds, per cell, the arc length of the first placement that claimed it.

"Later pass" is said along the path: two placements laid from arc lengths more than ``PASS_GAP``
apart are of different passes, and the one of smaller arc length (driven first) wins. Within one
pass nothing changes: its shapes may touch each other (a hedge at a facade, crowns over crowns), as
they did before, so a street that never comes back (every generated one) keeps every shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .path import Path

PASS_GAP = 200.0  # m of arc length: a generated bend brings its own shapes together within ≈ 130 m
CELL = 1.0  # m, the occupancy grid's cell
OUTLINE_STEP = 0.5  # m between the points that stand for a footprint's outline


@dataclass(frozen=True)
class Footprint:
    """Shapes seen from above, n of them: ellipses (a circle: equal half axes; axes along x, y) or
    rectangles rotated by ``yaw`` about their centre. ``center`` (n, 2) and ``half`` (n, 2) metres
    in the world frame, ``yaw`` (n,) radians, ``rect`` (n,) bool."""

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    rect: np.ndarray

    @staticmethod
    def of(items: list[tuple[np.ndarray, np.ndarray, float, bool]]) -> Footprint:
        """From (centre (2,), half extents (2,), yaw, is a rectangle) per shape."""
        return Footprint(
            np.array([np.asarray(c, dtype=np.float64)[:2] for c, _, _, _ in items]).reshape(-1, 2),
            np.array([np.asarray(h, dtype=np.float64)[:2] for _, h, _, _ in items]).reshape(-1, 2),
            np.array([float(y) for _, _, y, _ in items]),
            np.array([bool(r) for _, _, _, r in items], dtype=bool),
        )

    def outline(self) -> np.ndarray:
        """(m, 2) points on every shape's outline, at most ``OUTLINE_STEP`` apart, and its centre."""
        out = [self.center]
        for (cx, cy), (a, b), yaw, rect in zip(self.center, self.half, self.yaw, self.rect, strict=True):
            n = max(8, int(np.ceil(4 * max(a, b) / OUTLINE_STEP)) * 2)
            if rect:
                u = np.linspace(-1.0, 1.0, max(2, int(np.ceil(2 * a / OUTLINE_STEP)) + 1))
                v = np.linspace(-1.0, 1.0, max(2, int(np.ceil(2 * b / OUTLINE_STEP)) + 1))
                lx = np.concatenate([u * a, u * a, np.full(len(v), -a), np.full(len(v), a)])
                ly = np.concatenate([np.full(len(u), -b), np.full(len(u), b), v * b, v * b])
            else:
                th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
                lx, ly = a * np.cos(th), b * np.sin(th)
                yaw = 0.0
            c, s = np.cos(yaw), np.sin(yaw)
            out.append(np.stack([cx + c * lx - s * ly, cy + s * lx + c * ly], axis=1))
        return np.concatenate(out)

    def cells(self, grow: float) -> np.ndarray:
        """Keys (:func:`cell_key`) of the grid cells whose centres lie within a shape grown by
        ``grow`` metres (a superset of the cells the shape touches when ``grow`` ≥ half a diagonal)."""
        out = []
        for (cx, cy), (a, b), yaw, rect in zip(self.center, self.half, self.yaw, self.rect, strict=True):
            reach = float(np.hypot(a, b) if rect else max(a, b)) + grow
            ix = np.arange(np.floor((cx - reach) / CELL), np.floor((cx + reach) / CELL) + 1)
            iy = np.arange(np.floor((cy - reach) / CELL), np.floor((cy + reach) / CELL) + 1)
            gx, gy = np.meshgrid(ix, iy, indexing="ij")
            dx, dy = (gx.ravel() + 0.5) * CELL - cx, (gy.ravel() + 0.5) * CELL - cy
            if rect:
                c, s = np.cos(yaw), np.sin(yaw)
                lx, ly = c * dx + s * dy, -s * dx + c * dy
                inside = (np.abs(lx) <= a + grow) & (np.abs(ly) <= b + grow)
            else:
                inside = (dx / (a + grow)) ** 2 + (dy / (b + grow)) ** 2 <= 1.0
            out.append(cell_key(gx.ravel()[inside], gy.ravel()[inside]))
        return np.unique(np.concatenate(out)) if out else np.zeros(0, np.int64)


def cell_key(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """One int64 per grid cell (integer cell coordinates within ± 2²⁰, i.e. ± 1,000 km at 1 m)."""
    return ((np.asarray(ix, np.int64) + (1 << 20)) << 21) | (np.asarray(iy, np.int64) + (1 << 20))


@dataclass(frozen=True)
class Placement:
    """One thing laid along the street: laid from arc length ``s`` (m) of the path; ``footprint``: all
    its shapes (what it occupies), ``base``: the part that stands on the ground (a tree's trunk, not its
    crown, which may hang over a road); ``parked``: a parked car, on its own pass's parking strip."""

    s: float
    footprint: Footprint
    base: Footprint
    parked: bool = False


@dataclass(frozen=True)
class Roads:
    """The road corridor around ``path``: its centre line ``center`` metres left of the path; lanes
    within ``lanes`` metres of it, lanes and parking strip within ``corridor`` (the curb)."""

    path: Path
    center: float
    lanes: float
    corridor: float

    def blocked(self, placements: list[Placement]) -> np.ndarray:
        """(P,) bool: the placement's base stands on a road it must not stand on — any pass's corridor
        for a static thing, another pass's lanes for a parked car (the ground's own rule: a point's
        class follows its nearest path sample, :class:`~sft3d.sim.ground.StreetGround`)."""
        if not placements:
            return np.zeros(0, dtype=bool)
        outlines = [p.base.outline() for p in placements]
        owner = np.repeat(np.arange(len(placements)), [len(o) for o in outlines])
        s, lat = self.path.project(np.concatenate(outlines))
        a = np.abs(lat - self.center)
        own_s = np.array([p.s for p in placements])[owner]
        parked = np.array([p.parked for p in placements])[owner]
        hit = np.where(parked, (a < self.lanes) & (np.abs(s - own_s) > PASS_GAP), a < self.corridor)
        return np.bincount(owner, weights=hit, minlength=len(placements)) > 0


def one_street(placements: list[Placement], roads: Roads, claim_margin: float) -> np.ndarray:
    """(P,) bool: which placements the street keeps (module docstring). A kept placement claims the
    cells within ``claim_margin`` metres of its footprint; a placement whose footprint touches a cell
    that a placement of an earlier pass claimed is left out.

    Placements are taken in chunks of ``PASS_GAP`` metres of arc length: within a chunk none can be of
    another pass than another's, so each chunk is decided at once against the claims of the chunks
    before it, the same as deciding one placement after another in order of arc length."""
    keep = ~roads.blocked(placements)
    if not placements:
        return keep
    s = np.array([p.s for p in placements])
    grow = CELL * np.sqrt(0.5)  # half a cell's diagonal: every cell a footprint touches
    claimed_keys, claimed_s = np.zeros(0, np.int64), np.zeros(0)
    chunk = np.floor((s - s.min()) / PASS_GAP).astype(np.int64)
    for c in np.unique(chunk):
        members = [int(i) for i in np.flatnonzero((chunk == c) & keep)]
        if not members:
            continue
        touched = [placements[i].footprint.cells(grow) for i in members]
        keys = np.concatenate(touched)
        owner = np.repeat(np.arange(len(members)), [len(k) for k in touched])
        first = _first_claim(claimed_keys, claimed_s, keys)
        clash = first < s[members][owner] - PASS_GAP
        kept = np.bincount(owner, weights=clash, minlength=len(members)) == 0
        keep[np.array(members)[~kept]] = False
        new = [placements[i].footprint.cells(grow + claim_margin) for i, k in zip(members, kept, strict=True) if k]
        if new:
            new_s = np.repeat(s[np.array(members)[kept]], [len(k) for k in new])
            claimed_keys, claimed_s = _merge_claims(claimed_keys, claimed_s, np.concatenate(new), new_s)
    return keep


def _first_claim(keys: np.ndarray, first_s: np.ndarray, query: np.ndarray) -> np.ndarray:
    """The arc length of the first claim on each ``query`` cell (inf: unclaimed); ``keys`` sorted."""
    pos = np.minimum(np.searchsorted(keys, query), max(len(keys) - 1, 0))
    found = (pos < len(keys)) & (keys[pos] == query) if len(keys) else np.zeros(len(query), bool)
    return np.where(found, first_s[pos] if len(keys) else np.inf, np.inf)


def _merge_claims(
    keys: np.ndarray, first_s: np.ndarray, new_keys: np.ndarray, new_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique cell keys with the least arc length claimed on each."""
    k = np.concatenate([keys, new_keys])
    v = np.concatenate([first_s, new_s])
    order = np.lexsort((v, k))
    k, v = k[order], v[order]
    head = np.concatenate([[True], k[1:] != k[:-1]])
    return k[head], v[head]
