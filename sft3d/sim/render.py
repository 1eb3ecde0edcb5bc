"""One scan: nearest hit per ray over the ground and every shape (a z-buffer on the beam × azimuth
grid), then range noise, dropouts, spurious returns and intensity. All in the sensor frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry
from .ground import REFLECTANCE as GROUND_REFLECTANCE
from .ground import SEMANTIC as GROUND_SEMANTIC
from .scene import BOX, CYLINDER, OUTLIER, VEGETATION, Scene, Shape
from .sensor import SensorModel

GROUND_ID = -1
OUTLIER_ID = -2


@dataclass
class ScanResult:
    points: np.ndarray  # (N, 4) float32: x, y, z (sensor frame, metres), intensity in [0, 1)
    labels: np.ndarray  # (N,) uint32: semantic | instance << 16
    source: np.ndarray  # (N,) int32: index into ``shapes``, GROUND_ID or OUTLIER_ID
    clean_range: np.ndarray  # (N,) float64 noiseless range of each return
    ray: np.ndarray  # (N,) int64 flat ray index (beam * n_azimuth + column)
    shapes: list[Shape]  # the shapes of this scan, in the sensor frame


def to_sensor_frame(shapes: list[Shape], origin: np.ndarray, yaw: float) -> list[Shape]:
    """World shapes → the sensor frame of a sensor at ``origin`` with heading ``yaw`` (upright)."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = []
    for sh in shapes:
        rel = sh.center - origin
        center = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
        out.append(Shape(sh.kind, center, sh.size, sh.yaw - yaw, sh.semantic, sh.instance, sh.reflectance, sh.porosity))
    return out


