"""The default street scene, in named steps: the ego's path, the street's profile and parking
stretches, then along each side facades, a second row of buildings, trees and bushes, poles and
signs, parked cars; one street where the ego's passes meet (:mod:`.passes`); then traffic, cyclists,
pedestrians and people crossing.

Every step draws from the one generator in the order written here: the same seed gives the same
street, bit for bit (``tests/test_golden.py``, ``tests/test_simulate.py``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .ground import StreetGround, StreetProfile
from .passes import Footprint, Placement, Roads, one_street
from .path import Path, generated_path
from .scene import (
    BICYCLIST,
    BOX,
    BUILDING,
    CAR,
    CYLINDER,
    ELLIPSOID,
    FENCE,
    PERSON,
    POLE,
    SIGN,
    TRUNK,
    VEGETATION,
    Agent,
    Ego,
    Motion,
    Scene,
    Shape,
    car_shapes,
    cyclist_shapes,
    person_shapes,
)

EGO_LATERAL = 1.6  # the ego drives in the right lane: the road centre is this far to its left
CAR_GAP = 8.0  # m along the lane between the ego's sensor and a car in its lane (a car length + room)
BEHIND = 30.0  # m of straight street before a given track's first point (and after its last)
EGO_WINDOW = 60.0  # m of arc length around its place on the centre line where the ego is sought
BEYOND = 120.0  # m of street laid before the path's start and after its end
CLAIM_MARGIN = 1.0  # m around a placement where no other pass's may stand (crowns and gaps between trees)


@dataclass(frozen=True)
class EgoOnPath:
    """The street's path and the ego on it: (S, 2) positions, (S,) headings and arc lengths (m)."""

    path: Path
    xy: np.ndarray
    yaw: np.ndarray
    s: np.ndarray


@dataclass(frozen=True)
class Street:
    """What the steps share: the path, the road centre ``center`` metres left of it, the profile
    across, the stretch [``s_lo``, ``s_hi``) of arc length laid, the ground, the instance ids."""

    path: Path
    center: float
    profile: StreetProfile
    s_lo: float
    s_hi: float
    ground: StreetGround
    ids: Iterator[int]

    def height(self, xy: np.ndarray) -> float:
        """The ground's height (m) at one point (0 off the grid)."""
        return float(np.nan_to_num(self.ground.height_at(np.array([xy[0]]), np.array([xy[1]]))[0]))

    def at(self, s: float, lateral: float) -> np.ndarray:
        """(2,) the point ``lateral`` metres left of the road centre at arc length ``s``."""
        return self.path.offset(np.array([s]), self.center + lateral)[0]

    def heading(self, s: float) -> float:
        return float(self.path.heading_at(np.array([s]))[0])

    def edge(self, side: int) -> float:
        """Lateral of the sidewalk's outer edge from the road centre on ``side`` (+1 left, −1 right)."""
        return self.profile.curb + (self.profile.sidewalk_left if side > 0 else self.profile.sidewalk_right)


Laid = tuple[Placement, list[Shape]]  # a static thing and its shapes


def street_scene(
    rng: np.random.Generator,
    n_scans: int,
    dt: float = 0.1,
    ego_track: np.ndarray | None = None,
    ego_yaw: np.ndarray | None = None,
) -> Scene:
    """A residential street around the ego track (generated, or given as (S, 2) positions and yaws)."""
    ego = ego_on_path(rng, n_scans, dt, ego_track, ego_yaw)
    profile = street_profile(rng)
    s_lo, s_hi = -BEYOND, ego.path.length + BEYOND
    parking = parking_stretches(rng, s_lo, s_hi)
    ground = StreetGround(ego.path, EGO_LATERAL, profile, parking, rng)
    street = Street(ego.path, EGO_LATERAL, profile, s_lo, s_hi, ground, iter(range(1, 1 << 15)))
    laid: list[Laid] = []
    parked: list[tuple[Placement, Agent]] = []
    for side in (-1, 1):
        laid += facades(rng, street, side)
        laid += back_row(rng, street, side)
        laid += trees(rng, street, side)
        laid += poles(rng, street, side)
        parked += parked_cars(rng, street, parking, side)
    static, agents = keep_one_street(street, laid, parked)
    agents += traffic(rng, street, ego.s, dt)
    agents += cyclists(rng, street)
    agents += pedestrians(rng, street)
    times = dt * np.arange(n_scans)
    agents += crossings(rng, street, ego.s, times, dt * n_scans)
    return Scene(ground, static, agents, Ego(times, np.asarray(ego.xy), np.asarray(ego.yaw)), ego.path)


