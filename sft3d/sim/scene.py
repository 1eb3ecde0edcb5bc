"""What the sensor sees: static shapes (buildings, poles, vegetation, parked cars) and moving agents
(cars, cyclists, pedestrians) over a ground raster, in the world frame (metres, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .ground import GroundRaster, StreetGround
from .path import Path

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
