"""The cuboid around each thing of a simulated scene at a time t: what nuScenes' sample annotations
and PandaSet's cuboids are, derived from the simulator's exact geometry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import BOX, CYLINDER, Agent, Scene


@dataclass(frozen=True)
class AgentBox:
    """A thing's box in the world frame: ``center`` (3,) metres, ``size`` (length along its heading,
    width, height) metres, ``yaw`` radians of its heading from the world x axis."""

    instance: int
    semantic: int  # the SemanticKITTI class the simulator gives it (moving classes included)
    center: np.ndarray
    size: np.ndarray
    yaw: float


def local_extent(agent: Agent) -> tuple[np.ndarray, np.ndarray]:
    """(3,) lower and upper corner of the agent's shapes in its own frame (x forward, z up from the
    ground under it). Agent shapes are upright and unrotated in that frame."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for sh in agent.shapes:
        if sh.kind == BOX:
            half = sh.size / 2
        elif sh.kind == CYLINDER:
            half = np.array([sh.size[0], sh.size[1], sh.size[2] / 2])
        else:  # ellipsoid: its radii
            half = np.asarray(sh.size, dtype=np.float64)
        lo = np.minimum(lo, sh.center - half)
        hi = np.maximum(hi, sh.center + half)
    return lo, hi


def agent_boxes(scene: Scene, t: float, near: np.ndarray, max_range: float) -> list[AgentBox]:
    """The boxes of every agent within ``max_range`` (horizontally) of ``near`` (2,) at time t."""
    out = []
    for k in scene.agents_near(t, near, max_range):
        a = scene.agents[k]
        posed = a.posed(t, scene.ground)
        x, y, yaw = a.motion.pose(t)
        if np.hypot(x - near[0], y - near[1]) > max_range:
            continue
        lo, hi = local_extent(a)
        mid = (lo + hi) / 2
        c, s = np.cos(yaw), np.sin(yaw)
        ground_z = posed[0].center[2] - a.shapes[0].center[2]
        center = np.array([x + c * mid[0] - s * mid[1], y + s * mid[0] + c * mid[1], ground_z + mid[2]])
        out.append(AgentBox(a.instance, int(posed[0].semantic), center, hi - lo, float(yaw)))
    return out
