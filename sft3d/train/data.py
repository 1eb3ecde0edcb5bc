"""Training inputs in numpy: scan sources, point features, augmentation, voxel-level targets.

A *source* is one sequence the trainer may draw scans from (a real sequence with pseudo-labels from a
per-point stage, or a synthetic sequence); it knows nothing of files — the stage builds sources from
the readers the engine hands it. Label values: ground 0 (one target mask), ignored −1, instances ≥ 1.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

DIST_SCALE = 10.0  # metres: the distance-to-centroid feature is divided by this


class ScanSource(Protocol):
    """One sequence of scans with training targets."""

    name: str
    n_scans: int

    def points(self, i: int) -> np.ndarray:
        """(N, 4) float32: x, y, z (metres, sensor frame), intensity."""

    def targets(self, i: int) -> np.ndarray:
        """(N,) int64 target ids: 0 ground, −1 ignored, ≥ 1 instances (ids shared over the sequence)."""

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) float64 sensor frame of scan i → the sequence frame."""


@dataclass
class CallableSource:
    """A ScanSource from three functions of the scan index (what the stages build)."""

    name: str
    n_scans: int
    points_fn: Callable[[int], np.ndarray]
    targets_fn: Callable[[int], np.ndarray]
    pose_fn: Callable[[int], np.ndarray]

    def points(self, i: int) -> np.ndarray:
        return self.points_fn(i)

    def targets(self, i: int) -> np.ndarray:
        return self.targets_fn(i)

    def pose(self, i: int) -> np.ndarray:
        return self.pose_fn(i)


@dataclass
class ScanInput:
    """One scan as the network sees it.

    ``xyz`` (N, 3) float32 metres (sensor frame, after augmentation); ``feats`` (N, 2) float32
    (intensity, distance to the scan's centroid / DIST_SCALE); ``pose`` (4, 4) sensor → sequence frame
    (of the unaugmented scan); ``labels`` (N,) int64 targets or None at inference."""

    xyz: np.ndarray
    feats: np.ndarray
    pose: np.ndarray
    labels: np.ndarray | None = None


def point_features(xyz: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """(N, 2) float32: intensity and distance to the scan centroid (scaled), as UNIT's input features."""
    dist = np.linalg.norm(xyz - xyz.mean(0), axis=1) / DIST_SCALE
    return np.stack([intensity.astype(np.float32), dist.astype(np.float32)], axis=1)


def augment(xyz: np.ndarray, rng: np.random.Generator, scale: tuple[float, float] = (0.9, 1.1)) -> np.ndarray:
    """Stage 1's augmentation: rotation about z by U[0°, 360°) and a uniform scale."""
    theta = rng.uniform(0.0, 2.0 * np.pi)
    s = rng.uniform(*scale)
    c, si = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]]) * s
    return (xyz.astype(np.float64) @ rot.T).astype(np.float32)


def make_input(
    points: np.ndarray, pose: np.ndarray, labels: np.ndarray | None = None, rng: np.random.Generator | None = None
) -> ScanInput:
    """Features of one scan; augmented when ``rng`` is given."""
    xyz = points[:, :3].astype(np.float32)
    if rng is not None:
        xyz = augment(xyz, rng)
    return ScanInput(xyz=xyz, feats=point_features(xyz, points[:, 3]), pose=pose, labels=labels)


def voxel_majority(point_to_voxel: np.ndarray, labels: np.ndarray, n_voxels: int) -> np.ndarray:
    """(M,) int64 the most frequent label of each voxel's points (ties: the smallest label)."""
    if len(labels) == 0:
        return np.full(n_voxels, -1, dtype=np.int64)
    # one int64 key per (voxel, label), ordered as the pair: a 1-D unique, far cheaper than axis=0
    lab = labels.astype(np.int64)
    lo = int(lab.min())
    span = int(lab.max()) - lo + 1
    keys, counts = np.unique(point_to_voxel.astype(np.int64) * span + (lab - lo), return_counts=True)
    uniq = np.stack([keys // span, keys % span + lo], axis=1)
    order = np.lexsort((uniq[:, 1], -counts, uniq[:, 0]))
    uniq = uniq[order]
    first = np.ones(len(uniq), dtype=bool)
    first[1:] = uniq[1:, 0] != uniq[:-1, 0]
    out = np.full(n_voxels, -1, dtype=np.int64)
    out[uniq[first, 0]] = uniq[first, 1]
    return out


@dataclass
class VoxelTargets:
    """A scan's targets at voxel level: ``ids`` (K,) int64 (0 = ground), ``voxel_instance`` (M,) int64
    index into ``ids`` per voxel (−1: ignored), ``centroids`` (K, 3) float64 metres, sequence frame
    (mean of the instance's points)."""

    ids: np.ndarray
    voxel_instance: np.ndarray
    centroids: np.ndarray


def voxel_targets(point_to_voxel: np.ndarray, labels: np.ndarray, n_voxels: int, xyz_seq: np.ndarray) -> VoxelTargets:
    """Targets of one scan from per-point labels; ``xyz_seq`` (N, 3) the points in the sequence frame."""
    vlab = voxel_majority(point_to_voxel, labels, n_voxels)
    ids = np.unique(vlab[vlab >= 0])
    inst = np.full(n_voxels, -1, dtype=np.int64)
    keep = vlab >= 0
    inst[keep] = np.searchsorted(ids, vlab[keep])
    pt_inst = np.full(len(labels), -1, dtype=np.int64)
    present = np.isin(labels, ids)
    pt_inst[present] = np.searchsorted(ids, labels[present])
    cent = np.zeros((len(ids), 3))
    if len(ids):
        m = pt_inst >= 0
        counts = np.bincount(pt_inst[m], minlength=len(ids)).astype(np.float64)
        for d in range(3):
            cent[:, d] = np.bincount(pt_inst[m], weights=xyz_seq[m, d], minlength=len(ids)) / np.maximum(counts, 1)
    return VoxelTargets(ids=ids, voxel_instance=inst, centroids=cent)
