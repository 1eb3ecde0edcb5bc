"""Write small SemanticKITTI trees for tests: a 64-beam sensor over flat ground with a few boxes.

Not the simulator (that is ``sft3d simulate``); just enough geometry for Patchwork++ to find ground
and for the engine to have real files, labels and poses to work on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SENSOR_HEIGHT = 1.73
# velodyne → camera: x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo
TR = np.array([[0, -1, 0, 0.0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]], dtype=np.float64)


def scan_points(rng: np.random.Generator, n_azimuth: int = 720) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) float32 points (sensor frame) and (N,) uint32 labels: road (40) and boxes (car, 10)."""
    elev = np.deg2rad(np.linspace(2.0, -24.9, 64))
    az = np.linspace(-np.pi, np.pi, n_azimuth, endpoint=False)
    e, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    down = d[:, 2] < -1e-3
    t = -SENSOR_HEIGHT / d[down, 2]
    keep = t < 60
    ground = d[down][keep] * t[keep, None]
    ground += rng.normal(0, 0.01, ground.shape)
    boxes = []
    for _ in range(6):
        c = rng.uniform([-25, -25], [25, 25])
        if np.hypot(*c) < 5:
            c += 6
        size = rng.uniform([3.5, 1.6, 1.3], [4.5, 1.9, 1.6])
        pts = rng.uniform(-0.5, 0.5, (400, 3)) * size
        pts[:, :2] += c
        pts[:, 2] += size[2] / 2 - SENSOR_HEIGHT + 0.05
        boxes.append(pts)
    obj = np.concatenate(boxes)
    xyz = np.concatenate([ground, obj])
    inst = np.concatenate([np.zeros(len(ground), np.uint32)] + [np.full(400, k + 1, np.uint32) for k in range(6)])
    sem = np.where(inst > 0, 10, 40).astype(np.uint32)
    labels = sem | (inst << 16)
    intensity = rng.uniform(0, 1, (len(xyz), 1))
    return np.hstack([xyz, intensity]).astype(np.float32), labels


def write_kitti_tree(
    root: Path, n_sequences: int = 2, n_scans: int = 3, seed: int = 0, with_labels: bool = True
) -> Path:
    rng = np.random.default_rng(seed)
    for s in range(n_sequences):
        d = Path(root) / "sequences" / f"{s:02d}"
        (d / "velodyne").mkdir(parents=True, exist_ok=True)
        if with_labels:
            (d / "labels").mkdir(exist_ok=True)
        poses = []
        for i in range(n_scans):
            pts, lab = scan_points(rng)
            pts.tofile(d / "velodyne" / f"{i:06d}.bin")
            if with_labels:
                lab.tofile(d / "labels" / f"{i:06d}.label")
            velo_pose = np.eye(4)
            velo_pose[0, 3] = 0.7 * i  # driving forward along x
            poses.append((TR @ velo_pose @ np.linalg.inv(TR))[:3].reshape(-1))
        np.savetxt(d / "poses.txt", np.array(poses), fmt="%.9e")
        (d / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n_scans)))
        (d / "calib.txt").write_text(
            "P0: 7.07e+02 0 6.01e+02 0 0 7.07e+02 1.83e+02 0 0 0 1 0\n"
            "Tr: " + " ".join(f"{v:.9e}" for v in TR[:3].reshape(-1)) + "\n"
        )
    return Path(root)
