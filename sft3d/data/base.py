"""The dataset interface every adapter implements (SemanticKITTI and the simulator's output, nuScenes,
PandaSet, sft3d's own synthetic sequences).

Frames: ``points`` are in the SENSOR frame (x forward, y left, z up, metres); ``pose`` maps the sensor
frame of a scan into the sequence frame, which every recorded-data adapter takes to be the first
scan's sensor frame (so that the same scene gives the same 4D grid whatever format it is stored in).
Intensity is scaled to [0, 1] (SemanticKITTI's remission; nuScenes' and PandaSet's 0–255 divided by
255), so that thresholds on it (Patchwork++'s ``RNR_intensity_thr``) mean the same everywhere.

Labels: SemanticKITTI-style uint32 (the dataset's own semantic class in the low 16 bits, an instance id
in the high 16). A sequence may be labelled on some scans only (nuScenes: key frames): ``labels`` is
None on the others, which are then used for aggregation and not scored.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..pipeline.inputs import note_read

BAD_SCAN_POLICIES = ("fail", "skip")


@dataclass(frozen=True)
class EvalRules:
    """Which points are dropped and which predicted ids mean "no instance".

    Ground truth always comes as SemanticKITTI-style uint32 labels from the adapter: an instance is
    the full 32-bit label wherever its high 16 bits are non-zero.
    """

    ignore_classes: tuple[int, ...]
    no_instance: tuple[int, ...]


def _noting_scan_file(read, file_of: str):
    """``read(self, scan)``, first noting the file it reads (``file_of(scan)``) for the running unit."""

    @functools.wraps(read)
    def noted(self, scan):
        note_read(getattr(self, file_of)(scan))
        return read(self, scan)

    return noted


def _noting_sequence_files(open_sequence):
    """``Dataset.sequence``, noting the files the opened sequence read on opening (poses, calib, …)."""

    @functools.wraps(open_sequence)
    def noted(self, seq_id):
        seq = open_sequence(self, seq_id)
        for f in seq.metadata_files():
            note_read(f)
        return seq

    return noted


class Sequence(ABC):
    """One sequence of scans. ``scan_ids`` are the usable scans in time order.

    Every adapter's ``points`` and ``labels`` note the file they read (``scan_file`` / ``label_file``)
    for the unit that runs, and ``metadata_files`` names what opening the sequence read: the engine
    records those files' digests, so that an edited input makes the units that read it stale. This is
    done here, for every subclass (plugins too), so an adapter cannot forget it."""

    id: str
    scan_ids: list[str]
    has_labels: bool
    on_bad_scan: str = "fail"

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        for method, file_of in (("points", "scan_file"), ("labels", "label_file")):
            if method in cls.__dict__ and not getattr(cls.__dict__[method], "__isabstractmethod__", False):
                setattr(cls, method, _noting_scan_file(cls.__dict__[method], file_of))

    def __init__(self) -> None:
        self.skipped: list[dict] = []

    def metadata_files(self) -> list[Path]:
        """The files opening the sequence read (poses, calibration, times, tables), other than the
        scans' own: their edits make what was computed from the sequence stale."""
        return []

    @abstractmethod
    def points(self, scan: str) -> np.ndarray:
        """(N, 4) float32: x, y, z (metres, sensor frame) and intensity."""

    @abstractmethod
    def labels(self, scan: str) -> np.ndarray | None:
        """(N,) uint32 raw labels (semantic in the low 16 bits, instance in the high 16), or None when
        this scan has none (no labels at all, or a sweep between labelled key frames)."""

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
    # the reader's options as resolved (e.g. nuScenes' version found in the folder): part of the
    # dataset's identity, so another value is another dataset for every fingerprint
    options: dict = {}

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "sequence" in cls.__dict__ and not getattr(cls.__dict__["sequence"], "__isabstractmethod__", False):
            cls.sequence = _noting_sequence_files(cls.__dict__["sequence"])  # type: ignore[method-assign]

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


def check_non_decreasing(t: np.ndarray, path: Path, row: Callable[[int], str], what: str, fmt: str = "g") -> np.ndarray:
    """``t`` (seconds) itself when it never decreases; else one line naming the row (``row(i)``) where it
    first does and the ``what`` (scan, frame) before it. Equal times are allowed."""
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        i = int(back[0]) + 1
        raise InputError(
            path,
            f"{row(i)}: time {t[i]:{fmt}} s is before the previous {what}'s {t[i - 1]:{fmt}} s (times must not decrease)",
        )
    return t