# --- the ego's path -------------------------------------------------------------------------------
def ego_on_path(
    rng: np.random.Generator, n_scans: int, dt: float, track: np.ndarray | None, yaw: np.ndarray | None
) -> EgoOnPath:
    """A generated street driven at a steady 4–8 m/s from 20 m on, or the street under a given track."""
    if track is None:
        speed = rng.uniform(4.0, 8.0)
        length = max(60.0, speed * dt * n_scans + 40.0)
        path = generated_path(rng, length + 40.0)
        s = 20.0 + speed * dt * np.arange(n_scans)
        return EgoOnPath(path, path.point(s), path.heading_at(s), s)
    assert yaw is not None, "a given track needs its headings"
    track = np.asarray(track, dtype=np.float64)
    kept = street_line(track, float(yaw[0]))
    line = track[kept]
    out = line[-1] - line[-2] if len(line) > 1 else np.array([np.cos(yaw[-1]), np.sin(yaw[-1])])
    ahead = line[-1] + BEHIND * out / np.linalg.norm(out)
    behind = line[0] - BEHIND * np.array([np.cos(yaw[0]), np.sin(yaw[0])])
    path = Path(np.vstack([behind, line, ahead]))
    return EgoOnPath(path, track, yaw, ego_arc_length(path, track, kept))


def street_line(track: np.ndarray, yaw0: float, step: float = 1.0) -> np.ndarray:
    """Indices of the track's points ((S, 2) metres) that make the street's centre line under it: those
    that advance at least ``step`` along the way it is going. A real trajectory stands still with
    centimetres of jitter and backs up at times; a line through every point would zig-zag and fold
    back on itself, and the ego's arc length on it would jump, giving cars absurd speeds."""
    kept = [0]
    heading = np.array([np.cos(yaw0), np.sin(yaw0)])
    for i in range(1, len(track)):
        d = track[i] - track[kept[-1]]
        dist = float(np.hypot(*d))
        if dist >= step and float(d @ heading) > 0:
            kept.append(i)
            heading = d / dist
    return np.array(kept)


def ego_arc_length(path: Path, track: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(S,) the ego's arc length along ``path`` (``BEHIND`` m, then the centre line through the track's
    points ``kept``), each point sought near the line point it follows: where the track comes back to a
    place it passed, the nearest sample would be another pass's (KITTI 00: jumps of 3,600 m in a scan,
    which gave the cars of the ego's lane 36 km/s)."""
    line = track[kept]
    vertex_s = BEHIND + np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    follows = np.searchsorted(kept, np.arange(len(track)), side="right") - 1
    return path.project_near(track, vertex_s[follows], EGO_WINDOW)[0]


# --- the street across and along ------------------------------------------------------------------
def street_profile(rng: np.random.Generator) -> StreetProfile:
    return StreetProfile(
        sidewalk_left=rng.uniform(1.8, 3.2),
        sidewalk_right=rng.uniform(1.8, 3.0),
        grade=rng.uniform(-0.015, 0.015),
        wave_amplitude=rng.uniform(0.1, 0.4),
    )


def parking_stretches(rng: np.random.Generator, s_lo: float, s_hi: float) -> np.ndarray:
    """(k, 2) [s0, s1) stretches of arc length with parking strips: 20–80 m, 10–40 m apart, 60 % of them."""
    parking = []
    s = s_lo
    while s < s_hi:
        span = rng.uniform(20, 80)
        if rng.random() < 0.6:
            parking.append((s, s + span))
        s += span + rng.uniform(10, 40)
    return np.array(parking).reshape(-1, 2)


# --- static things along one side (+1 left, −1 right) ---------------------------------------------
def _laid(s: float, shapes: list[Shape], base: list[Shape] | None = None) -> Laid:
    return Placement(float(s), footprint(shapes), footprint(base or shapes)), shapes


