"""One street where the ego's passes meet (sft3d/sim/passes.py): roads kept free, no two passes'
placements on one spot, every shape of a street that never comes back, and KITTI 00's loops no
longer laying the street once per pass."""

from __future__ import annotations

import numpy as np
import pytest

from sft3d.sim import passes, street
from sft3d.sim.ground import PARKING, ROAD
from sft3d.sim.passes import PASS_GAP, Footprint, Placement, Roads, one_street
from sft3d.sim.path import Path
from sft3d.sim.scene import BOX, CYLINDER
from sft3d.sim.street import street_scene
from sft3d.sim.writer import DT, make_scene, read_kitti_trajectory

KITTI00 = "/work/shared/data/semkitti-seq00-0to5/sequences/00"


def _box(x, y, length, width, yaw=0.0):
    return Footprint.of([(np.array([x, y]), np.array([length / 2, width / 2]), yaw, True)])


def test_one_street_by_hand():
    """A straight road along x (centre line on the path, lanes ± 4.5 m, curb ± 6.7 m); placements laid
    from arc lengths 0–800 m: the first of two overlapping placements of different passes (> 200 m
    apart along the path) wins, placements of one pass may overlap, nothing static stands on the road,
    a parked car may stand on its own pass's strip but not on another pass's lanes."""
    roads = Roads(Path(np.array([[-100.0, 0.0], [1000.0, 0.0]])), 0.0, 4.5, 6.7)
    building = _box(50, 20, 10, 8)  # y 16–24: off the road
    placements = [
        Placement(10.0, building, building),  # 0: first
        Placement(500.0, _box(55, 22, 10, 8), _box(55, 22, 10, 8)),  # 1: overlaps 0, later pass: out
        Placement(150.0, _box(52, 18, 4, 4), _box(52, 18, 4, 4)),  # 2: overlaps 0, same pass: kept
        Placement(600.0, _box(80, 6, 4, 2), _box(80, 6, 4, 2)),  # 3: y 5–7 reaches the corridor: out
        Placement(620.0, _box(80, 7.5, 4, 1), _box(80, 7.5, 4, 1)),  # 4: y 7–8, off the road: kept
        Placement(300.0, _box(300, 5.6, 4.5, 1.8), _box(300, 5.6, 4.5, 1.8), parked=True),  # 5: own strip
        Placement(750.0, _box(400, 3.5, 4.5, 1.8), _box(400, 3.5, 4.5, 1.8), parked=True),  # 6: lanes of s≈500
        Placement(800.0, _box(50, 24.6, 1, 1), _box(50, 24.6, 1, 1)),  # 7: 0.1 m off 0, in its claim margin
        Placement(810.0, _box(50, 27.5, 1, 1), _box(50, 27.5, 1, 1)),  # 8: 3 m beyond 0: kept
    ]
    keep = one_street(placements, roads, claim_margin=1.0)
    assert keep.tolist() == [True, False, True, False, True, True, False, False, True]
    # the decision is the same in any order of the list (chunks by arc length, not list order)
    order = np.random.default_rng(0).permutation(len(placements))
    assert one_street([placements[i] for i in order], roads, 1.0).tolist() == keep[order].tolist()


def test_footprint_cells_cover_the_shape():
    """Every lattice point inside a rotated rectangle or an ellipse lies in a cell the footprint names."""
    fp = Footprint.of(
        [
            (np.array([3.3, -2.1]), np.array([4.0, 1.5]), 0.6, True),
            (np.array([-5.0, 7.2]), np.array([2.5, 1.2]), 0, False),
        ]
    )
    keys = set(fp.cells(np.sqrt(0.5)).tolist())
    pts = _inside(fp, 0.1)
    assert len(pts) > 2000
    assert set(passes.cell_key(np.floor(pts[:, 0]), np.floor(pts[:, 1])).tolist()) <= keys


