"""What a LiDAR stage may offer beyond the engine's ``Stage`` (the engine knows nothing of these)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..pipeline import Artifact
from ..pipeline.stage import StageContext


@runtime_checkable
class PointValues(Protocol):
    """A stage with one int32 value per point of every scan (export, eval, view read it)."""

    def scan_values(self, artifact: Artifact, units: list[str]) -> Iterator[tuple[str, str, np.ndarray]]:
        """``(sequence, scan, (N,) int32)`` in each scan's point order."""
        ...


@runtime_checkable
class TreeExport(Protocol):
    """A stage whose output is a dataset, written by ``sft3d export`` as a dataset tree."""

    def export_tree(self, ctx: StageContext, units: list[str], out: Path) -> int:
        """Write the tree under ``out``; returns the number of scans written."""
        ...