def facades(rng: np.random.Generator, st: Street, side: int) -> list[Laid]:
    """Building facades with gaps, a fence or a hedge in front of some."""
    out = []
    edge = st.edge(side)
    s = st.s_lo + rng.uniform(0, 10)
    while s < st.s_hi:
        length = rng.uniform(8, 30)
        depth, height = rng.uniform(6, 15), rng.uniform(5, 18)
        setback = rng.uniform(0.5, 5)
        mid = s + length / 2
        xy = st.at(mid, side * (edge + setback + depth / 2))
        yaw = st.heading(mid)
        building = Shape(
            BOX,
            np.array([*xy, st.height(xy) + height / 2 - 0.3]),
            np.array([length, depth, height]),
            yaw,
            BUILDING,
            0,
            rng.uniform(0.2, 0.5),
        )
        out.append(_laid(mid, [building]))
        front = rng.random()
        if front < 0.25:  # a fence in front of some buildings
            fxy = st.at(mid, side * (edge + 0.3))
            fence = Shape(
                BOX, np.array([*fxy, st.height(fxy) + 0.6]), np.array([length, 0.08, 1.2]), yaw, FENCE, 0, 0.3, 0.3
            )
            out.append(_laid(mid, [fence]))
        elif front < 0.55:  # or a hedge
            hh = rng.uniform(0.8, 2.2)
            hxy = st.at(mid, side * (edge + 0.6))
            hedge = Shape(
                BOX,
                np.array([*hxy, st.height(hxy) + hh / 2]),
                np.array([length * rng.uniform(0.6, 1.0), 0.9, hh]),
                yaw,
                VEGETATION,
                0,
                rng.uniform(0.3, 0.6),
                porosity=0.15,
            )
            out.append(_laid(mid, [hedge]))
        s += length + (rng.uniform(1, 5) if rng.random() < 0.85 else rng.uniform(8, 20))
    return out


def back_row(rng: np.random.Generator, st: Street, side: int) -> list[Laid]:
    """A second row of buildings 20–32 m behind the sidewalk: what a real street shows through its gaps."""
    out = []
    s = st.s_lo + rng.uniform(0, 10)
    while s < st.s_hi:
        length, depth, height = rng.uniform(15, 40), rng.uniform(10, 20), rng.uniform(6, 22)
        mid = s + length / 2
        xy = st.at(mid, side * (st.edge(side) + rng.uniform(20, 32) + depth / 2))
        building = Shape(
            BOX,
            np.array([*xy, st.height(xy) + height / 2 - 0.5]),
            np.array([length, depth, height]),
            st.heading(mid),
            BUILDING,
            0,
            rng.uniform(0.2, 0.5),
        )
        out.append(_laid(mid, [building]))
        s += length + rng.uniform(1, 8)
    return out


def trees(rng: np.random.Generator, st: Street, side: int) -> list[Laid]:
    """Trees (a trunk and 2–5 porous crowns) and bushes on the terrain strip, every 3–9 m."""
    out = []
    s = st.s_lo + rng.uniform(0, 8)
    while s < st.s_hi:
        xy = st.at(s, side * (st.edge(side) + rng.uniform(0.5, 3.0)))
        z = st.height(xy)
        if rng.random() < 0.75:
            trunk_h, r = rng.uniform(1.8, 3.5), rng.uniform(0.12, 0.3)
            trunk = Shape(CYLINDER, np.array([*xy, z + trunk_h / 2]), np.array([r, r, trunk_h]), 0.0, TRUNK, 0, 0.35)
            crowns = []
            for _ in range(rng.integers(2, 6)):
                rad = rng.uniform(1.2, 3.2)
                off = rng.normal(0, 0.8, 2)
                crowns.append(
                    Shape(
                        ELLIPSOID,
                        np.array([xy[0] + off[0], xy[1] + off[1], z + trunk_h + rad * 0.7]),
                        np.array([rad, rad, rad * rng.uniform(0.7, 1.2)]),
                        0.0,
                        VEGETATION,
                        0,
                        rng.uniform(0.3, 0.6),
                        porosity=0.25,
                    )
                )
            out.append(_laid(s, [trunk, *crowns], base=[trunk]))  # a crown may hang over a road
        else:
            rad = rng.uniform(0.5, 1.4)
            bush = Shape(
                ELLIPSOID,
                np.array([*xy, z + rad * 0.6]),
                np.array([rad * 1.4, rad * 1.4, rad]),
                0.0,
                VEGETATION,
                0,
                rng.uniform(0.3, 0.6),
                porosity=0.2,
            )
            out.append(_laid(s, [bush]))
        s += rng.uniform(3, 9)
    return out


