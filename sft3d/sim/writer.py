"""Simulated sequences on disk as SemanticKITTI trees, byte-identical for the same seed."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .render import Renderer, ScanResult
from .scene import Scene
from .sensor import SensorModel
from .street import street_scene

DT = 0.1  # seconds between scans (10 Hz)
# velodyne → camera 0, as in KITTI: x_cam = −y_velo, y_cam = −z_velo, z_cam = x_velo, plus an offset
SIM_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Trajectory:
    """An ego track to follow: (S, 2) positions and (S,) headings in a world frame."""

    xy: np.ndarray
    yaw: np.ndarray


def read_kitti_trajectory(poses_file: Path, calib_file: Path | None, start: int, n_scans: int) -> Trajectory:
    """Positions and headings of the velodyne along ``n_scans`` rows of a KITTI poses.txt from ``start``."""
    from ..data.semantickitti import read_calib_tr, read_poses

    cam = read_poses(Path(poses_file))
    if start + n_scans > len(cam):
        from ..errors import InputError

        raise InputError(poses_file, f"{len(cam)} poses; scans {start}..{start + n_scans - 1} asked for")
    tr = read_calib_tr(Path(calib_file)) if calib_file else SIM_TR
    velo = np.linalg.inv(tr) @ cam[start : start + n_scans] @ tr
    first = np.linalg.inv(velo[0])
    rel = first @ velo
    return Trajectory(rel[:, :2, 3].copy(), np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))


def sensor_poses(scene: Scene, sensor: SensorModel) -> np.ndarray:
    """(S, 4, 4) world poses of the upright sensor, ``sensor.height`` above the ground under it."""
    xy, yaw = scene.ego.xy, scene.ego.yaw
    z = np.nan_to_num(scene.ground.height_at(xy[:, 0], xy[:, 1])) + sensor.height
    T = np.tile(np.eye(4), (len(xy), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return T


def render_sequence(
    scene: Scene, sensor: SensorModel, seed: int, seq_index: int, on_scan: Callable[[int, ScanResult], None]
) -> np.ndarray:
    """Render every ego pose of the scene; returns the (S, 4, 4) world poses of the sensor."""
    renderer = Renderer(sensor)
    poses = sensor_poses(scene, sensor)
    for i, t in enumerate(scene.ego.times):
        rng = np.random.default_rng([seed, seq_index, i, 1])
        yaw = float(scene.ego.yaw[i])
        on_scan(i, renderer.render(scene, float(t), poses[i, :3, 3], yaw, rng))
    return poses


def make_scene(seed: int, seq_index: int, n_scans: int, dt: float, trajectory: Trajectory | None = None) -> Scene:
    """The street scene of sequence ``seq_index``: the same for the same arguments, whatever layout it
    is then written in (SemanticKITTI, nuScenes, PandaSet)."""
    scene_rng = np.random.default_rng([seed, seq_index, 0])
    if trajectory is None:
        return street_scene(scene_rng, n_scans, dt)
    return street_scene(scene_rng, n_scans, dt, ego_track=trajectory.xy, ego_yaw=trajectory.yaw)


def first_scan_bytes(seed: int, seq_index: int, n_scans: int) -> tuple[bytes, bytes]:
    """The bytes :func:`write_sequence` writes for scan 0 (velodyne .bin, .label) of a generated street,
    rendered alone (what tells whether a folder written without a manifest holds these sequences)."""
    sensor = SensorModel()
    scene = make_scene(seed, seq_index, n_scans, DT)
    pose = sensor_poses(scene, sensor)[0]
    rng = np.random.default_rng([seed, seq_index, 0, 1])
    scan = Renderer(sensor).render(scene, float(scene.ego.times[0]), pose[:3, 3], float(scene.ego.yaw[0]), rng)
    return scan.points.astype("<f4").tobytes(), scan.labels.astype("<u4").tobytes()


def write_sequence(
    out: Path,
    seq_id: str,
    seq_index: int,
    n_scans: int,
    seed: int,
    trajectory: Trajectory | None = None,
    sensor: SensorModel | None = None,
    progress: Callable[[str, int], None] | None = None,
) -> Scene:
    """One sequence: velodyne/*.bin, labels/*.label, poses.txt (camera frame), calib.txt, times.txt."""
    sensor = sensor or SensorModel()
    scene = make_scene(seed, seq_index, n_scans, DT, trajectory)
    d = Path(out) / "sequences" / seq_id
    (d / "velodyne").mkdir(parents=True, exist_ok=True)
    (d / "labels").mkdir(exist_ok=True)

    def save(i: int, scan: ScanResult) -> None:
        scan.points.astype("<f4").tofile(d / "velodyne" / f"{i:06d}.bin")
        scan.labels.astype("<u4").tofile(d / "labels" / f"{i:06d}.label")
        if progress is not None:
            progress(seq_id, i)

    from ..data.semantickitti import write_metadata

    world = render_sequence(scene, sensor, seed, seq_index, save)
    write_metadata(
        d,
        world,
        DT * np.arange(n_scans),
        SIM_TR,
        ("P0: 7.188560e+02 0.0 6.071928e+02 0.0 0.0 7.188560e+02 1.852157e+02 0.0 0.0 0.0 1.0 0.0",),
    )
    return scene


def simulate(
    out: Path,
    n_sequences: int,
    n_scans: int,
    seed: int,
    trajectory: Trajectory | None = None,
    progress: Callable[[str, int], None] | None = None,
    first: int = 0,
) -> list[str]:
    """Write sequences 00, 01, … under ``out`` (SemanticKITTI layout); returns their ids. Those before
    ``first`` are taken as written (a sequence's bytes depend on (seed, index, scans) only)."""
    if n_sequences < 1 or n_scans < 1:
        from ..errors import ConfigError

        raise ConfigError("--sequences and --scans must be at least 1")
    ids = [f"{k:02d}" for k in range(n_sequences)]
    for k, seq_id in enumerate(ids):
        if k >= first:
            write_sequence(out, seq_id, k, n_scans, seed, trajectory, progress=progress)
    return ids