def _inside(fp: Footprint, step: float) -> np.ndarray:
    """Lattice points (step metres) inside any of the footprint's shapes: written apart from passes.py."""
    out = []
    for (cx, cy), (a, b), yaw, rect in zip(fp.center, fp.half, fp.yaw, fp.rect, strict=True):
        r = float(np.hypot(a, b))
        gx, gy = np.meshgrid(np.arange(cx - r, cx + r, step), np.arange(cy - r, cy + r, step), indexing="ij")
        dx, dy = gx.ravel() - cx, gy.ravel() - cy
        if rect:
            u, v = np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy
            m = (np.abs(u) < a) & (np.abs(v) < b)
        else:
            m = (dx / a) ** 2 + (dy / b) ** 2 < 1
        out.append(np.stack([gx.ravel()[m], gy.ravel()[m]], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def _keep_all(placements, roads, claim_margin):
    return np.ones(len(placements), dtype=bool)


def _same_world(a, b) -> bool:
    if len(a.static) != len(b.static) or len(a.agents) != len(b.agents):
        return False
    pairs = [(x, y) for x, y in zip(a.static, b.static, strict=True)]
    pairs += [(x, y) for p, q in zip(a.agents, b.agents, strict=True) for x, y in zip(p.shapes, q.shapes, strict=True)]
    return all(
        x.center.tobytes() == y.center.tobytes() and x.size.tobytes() == y.size.tobytes() and x.yaw == y.yaw
        for x, y in pairs
    )


@pytest.mark.parametrize(("seed", "n_scans"), [(0, 120), (100, 120), (200, 120), (7, 1000), (11, 4541)])
def test_a_street_that_never_comes_back_keeps_every_shape(seed, n_scans, monkeypatch):
    """A generated street (the training, development and test splits: seeds 0, 100, 200) never comes
    back: the same shapes, in the same order, as with no pass rule at all."""
    kept = street_scene(np.random.default_rng([seed, 0, 0]), n_scans, DT)
    monkeypatch.setattr(street, "one_street", _keep_all)
    every = street_scene(np.random.default_rng([seed, 0, 0]), n_scans, DT)
    assert _same_world(kept, every)


def _near(sc, indices) -> np.ndarray:
    return np.array([len(sc.shapes_near(float(sc.ego.times[i]), sc.ego.xy[i], 100.0)) for i in indices])


def test_driving_a_street_twice_lays_it_once(monkeypatch):
    """Out along a 500 m street, a U-turn, and back along it in the other lane: the sensor sees as many
    shapes as along the way out driven alone (within 1.2×), where laying the street along both passes
    gave ≥ 1.5×."""
    out = np.stack([np.arange(0.0, 500.0, 0.8), np.zeros(625)], axis=1)
    th = np.linspace(-np.pi / 2, np.pi / 2, 80)
    turn = np.stack([500 + 1.6 * np.cos(th), 1.6 + 1.6 * np.sin(th)], axis=1)  # a U-turn into the other lane
    back = np.stack([np.arange(500.0, 0.0, -0.8), np.full(625, 3.2)], axis=1)
    track = np.concatenate([out, turn[1:], back])
    at = np.arange(50, 400, 50)  # scans of the way out (x = 40 … 280 m)

    def near(xy):
        yaw = np.arctan2(*np.gradient(xy, axis=0)[:, ::-1].T)
        return _near(street_scene(np.random.default_rng([3, 0, 0]), len(xy), DT, xy, yaw), at).mean()

    alone = near(out)
    once = near(track) / alone
    monkeypatch.setattr(street, "one_street", _keep_all)
    twice = near(track) / alone
    assert once <= 1.2 and twice >= 1.5, (once, twice)


@pytest.fixture(scope="module")
def kitti00():
    """KITTI 00's 4,541 poses with seed 300 (the kitti00 split), its placements and what was kept."""
    caught = {}

    def spy(placements, roads, claim_margin):
        keep = one_street(placements, roads, claim_margin)
        caught.update(placements=placements, keep=keep, roads=roads)
        return keep

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(street, "one_street", spy)
        traj = read_kitti_trajectory(f"{KITTI00}/poses_full.txt", f"{KITTI00}/calib.txt", 0, 4541)
        sc = make_scene(300, 0, 4541, DT, traj)
    return sc, caught


def test_kitti00_no_two_passes_on_one_spot(kitti00):
    """No lattice point (0.25 m) lies inside kept placements of two passes (laid > PASS_GAP apart)."""
    _, caught = kitti00
    kept = [p for p, k in zip(caught["placements"], caught["keep"], strict=True) if k]
    assert len(kept) > 1500
    cells, s = [], []
    for p in kept:
        c = np.unique(passes.cell_key(*np.floor(_inside(p.footprint, 0.25) / 0.25).T))
        cells.append(c)
        s.append(np.full(len(c), p.s))
    cells, s = np.concatenate(cells), np.concatenate(s)
    order = np.lexsort((s, cells))
    cells, s = cells[order], s[order]
    first = np.concatenate([[0], np.flatnonzero(cells[1:] != cells[:-1]) + 1])
    lo = np.minimum.reduceat(s, first)
    hi = np.maximum.reduceat(s, first)
    assert np.max(hi - lo) <= PASS_GAP


def test_kitti00_roads_are_free(kitti00):
    """Where passes cross (scans 454 and 2497 are one crossing, 0 and 4540 the start driven again), no
    box or cylinder (building, fence, hedge, trunk, pole, sign) covers a cell the ground calls road or
    parking; and no kept placement's base reaches any pass's corridor."""
    sc, caught = kitti00
    for i in (0, 454, 2497, 4540):
        xy = sc.ego.xy[i]
        standing = [sh for sh in sc.static if sh.kind in (BOX, CYLINDER) and np.linalg.norm(sh.center[:2] - xy) < 60]
        assert len(standing) > 50
        for sh in standing:
            half = sh.size[:2] / 2 if sh.kind == BOX else sh.size[:2]
            pts = _inside(Footprint.of([(sh.center, half, sh.yaw, sh.kind == BOX)]), 0.1)
            if len(pts):
                cls = sc.ground.class_at(pts[:, 0], pts[:, 1])
                assert not np.isin(cls, [ROAD, PARKING]).any(), (i, sh.semantic, sh.center)
    roads, keep = caught["roads"], caught["keep"]
    assert not roads.blocked([p for p, k in zip(caught["placements"], keep, strict=True) if k]).any()


def test_kitti00_shapes_near_the_sensor_and_the_ego_on_its_own_pass(kitti00):
    """Shapes within 100 m of the sensor over KITTI 00 against its first 120 poses: 1,041 against 427
    (2.4×) when every pass laid its street; now 1.64× (700 a scan at e36c849; what is left: KITTI 00 is a
    grid of streets, and other streets lie within 100 m). The ego's arc length follows its own pass (no
    jump where passes meet), so no car drives faster than a street's speeds (before: 36 km/s)."""
    sc, _ = kitti00
    first = make_scene(
        300, 0, 120, DT, read_kitti_trajectory(f"{KITTI00}/poses_full.txt", f"{KITTI00}/calib.txt", 0, 120)
    )
    ratio = _near(sc, range(0, 4541, 227)).mean() / _near(first, range(0, 120, 6)).mean()
    assert ratio <= 1.7, ratio
    own = street.ego_arc_length(sc.path, sc.ego.xy, street.street_line(sc.ego.xy, float(sc.ego.yaw[0])))
    assert np.max(np.abs(np.diff(own))) < 3.0  # m a scan: < 30 m/s
    assert max(abs(a.motion.speed) for a in sc.agents) < 20