def poles(rng: np.random.Generator, st: Street, side: int) -> list[Laid]:
    """Poles at the curb every 15–40 m, a sign on 30 % of them."""
    out = []
    s = st.s_lo + rng.uniform(0, 20)
    while s < st.s_hi:
        xy = st.at(s, side * (st.profile.curb + 0.4))
        z = st.height(xy)
        h = rng.uniform(4, 8)
        pole = [Shape(CYLINDER, np.array([*xy, z + h / 2]), np.array([0.1, 0.1, h]), 0.0, POLE, 0, 0.5)]
        if rng.random() < 0.3:
            pole.append(
                Shape(BOX, np.array([*xy, z + h + 0.35]), np.array([0.05, 0.7, 0.7]), st.heading(s), SIGN, 0, 0.9)
            )
        out.append(_laid(s, pole))
        s += rng.uniform(15, 40)
    return out


def parked_cars(rng: np.random.Generator, st: Street, parking: np.ndarray, side: int) -> list[tuple[Placement, Agent]]:
    """Cars along the parking strips, 65 % of the slots taken."""
    out = []
    lat = st.center + side * (st.profile.road_half_width + st.profile.strip_width / 2)
    for s0, s1 in parking:
        s = s0 + rng.uniform(0, 4)
        while s < s1:
            shapes = car_shapes(rng)
            length = shapes[0].size[0]
            if rng.random() < 0.65:
                car = Agent(next(st.ids), CAR, shapes, Motion(st.path, s + length / 2, lat, 0.0))
                where = _parked_footprint(car)
                out.append((Placement(s + length / 2, where, where, parked=True), car))
            s += length + rng.uniform(0.6, 5)
    return out


def keep_one_street(
    st: Street, laid: list[Laid], parked: list[tuple[Placement, Agent]]
) -> tuple[list[Shape], list[Agent]]:
    """The static shapes and parked cars the street keeps where the ego's passes meet (:mod:`.passes`),
    in the order they were laid."""
    roads = Roads(st.path, st.center, st.profile.road_half_width, st.profile.curb)
    keep = one_street([p for p, _ in laid] + [p for p, _ in parked], roads, CLAIM_MARGIN)
    static = [sh for (_, shapes), k in zip(laid, keep[: len(laid)], strict=True) if k for sh in shapes]
    return static, [car for (_, car), k in zip(parked, keep[len(laid) :], strict=True) if k]


def footprint(shapes: list[Shape]) -> Footprint:
    """The shapes seen from above: a box its rectangle, a cylinder its circle, an ellipsoid its
    horizontal ellipse."""
    return Footprint.of(
        [(sh.center, sh.size[:2] / 2 if sh.kind == BOX else sh.size[:2], sh.yaw, sh.kind == BOX) for sh in shapes]
    )


def _parked_footprint(car: Agent) -> Footprint:
    """A parked car's shapes seen from above, where it stands (its pose at every time)."""
    x, y, yaw = car.motion.pose(0.0)
    c, s = np.cos(yaw), np.sin(yaw)
    return Footprint.of(
        [
            (
                np.array([x + c * sh.center[0] - s * sh.center[1], y + s * sh.center[0] + c * sh.center[1]]),
                sh.size[:2] / 2,
                yaw + sh.yaw,
                True,
            )
            for sh in car.shapes
        ]
    )


# --- what moves -----------------------------------------------------------------------------------
def traffic(rng: np.random.Generator, st: Street, s_ego: np.ndarray, dt: float) -> list[Agent]:
    """Cars in both lanes: oncoming ones (70 %) and, in the ego's lane, cars ahead of it and at least
    as fast or behind it and at most as fast, so that no car ever drives through the ego vehicle."""
    out = []
    ego_speed = np.diff(s_ego) / dt if len(s_ego) > 1 else np.array([0.0])
    v_min, v_max = float(ego_speed.min()), float(ego_speed.max())
    for _ in range(int(6 + st.path.length / 25)):
        if rng.random() < 0.7:  # oncoming traffic in the left lane
            lat, speed = st.center + EGO_LATERAL, -rng.uniform(4, 13)
            s0 = rng.uniform(st.s_lo + 40, st.s_hi - 40)
        else:
            lat = st.center - EGO_LATERAL
            if rng.random() < 0.5:
                s0 = s_ego[0] + rng.uniform(15, 80)
                fast = max(v_max, _speed_to_stay_ahead(s_ego, dt, s0))
                speed = rng.uniform(fast, fast + 5)
            else:
                s0 = s_ego[0] - rng.uniform(15, 60)
                slow = min(v_min, _speed_to_stay_behind(s_ego, dt, s0))
                if slow < 0:  # the ego backs up into this gap (a real trajectory reversing): no car
                    continue
                speed = rng.uniform(max(0.0, slow - 4), slow)
        out.append(Agent(next(st.ids), CAR, car_shapes(rng), Motion(st.path, s0, lat, speed)))
    return out


