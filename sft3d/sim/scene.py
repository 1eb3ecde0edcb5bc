"""What the sensor sees: static shapes (buildings, poles, vegetation, parked cars) and moving agents
(cars, cyclists, pedestrians) over a ground raster, in the world frame (metres, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .ground import GroundRaster, StreetGround, StreetProfile
from .passes import Footprint, Placement, Roads, one_street
from .path import Path, generated_path

BOX, CYLINDER, ELLIPSOID = 0, 1, 2

# SemanticKITTI raw classes used by the simulator
CAR, BICYCLIST, PERSON = 10, 31, 30
MOVING = {CAR: 252, BICYCLIST: 253, PERSON: 254}
BUILDING, FENCE, VEGETATION, TRUNK, POLE, SIGN, OUTLIER = 50, 51, 70, 71, 80, 81, 1


@dataclass
class Shape:
    """One primitive. ``center`` is the world position of its centre (a cylinder's: the middle of its
    axis); ``size`` is (length, width, height) for a box, (radius, radius, height) for a cylinder and
    the three radii of an ellipsoid. Only boxes use ``yaw``."""

    kind: int
    center: np.ndarray
    size: np.ndarray
    yaw: float = 0.0
    semantic: int = BUILDING
    instance: int = 0
    reflectance: float = 0.3
    porosity: float = 0.0  # probability that a ray passes through (foliage)

    def radius(self) -> float:
        """Radius of a bounding sphere around ``center``."""
        if self.kind == BOX:
            return float(np.linalg.norm(self.size) / 2)
        if self.kind == CYLINDER:
            return float(np.hypot(self.size[0], self.size[2] / 2))
        return float(np.max(self.size))


@dataclass
class Motion:
    """Where an agent is at time t (seconds): on the street at a lateral offset, or on a straight line.

    ``path`` None: a straight line from ``start`` along ``heading`` (a road crossing). Moves between
    ``t_start`` and ``t_stop`` at ``speed`` (m/s; negative: against the path's direction)."""

    path: Path | None
    s0: float = 0.0
    lateral: float = 0.0
    speed: float = 0.0
    t_start: float = 0.0
    t_stop: float = np.inf
    start: tuple[float, float] = (0.0, 0.0)
    heading: float = 0.0

    def _travel(self, t: float) -> float:
        return self.speed * (np.clip(t, self.t_start, self.t_stop) - self.t_start)

    def pose(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) at time t."""
        d = self._travel(t)
        if self.path is None:
            return (
                self.start[0] + abs(d) * np.cos(self.heading),
                self.start[1] + abs(d) * np.sin(self.heading),
                self.heading,
            )
        s = self.s0 + d
        x, y = self.path.offset(np.array([s]), self.lateral)[0]
        yaw = float(self.path.heading_at(np.array([s]))[0]) + (np.pi if self.speed < 0 else 0.0)
        return float(x), float(y), yaw

    def moving(self, t: float) -> bool:
        return self.speed != 0 and self.t_start <= t < self.t_stop


@dataclass
class Agent:
    """A thing with an instance id: its shapes are given in its own frame (x forward, z up from the ground)."""

    instance: int
    semantic: int
    shapes: list[Shape]
    motion: Motion

    def posed(self, t: float, ground: GroundRaster | StreetGround) -> list[Shape]:
        x, y, yaw = self.motion.pose(t)
        z = float(np.nan_to_num(ground.height_at(np.array([x]), np.array([y]))[0]))
        c, s = np.cos(yaw), np.sin(yaw)
        sem = MOVING.get(self.semantic, self.semantic) if self.motion.moving(t) else self.semantic
        out = []
        for sh in self.shapes:
            lx, ly, lz = sh.center
            out.append(
                Shape(
                    sh.kind,
                    np.array([x + c * lx - s * ly, y + s * lx + c * ly, z + lz]),
                    sh.size,
                    yaw + sh.yaw,
                    sem,
                    self.instance,
                    sh.reflectance,
                    sh.porosity,
                )
            )
        return out


def car_shapes(rng: np.random.Generator) -> list[Shape]:
    L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
    body_h = rng.uniform(0.75, 0.95)
    cab_h = rng.uniform(0.45, 0.6)
    refl = rng.uniform(0.05, 0.6)
    clearance = 0.18
    return [
        Shape(BOX, np.array([0.0, 0.0, clearance + body_h / 2]), np.array([L, W, body_h]), 0.0, CAR, 0, refl),
        Shape(
            BOX,
            np.array([-0.08 * L, 0.0, clearance + body_h + cab_h / 2]),
            np.array([0.55 * L, 0.9 * W, cab_h]),
            0.0,
            CAR,
            0,
            refl * 0.6,
        ),
    ]


def person_shapes(rng: np.random.Generator) -> list[Shape]:
    h = rng.uniform(1.55, 1.9)
    r = rng.uniform(0.18, 0.25)
    refl = rng.uniform(0.15, 0.5)
    return [
        Shape(CYLINDER, np.array([0.0, 0.0, (h - 0.22) / 2]), np.array([r, r, h - 0.22]), 0.0, PERSON, 0, refl),
        Shape(ELLIPSOID, np.array([0.0, 0.0, h - 0.11]), np.array([0.1, 0.1, 0.12]), 0.0, PERSON, 0, refl),
    ]


def cyclist_shapes(rng: np.random.Generator) -> list[Shape]:
    refl = rng.uniform(0.15, 0.5)
    return [
        Shape(BOX, np.array([0.0, 0.0, 0.5]), np.array([1.75, 0.45, 0.9]), 0.0, BICYCLIST, 0, refl * 0.7),
        Shape(CYLINDER, np.array([-0.1, 0.0, 1.35]), np.array([0.22, 0.22, 0.75]), 0.0, BICYCLIST, 0, refl),
    ]


@dataclass
class Ego:
    """The ego vehicle's track: sensor poses (x, y, yaw) per scan time."""

    times: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray


@dataclass
class Scene:
    ground: GroundRaster | StreetGround
    static: list[Shape]
    agents: list[Agent] = field(default_factory=list)
    ego: Ego | None = None
    path: Path | None = None

    def __post_init__(self) -> None:
        self._static_centers = np.array([s.center for s in self.static]).reshape(-1, 3)
        self._static_radii = np.array([s.radius() for s in self.static])
        # how far (m) an agent's first shape's centre lies from its own origin, horizontally
        self._reach = max((float(np.hypot(*a.shapes[0].center[:2])) for a in self.agents), default=0.0)
        self._motion = _MotionTable(self.agents) if self.agents else None

    def agents_near(self, t: float, xy: np.ndarray, radius: float) -> list[int]:
        """Indices of the agents whose origin can be within ``radius`` (m, horizontally) of ``xy`` at
        time t, in order: a superset (1 m to spare for rounding), found with one array computation
        instead of posing every agent of a long street at every scan."""
        if self._motion is None:
            return []
        d = np.hypot(*(self._motion.xy(t) - xy).T)
        return [int(k) for k in np.flatnonzero(d < radius + self._reach + 1.0)]

    def shapes_near(self, t: float, xy: np.ndarray, max_range: float) -> list[Shape]:
        """Static shapes that can be within range of ``xy``, and the agents posed at time t whose
        first shape is within ``max_range`` + 5 m."""
        out = []
        if len(self.static):
            d = np.linalg.norm(self._static_centers[:, :2] - xy, axis=1) - self._static_radii
            out = [self.static[i] for i in np.flatnonzero(d < max_range)]
        for k in self.agents_near(t, xy, max_range + 5):
            posed = self.agents[k].posed(t, self.ground)
            if np.linalg.norm(posed[0].center[:2] - xy) < max_range + 5:
                out.extend(posed)
        return out


class _MotionTable:
    """Every agent's motion as arrays: their origins' (x, y) at a time t in one computation (the same
    formulas as :meth:`Motion.pose`, to rounding)."""

    def __init__(self, agents: list[Agent]):
        m = [a.motion for a in agents]
        self.speed = np.array([x.speed for x in m])
        self.t_start = np.array([x.t_start for x in m])
        self.t_stop = np.array([x.t_stop for x in m])
        self.on_path = np.array([x.path is not None for x in m])
        self.s0 = np.array([x.s0 for x in m])
        self.lateral = np.array([x.lateral for x in m])
        self.start = np.array([x.start for x in m], dtype=np.float64).reshape(-1, 2)
        self.heading = np.array([x.heading for x in m])
        paths = {id(x.path): x.path for x in m if x.path is not None}
        if len(paths) > 1:
            raise ValueError("agents on more than one path")
        self.path = next(iter(paths.values()), None)

    def xy(self, t: float) -> np.ndarray:
        """(A, 2) metres, world frame."""
        d = self.speed * (np.clip(t, self.t_start, self.t_stop) - self.t_start)
        out = self.start + np.abs(d)[:, None] * np.stack([np.cos(self.heading), np.sin(self.heading)], 1)
        if self.path is not None and self.on_path.any():
            k = self.on_path
            out[k] = self.path.offset(self.s0[k] + d[k], self.lateral[k])
        return out


# --- the default street scene ---------------------------------------------------------------------
EGO_LATERAL = 1.6  # the ego drives in the right lane: the road centre is this far to its left
CAR_GAP = 8.0  # m along the lane between the ego's sensor and a car in its lane (a car length + room)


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


BEHIND = 30.0  # m of straight street before a given track's first point (and after its last)
EGO_WINDOW = 60.0  # m of arc length around its place on the centre line where the ego is sought


def ego_arc_length(path: Path, track: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(S,) the ego's arc length along ``path`` (``BEHIND`` m, then the centre line through the track's
    points ``kept``), each point sought near the line point it follows: where the track comes back to a
    place it passed, the nearest sample would be another pass's (KITTI 00: jumps of 3,600 m in a scan,
    which gave the cars of the ego's lane 36 km/s)."""
    line = track[kept]
    vertex_s = BEHIND + np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
    follows = np.searchsorted(kept, np.arange(len(track)), side="right") - 1
    return path.project_near(track, vertex_s[follows], EGO_WINDOW)[0]


CLAIM_MARGIN = 1.0  # m around a placement where no other pass's may stand (crowns and gaps between trees)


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


def footprint(shapes: list[Shape]) -> Footprint:
    """The shapes seen from above: a box its rectangle, a cylinder its circle, an ellipsoid its
    horizontal ellipse."""
    return Footprint.of(
        [(sh.center, sh.size[:2] / 2 if sh.kind == BOX else sh.size[:2], sh.yaw, sh.kind == BOX) for sh in shapes]
    )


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


def street_scene(  # noqa: C901
    rng: np.random.Generator,
    n_scans: int,
    dt: float = 0.1,
    ego_track: np.ndarray | None = None,
    ego_yaw: np.ndarray | None = None,
) -> Scene:
    """A residential street around the ego track (generated, or given as (S, 2) positions and yaws)."""
    if ego_track is None:
        speed = rng.uniform(4.0, 8.0)
        length = max(60.0, speed * dt * n_scans + 40.0)
        path = generated_path(rng, length + 40.0)
        s_ego = 20.0 + speed * dt * np.arange(n_scans)
        ego_xy = path.point(s_ego)
        ego_yaw = path.heading_at(s_ego)
    else:
        track = np.asarray(ego_track, dtype=np.float64)
        kept = street_line(track, float(ego_yaw[0]))
        line = track[kept]
        out = line[-1] - line[-2] if len(line) > 1 else np.array([np.cos(ego_yaw[-1]), np.sin(ego_yaw[-1])])
        ahead = line[-1] + BEHIND * out / np.linalg.norm(out)
        behind = line[0] - BEHIND * np.array([np.cos(ego_yaw[0]), np.sin(ego_yaw[0])])
        path = Path(np.vstack([behind, line, ahead]))
        ego_xy, s_ego = track, ego_arc_length(path, track, kept)
    profile = StreetProfile(
        sidewalk_left=rng.uniform(1.8, 3.2),
        sidewalk_right=rng.uniform(1.8, 3.0),
        grade=rng.uniform(-0.015, 0.015),
        wave_amplitude=rng.uniform(0.1, 0.4),
    )
    center = EGO_LATERAL  # road centre line relative to the path (which the ego follows)
    s_lo, s_hi = -120.0, path.length + 120.0
    parking = []
    s = s_lo
    while s < s_hi:
        span = rng.uniform(20, 80)
        if rng.random() < 0.6:
            parking.append((s, s + span))
        s += span + rng.uniform(10, 40)
    ground = StreetGround(path, center, profile, np.array(parking).reshape(-1, 2), rng)
    ids = iter(range(1, 1 << 15))
    laid: list[tuple[Placement, list[Shape]]] = []  # static things, in the order they are drawn
    parked: list[tuple[Placement, Agent]] = []

    def gz(xy):
        return float(np.nan_to_num(ground.height_at(np.array([xy[0]]), np.array([xy[1]]))[0]))

    def lay(s: float, shapes: list[Shape], base: list[Shape] | None = None) -> None:
        laid.append((Placement(float(s), footprint(shapes), footprint(base or shapes)), shapes))

    for side in (-1, 1):
        walk = profile.sidewalk_left if side > 0 else profile.sidewalk_right
        edge = profile.curb + walk  # lateral of the sidewalk's outer edge from the road centre
        # building facades with gaps
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            length = rng.uniform(8, 30)
            depth, height = rng.uniform(6, 15), rng.uniform(5, 18)
            setback = rng.uniform(0.5, 5)
            mid = s + length / 2
            lat = center + side * (edge + setback + depth / 2)
            xy = path.offset(np.array([mid]), lat)[0]
            yaw = float(path.heading_at(np.array([mid]))[0])
            facade = Shape(
                BOX,
                np.array([*xy, gz(xy) + height / 2 - 0.3]),
                np.array([length, depth, height]),
                yaw,
                BUILDING,
                0,
                rng.uniform(0.2, 0.5),
            )
            lay(mid, [facade])
            front = rng.random()
            if front < 0.25:  # a fence in front of some buildings
                fxy = path.offset(np.array([mid]), center + side * (edge + 0.3))[0]
                fence = Shape(
                    BOX,
                    np.array([*fxy, gz(fxy) + 0.6]),
                    np.array([length, 0.08, 1.2]),
                    yaw,
                    FENCE,
                    0,
                    0.3,
                    porosity=0.3,
                )
                lay(mid, [fence])
            elif front < 0.55:  # or a hedge
                hh = rng.uniform(0.8, 2.2)
                hxy = path.offset(np.array([mid]), center + side * (edge + 0.6))[0]
                hedge = Shape(
                    BOX,
                    np.array([*hxy, gz(hxy) + hh / 2]),
                    np.array([length * rng.uniform(0.6, 1.0), 0.9, hh]),
                    yaw,
                    VEGETATION,
                    0,
                    rng.uniform(0.3, 0.6),
                    porosity=0.15,
                )
                lay(mid, [hedge])
            s += length + (rng.uniform(1, 5) if rng.random() < 0.85 else rng.uniform(8, 20))
        # a second row of buildings behind the first: what a real street shows through its gaps
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            length, depth, height = rng.uniform(15, 40), rng.uniform(10, 20), rng.uniform(6, 22)
            mid = s + length / 2
            lat = center + side * (edge + rng.uniform(20, 32) + depth / 2)
            xy = path.offset(np.array([mid]), lat)[0]
            yaw = float(path.heading_at(np.array([mid]))[0])
            back = Shape(
                BOX,
                np.array([*xy, gz(xy) + height / 2 - 0.5]),
                np.array([length, depth, height]),
                yaw,
                BUILDING,
                0,
                rng.uniform(0.2, 0.5),
            )
            lay(mid, [back])
            s += length + rng.uniform(1, 8)
        # trees and bushes on the terrain strip, poles and signs at the curb
        s = s_lo + rng.uniform(0, 8)
        while s < s_hi:
            lat = center + side * (edge + rng.uniform(0.5, 3.0))
            xy = path.offset(np.array([s]), lat)[0]
            z = gz(xy)
            if rng.random() < 0.75:
                trunk_h, r = rng.uniform(1.8, 3.5), rng.uniform(0.12, 0.3)
                trunk = Shape(
                    CYLINDER, np.array([*xy, z + trunk_h / 2]), np.array([r, r, trunk_h]), 0.0, TRUNK, 0, 0.35
                )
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
                lay(s, [trunk, *crowns], base=[trunk])  # a crown may hang over a road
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
                lay(s, [bush])
            s += rng.uniform(3, 9)
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:
            xy = path.offset(np.array([s]), center + side * (profile.curb + 0.4))[0]
            z = gz(xy)
            h = rng.uniform(4, 8)
            pole = [Shape(CYLINDER, np.array([*xy, z + h / 2]), np.array([0.1, 0.1, h]), 0.0, POLE, 0, 0.5)]
            if rng.random() < 0.3:
                heading = float(path.heading_at(np.array([s]))[0])
                pole.append(
                    Shape(BOX, np.array([*xy, z + h + 0.35]), np.array([0.05, 0.7, 0.7]), heading, SIGN, 0, 0.9)
                )
            lay(s, pole)
            s += rng.uniform(15, 40)
        # parked cars along the parking strips
        for s0, s1 in parking:
            s = s0 + rng.uniform(0, 4)
            while s < s1:
                shapes = car_shapes(rng)
                length = shapes[0].size[0]
                if rng.random() < 0.65:
                    lat = center + side * (profile.road_half_width + profile.strip_width / 2)
                    car = Agent(next(ids), CAR, shapes, Motion(path, s + length / 2, lat, 0.0))
                    where = _parked_footprint(car)
                    parked.append((Placement(s + length / 2, where, where, parked=True), car))
                s += length + rng.uniform(0.6, 5)
    roads = Roads(path, center, profile.road_half_width, profile.curb)
    keep = one_street([p for p, _ in laid] + [p for p, _ in parked], roads, CLAIM_MARGIN)
    static = [sh for (_, shapes), k in zip(laid, keep[: len(laid)], strict=True) if k for sh in shapes]
    agents = [car for (_, car), k in zip(parked, keep[len(laid) :], strict=True) if k]

    t_end = dt * n_scans
    ego_speed = np.diff(s_ego) / dt if len(s_ego) > 1 else np.array([0.0])
    v_min, v_max = float(ego_speed.min()), float(ego_speed.max())
    n_cars = int(6 + path.length / 25)
    for _ in range(n_cars):
        if rng.random() < 0.7:  # oncoming traffic in the left lane
            lat, speed = center + EGO_LATERAL, -rng.uniform(4, 13)
            s0 = rng.uniform(s_lo + 40, s_hi - 40)
        else:
            # the ego's lane: ahead of it and at least as fast, or behind it and at most as fast, so
            # that no car ever drives through the ego vehicle
            lat = center - EGO_LATERAL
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
        agents.append(Agent(next(ids), CAR, car_shapes(rng), Motion(path, s0, lat, speed)))
    for _ in range(int(3 + path.length / 60)):
        direction = rng.choice([-1, 1])
        lat = center + (-1 if direction > 0 else 1) * (profile.road_half_width - 0.7)
        agents.append(
            Agent(
                next(ids),
                BICYCLIST,
                cyclist_shapes(rng),
                Motion(path, rng.uniform(s_lo + 40, s_hi - 40), lat, direction * rng.uniform(3, 7)),
            )
        )
    for _ in range(int(8 + path.length / 15)):
        side = rng.choice([-1, 1])
        walk = profile.sidewalk_left if side > 0 else profile.sidewalk_right
        lat = center + side * (profile.curb + rng.uniform(0.4, walk - 0.4))
        speed = 0.0 if rng.random() < 0.3 else rng.choice([-1, 1]) * rng.uniform(0.8, 1.7)
        agents.append(
            Agent(next(ids), PERSON, person_shapes(rng), Motion(path, rng.uniform(s_lo + 40, s_hi - 40), lat, speed))
        )
    times = dt * np.arange(n_scans)
    for _ in range(int(1 + path.length / 80)):  # people crossing the street, never through the ego
        for _try in range(20):
            sc = rng.uniform(s_ego[0] - 10, s_ego[-1] + 40)
            speed = rng.uniform(1.0, 1.6)
            width = 2 * (profile.curb + 0.5)
            t0 = rng.uniform(0, max(t_end - 2, 0.1))
            during = (times >= t0 - 1) & (times <= t0 + width / speed + 1)
            if not during.any() or np.min(np.abs(s_ego[during] - sc)) > 8:
                break
        side = rng.choice([-1, 1])
        start = path.offset(np.array([sc]), center + side * (profile.curb + 0.5))[0]
        heading = float(path.heading_at(np.array([sc]))[0]) - side * np.pi / 2
        agents.append(
            Agent(
                next(ids),
                PERSON,
                person_shapes(rng),
                Motion(None, speed=speed, t_start=t0, t_stop=t0 + width / speed, start=tuple(start), heading=heading),
            )
        )
    return Scene(ground, static, agents, Ego(times, np.asarray(ego_xy), np.asarray(ego_yaw)), path)