class Renderer:
    def __init__(self, sensor: SensorModel):
        self.sensor = sensor
        self.rays = sensor.ray_grid()  # (B, W, 3)
        self.elev = np.deg2rad(np.asarray(sensor.elevations_deg))
        self.az_step = 2 * np.pi / sensor.n_azimuth

    def _window(self, sh: Shape) -> tuple[slice, np.ndarray] | None:
        """Beams and azimuth columns whose rays can meet the shape's bounding sphere."""
        r = sh.radius() + 0.05
        dxy = float(np.hypot(sh.center[0], sh.center[1]))
        d3 = float(np.linalg.norm(sh.center))
        W = self.sensor.n_azimuth
        if d3 - r > self.sensor.max_range:
            return None
        if dxy <= r or d3 <= r:
            return slice(0, len(self.elev)), np.arange(W)
        half = np.arcsin(min(1.0, r / dxy))
        az = np.arctan2(sh.center[1], sh.center[0])
        c0 = int(np.floor((az - half + np.pi) / self.az_step))
        c1 = int(np.ceil((az + half + np.pi) / self.az_step))
        cols = np.arange(c0, c1 + 1) % W
        el = np.arctan2(sh.center[2], dxy)
        he = np.arcsin(min(1.0, r / d3)) + 0.01
        rows = np.flatnonzero((self.elev >= el - he) & (self.elev <= el + he))
        if len(rows) == 0:
            return None
        return slice(int(rows[0]), int(rows[-1]) + 1), cols

    def render(self, scene: Scene, t: float, origin: np.ndarray, yaw: float, rng: np.random.Generator) -> ScanResult:
        sensor = self.sensor
        B, W, _ = self.rays.shape
        flat = self.rays.reshape(-1, 3)
        rng_t = np.full(B * W, np.inf)
        cos_i = np.zeros(B * W)
        source = np.full(B * W, GROUND_ID, dtype=np.int32)

        # ground, in the world frame (the sensor is upright: only the heading rotates rays)
        c, s = np.cos(yaw), np.sin(yaw)
        world = np.stack([c * flat[:, 0] - s * flat[:, 1], s * flat[:, 0] + c * flat[:, 1], flat[:, 2]], axis=1)
        ground = scene.ground.near(origin[0], origin[1], sensor.max_range)  # what this scan's rays can reach
        rng_t[:] = ground.intersect(origin, world, sensor.max_range)
        cos_i[:] = np.abs(flat[:, 2])

        shapes = to_sensor_frame(scene.shapes_near(t, origin[:2], sensor.max_range), origin, yaw)
        T = rng_t.reshape(B, W)
        C = cos_i.reshape(B, W)
        S = source.reshape(B, W)
        for k, sh in enumerate(shapes):
            win = self._window(sh)
            if win is None:
                continue
            rows, cols = win
            d = self.rays[rows][:, cols].reshape(-1, 3)
            if sh.kind == BOX:
                tk, ck = geometry.box(d, sh.center, sh.yaw, sh.size / 2)
            elif sh.kind == CYLINDER:
                tk, ck = geometry.cylinder(
                    d, sh.center, sh.size[0], sh.center[2] - sh.size[2] / 2, sh.center[2] + sh.size[2] / 2
                )
            else:
                tk, ck = geometry.ellipsoid(d, sh.center, sh.size)
            if sh.porosity > 0:
                tk = np.where(rng.random(len(tk)) < sh.porosity, np.inf, tk)
            shape2 = (rows.stop - rows.start, len(cols))
            tk, ck = tk.reshape(shape2), ck.reshape(shape2)
            cur = T[rows][:, cols]
            nearer = tk < cur
            if not nearer.any():
                continue
            T[rows, cols] = np.where(nearer, tk, cur)
            C[rows, cols] = np.where(nearer, ck, C[rows][:, cols])
            S[rows, cols] = np.where(nearer, k, S[rows][:, cols])

        # spurious returns: dust and multipath in front of whatever the ray would have hit
        n_sp = sensor.spurious_per_scan
        sp = rng.choice(B * W, size=n_sp, replace=False) if n_sp else np.zeros(0, np.int64)
        sp_range = rng.uniform(sensor.min_range + 0.5, 40.0, n_sp)
        sp_keep = sp_range < rng_t[sp]
        rng_t[sp[sp_keep]] = sp_range[sp_keep]
        source[sp[sp_keep]] = OUTLIER_ID
        cos_i[sp[sp_keep]] = 0.3

        valid = np.isfinite(rng_t) & (rng_t >= sensor.min_range) & (rng_t <= sensor.max_range)
        idx = np.flatnonzero(valid)
        src = source[idx]
        r_clean = rng_t[idx]

        # materials
        refl = np.empty(len(idx))
        sem = np.empty(len(idx), dtype=np.uint32)
        inst = np.zeros(len(idx), dtype=np.uint32)
        g = src == GROUND_ID
        p_world = origin[:2] + r_clean[g, None] * world[idx[g], :2]
        gcls = ground.class_at(p_world[:, 0], p_world[:, 1])
        sem[g] = GROUND_SEMANTIC[gcls]
        refl[g] = GROUND_REFLECTANCE[gcls]
        o = src == OUTLIER_ID
        sem[o] = OUTLIER
        refl[o] = 0.05
        obj = ~g & ~o
        if obj.any():
            table_sem = np.array([sh.semantic for sh in shapes], dtype=np.uint32)
            table_inst = np.array([sh.instance for sh in shapes], dtype=np.uint32)
            table_refl = np.array([sh.reflectance for sh in shapes])
            sem[obj] = table_sem[src[obj]]
            inst[obj] = table_inst[src[obj]]
            refl[obj] = table_refl[src[obj]]

        intensity = refl * (0.4 + 0.6 * cos_i[idx]) * np.exp(-r_clean / 150.0) + rng.normal(0, 0.02, len(idx))
        intensity = np.clip(intensity, 0.0, 0.99)
        # dropouts: more at long range and on dark surfaces
        p_drop = sensor.dropout + 0.06 * (r_clean / sensor.max_range) ** 2 + 0.08 * (intensity < 0.03)
        keep = rng.random(len(idx)) >= p_drop
        noise = rng.normal(0, sensor.range_noise, len(idx))
        noise[sem == VEGETATION] += rng.normal(0, 0.03, int((sem == VEGETATION).sum()))  # leaves
        r_noisy = np.maximum(r_clean + noise, sensor.min_range)

        idx, src, r_clean, r_noisy = idx[keep], src[keep], r_clean[keep], r_noisy[keep]
        xyz = r_noisy[:, None] * flat[idx]
        points = np.hstack([xyz, intensity[keep, None]]).astype(np.float32)
        labels = sem[keep] | (inst[keep] << np.uint32(16))
        return ScanResult(points, labels.astype(np.uint32), src, r_clean, idx, shapes)
