"""sft3d's own synthetic sequences (a ``synth`` artifact) through the dataset interface, so that every
stage, the evaluation and the training read them like any recorded dataset.

Root: the synth artifact directory (``artifacts/synth/<fp>``); sequences: its units (``s000`` …).
Labels follow the SemanticKITTI convention: pasted objects are the exact ground truth (semantic 10,
instance in the high 16 bits); base points are 0 (unlabeled: they carry pseudo-labels, not truth).
``pseudo_labels`` gives the training targets (base pseudo-labels and pasted ids)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.ragged import RaggedGroup
from .base import Dataset, Sequence
from .registry import Adapter
from .semantickitti import RULES as KITTI_RULES

SCANS = "scans.zarr"
PASTED_SEMANTIC = 10


class SyntheticSequence(Sequence):
    def __init__(self, root: Path, seq_id: str, on_bad_scan: str = "fail"):
        super().__init__()
        self.id = seq_id
        self.on_bad_scan = on_bad_scan
        self.path = root / seq_id / SCANS
        if not self.path.is_dir():
            raise InputError(self.path, "not a synthetic sequence (no scans.zarr)")
        self.group = RaggedGroup(self.path)
        self.scan_ids = [f"{i:06d}" for i in range(self.group.n_scans)]
        self._index = {s: i for i, s in enumerate(self.scan_ids)}
        self._base_poses = np.array(self.group.attrs["poses"])
        self._poses = np.linalg.inv(self._base_poses[0]) @ self._base_poses
        self.has_labels = True

    def _i(self, scan: str) -> int:
        return self._index[scan]

    def points(self, scan: str) -> np.ndarray:
        return self.group.scan("points", self._i(scan))

    def labels(self, scan: str) -> np.ndarray:
        i = self._i(scan)
        lab = self.group.scan("label", i).astype(np.int64)
        return np.where(self.group.scan("synthetic", i), PASTED_SEMANTIC | (lab << 16), 0).astype(np.uint32)

    def pseudo_labels(self, scan: str) -> np.ndarray:
        """(N,) int32 training targets: the base scene's pseudo-labels and the pasted objects' ids."""
        return self.group.scan("label", self._i(scan))

    def synthetic(self, scan: str) -> np.ndarray:
        return self.group.scan("synthetic", self._i(scan))

    def pose(self, scan: str) -> np.ndarray:
        return self._poses[self._i(scan)]

    def base_pose(self, scan: str) -> np.ndarray:
        """(4, 4) sensor → the base sequence's frame, the frame placements are recorded in."""
        return self._base_poses[self._i(scan)]

    def time(self, scan: str) -> float:
        return 0.1 * self._i(scan)

    def scan_file(self, scan: str) -> Path:
        return self.path

    def label_file(self, scan: str) -> Path:
        return self.path

    def n_points(self, scan: str) -> int:
        i = self._i(scan)
        return int(self.group.offsets[i + 1] - self.group.offsets[i])


class SyntheticDataset(Dataset):
    name = "synthetic"

    def __init__(self, root: str | Path, sequences: list[str] | None = None, on_bad_scan: str = "fail"):
        self.root = Path(root)
        self.on_bad_scan = on_bad_scan
        if not self.root.is_dir():
            raise InputError(self.root, "synthetic dataset root not found (give a synth artifact directory)")
        available = sorted(d.name for d in self.root.iterdir() if (d / SCANS).is_dir())
        if not available:
            raise InputError(self.root, "no synthetic sequences here (expected s000/scans.zarr …)")
        for s in sequences or []:
            if s not in available:
                raise InputError(self.root / s, f"sequence not found (available: {', '.join(available)})")
        self.sequence_ids = list(sequences) if sequences else available

    def sequence(self, seq_id: str) -> SyntheticSequence:
        return SyntheticSequence(self.root, seq_id, self.on_bad_scan)


ADAPTER = Adapter(
    name="synthetic",
    dataset=SyntheticDataset,
    presets={"synthetic": {}},
    rules={"*": KITTI_RULES},
    description="sft3d's own synthetic sequences (a synth artifact directory)",
)