def _speed_to_stay_ahead(s_ego: np.ndarray, dt: float, s0: float) -> float:
    """The least speed (m/s) at which a car starting at arc length ``s0`` ahead of the ego stays
    ``CAR_GAP`` ahead of it at every scan: over a real trajectory (stops, jitter, reversing) a bound
    from the ego's extreme speeds alone is not enough, nor always possible."""
    t = dt * np.arange(1, len(s_ego))
    return float(np.max((s_ego[1:] + CAR_GAP - s0) / t, initial=0.0))


def _speed_to_stay_behind(s_ego: np.ndarray, dt: float, s0: float) -> float:
    """The greatest speed at which a car starting at ``s0`` behind the ego stays ``CAR_GAP`` behind it
    at every scan (negative: even a parked car there would be reached by the ego backing up)."""
    t = dt * np.arange(1, len(s_ego))
    return float(np.min((s_ego[1:] - CAR_GAP - s0) / t, initial=np.inf))


def cyclists(rng: np.random.Generator, st: Street) -> list[Agent]:
    """Cyclists near the road's edge, each riding with the traffic of its side at 3–7 m/s."""
    out = []
    for _ in range(int(3 + st.path.length / 60)):
        direction = rng.choice([-1, 1])
        lat = st.center + (-1 if direction > 0 else 1) * (st.profile.road_half_width - 0.7)
        shapes = cyclist_shapes(rng)  # drawn before its place and speed
        motion = Motion(st.path, rng.uniform(st.s_lo + 40, st.s_hi - 40), lat, direction * rng.uniform(3, 7))
        out.append(Agent(next(st.ids), BICYCLIST, shapes, motion))
    return out


def pedestrians(rng: np.random.Generator, st: Street) -> list[Agent]:
    """People on the sidewalks: 30 % standing, the others walking either way at 0.8–1.7 m/s."""
    out = []
    for _ in range(int(8 + st.path.length / 15)):
        side = rng.choice([-1, 1])
        walk = st.profile.sidewalk_left if side > 0 else st.profile.sidewalk_right
        lat = st.center + side * (st.profile.curb + rng.uniform(0.4, walk - 0.4))
        speed = 0.0 if rng.random() < 0.3 else rng.choice([-1, 1]) * rng.uniform(0.8, 1.7)
        shapes = person_shapes(rng)  # drawn before its place
        motion = Motion(st.path, rng.uniform(st.s_lo + 40, st.s_hi - 40), lat, speed)
        out.append(Agent(next(st.ids), PERSON, shapes, motion))
    return out


def crossings(rng: np.random.Generator, st: Street, s_ego: np.ndarray, times: np.ndarray, t_end: float) -> list[Agent]:
    """People crossing the street from curb to curb before ``t_end`` (s), never where the ego is
    while they cross (20 tries for a place and time at least 8 m of arc length from it)."""
    out = []
    for _ in range(int(1 + st.path.length / 80)):
        for _try in range(20):
            sc = rng.uniform(s_ego[0] - 10, s_ego[-1] + 40)
            speed = rng.uniform(1.0, 1.6)
            width = 2 * (st.profile.curb + 0.5)
            t0 = rng.uniform(0, max(t_end - 2, 0.1))
            during = (times >= t0 - 1) & (times <= t0 + width / speed + 1)
            if not during.any() or np.min(np.abs(s_ego[during] - sc)) > 8:
                break
        side = rng.choice([-1, 1])
        start = st.at(sc, side * (st.profile.curb + 0.5))
        heading = st.heading(sc) - side * np.pi / 2
        motion = Motion(None, speed=speed, t_start=t0, t_stop=t0 + width / speed, start=tuple(start), heading=heading)
        out.append(Agent(next(st.ids), PERSON, person_shapes(rng), motion))
    return out
