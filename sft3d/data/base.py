"""The dataset interface every adapter implements (SemanticKITTI now; the simulator, nuScenes, PandaSet
and sft3d's own synthetic sequences later).

Frames: ``points`` are in the SENSOR frame (x forward, y left, z up, metres); ``pose`` maps the sensor
frame of a scan into the sequence frame (the first scan's sensor frame for SemanticKITTI).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

BAD_SCAN_POLICIES = ("fail", "skip")


@dataclass(frozen=True)
class EvalRules:
    """Which points are dropped and which predicted ids mean "no instance".

    Ground truth always comes as SemanticKITTI-style uint32 labels from the adapter: an instance is
    the full 32-bit label wherever its high 16 bits are non-zero.
    """

    ignore_classes: tuple[int, ...]
    no_instance: tuple[int, ...]


class Sequence(ABC):
    """One sequence of scans. ``scan_ids`` are the usable scans in time order."""

    id: str
    scan_ids: list[str]
    has_labels: bool
    on_bad_scan: str = "fail"

    def __init__(self) -> None:
        self.skipped: list[dict] = []

    @abstractmethod
    def points(self, scan: str) -> np.ndarray:
        """(N, 4) float32: x, y, z (metres, sensor frame) and intensity."""

    @abstractmethod
    def labels(self, scan: str) -> np.ndarray | None:
        """(N,) uint32 raw labels (semantic in the low 16 bits, instance in the high 16), or None."""

    @abstractmethod
    def pose(self, scan: str) -> np.ndarray:
        """(4, 4) float64: sensor frame of ``scan`` → sequence frame."""

    @abstractmethod
    def time(self, scan: str) -> float:
        """Seconds since the start of the sequence."""

    @abstractmethod
    def scan_file(self, scan: str) -> Path:
        """The file the scan's points are read from (named in error messages)."""

    @abstractmethod
    def label_file(self, scan: str) -> Path:
        """The file the scan's labels are (or would be) read from (named in error messages)."""

    @abstractmethod
    def n_points(self, scan: str) -> int:
        """Number of points in the scan, known without reading it."""

    def poses(self, scans: list[str] | None = None) -> np.ndarray:
        """(S, 4, 4) float64 poses of ``scans`` (default: every usable scan)."""
        return np.stack([self.pose(s) for s in (scans if scans is not None else self.scan_ids)])

    def skip_or_raise(self, err: InputError) -> None:
        """Apply the bad-scan policy to a problem found in one scan."""
        if self.on_bad_scan != "skip":
            raise err
        self.skipped.append({"file": err.path, "problem": err.problem})

    def iter_scans(
        self, scans: list[str] | None = None, with_labels: bool = False
    ) -> Iterator[tuple[str, np.ndarray, np.ndarray | None]]:
        """Yield ``(scan, points, labels)``, applying the bad-scan policy to problems found on reading."""
        for scan in scans if scans is not None else self.scan_ids:
            try:
                pts = self.points(scan)
                lab = self.labels(scan) if (with_labels and self.has_labels) else None
            except InputError as err:
                self.skip_or_raise(err)
                continue
            yield scan, pts, lab


class Dataset(ABC):
    name: str
    root: Path
    sequence_ids: list[str]

    @abstractmethod
    def sequence(self, seq_id: str) -> Sequence:
        """Open (and validate) one sequence."""


def check_points(points: np.ndarray, path: Path) -> np.ndarray:
    """Reject scans the algorithms cannot take: empty, wrong shape, non-finite values."""
    if points.ndim != 2 or points.shape[1] != 4:
        raise InputError(path, f"expected (N, 4) points, got shape {points.shape}")
    if len(points) == 0:
        raise InputError(path, "empty scan (0 points)")
    if np.isfinite(points).all():  # one flat reduction; the per-row check only runs for bad scans
        return points
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(path, f"{int(bad.sum())} points with non-finite values (first at row {int(np.argmax(bad))})")
    return points


def check_rigid(T: np.ndarray, path: Path, row: int) -> None:
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise InputError(path, f"row {row + 1}: not a rigid transform (rotation part is not orthonormal)")
