"""Intersections of rays from the sensor origin with the scene's primitives (sensor frame, metres).

Each function takes (n, 3) unit directions and returns (t, cos_incidence): t is the range to the first
hit (inf where there is none), cos_incidence = |normal · direction| for the intensity model.
"""

from __future__ import annotations

import numpy as np

INF = np.inf


def box(d: np.ndarray, center: np.ndarray, yaw: float, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box rotated by ``yaw`` about z, half extents ``half`` (3,)."""
    c, s = np.cos(yaw), np.sin(yaw)
    # into the box frame: rotate by −yaw
    ox, oy = -(c * center[0] + s * center[1]), -(-s * center[0] + c * center[1])
    oz = -center[2]
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tmin = np.full(len(d), -INF)
        tmax = np.full(len(d), INF)
        axis = np.zeros(len(d), dtype=np.int8)
        for k, (o, dd, h) in enumerate(((ox, dx, half[0]), (oy, dy, half[1]), (oz, dz, half[2]))):
            t1 = (-h - o) / dd
            t2 = (h - o) / dd
            near = np.minimum(t1, t2)
            far = np.maximum(t1, t2)
            parallel = dd == 0
            inside = np.abs(o) <= h
            near = np.where(parallel, np.where(inside, -INF, INF), near)
            far = np.where(parallel, np.where(inside, INF, -INF), far)
            axis = np.where(near > tmin, k, axis)
            tmin = np.maximum(tmin, near)
            tmax = np.minimum(tmax, far)
    hit = (tmax >= tmin) & (tmin > 0)
    t = np.where(hit, tmin, INF)
    comp = np.choose(axis, (dx, dy, dz))
    return t, np.abs(comp)


def cylinder(d: np.ndarray, center: np.ndarray, radius: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """A vertical cylinder around (center[0], center[1]) from height z0 to z1 (no caps)."""
    cx, cy = center[0], center[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = -2 * (d[:, 0] * cx + d[:, 1] * cy)
    c = cx * cx + cy * cy - radius * radius
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    z = t * d[:, 2]
    hit = (disc > 0) & (a > 1e-12) & (t > 0) & (z >= z0) & (z <= z1)
    t = np.where(hit, t, INF)
    with np.errstate(invalid="ignore"):
        nx, ny = (t * d[:, 0] - cx) / radius, (t * d[:, 1] - cy) / radius
    return t, np.abs(np.nan_to_num(nx * d[:, 0] + ny * d[:, 1]))


def ellipsoid(d: np.ndarray, center: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned ellipsoid (radii (3,))."""
    o = -center / radii
    dd = d / radii
    a = (dd * dd).sum(1)
    b = 2 * (dd @ o)
    c = o @ o - 1.0
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    hit = (disc > 0) & (t > 0)
    t = np.where(hit, t, INF)
    with np.errstate(invalid="ignore"):
        p = t[:, None] * d - center
        n = p / (radii * radii)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    return t, np.abs(np.nan_to_num((n * d).sum(1)))
