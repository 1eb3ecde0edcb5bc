"""What a stage declares, and the context one of its units runs in.

The engine knows nothing of LiDAR: a dataset is an opaque identity (fingerprinted) plus an opener
that the stage's own code knows how to use.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator

import numpy as np

from .store import Artifact


@dataclass(frozen=True)
class DatasetRef:
    """How to open the dataset: ``opener(identity, options)``.

    ``identity`` goes into every fingerprint; ``options`` (e.g. what to do with a bad scan) do not,
    because they never change a result that gets written.
    """

    identity: dict
    opener: Callable[[dict, dict], Any]
    options: dict = field(default_factory=dict)

    def open(self) -> Any:
        return self.opener(self.identity, self.options)


@dataclass
class StageContext:
    """Everything one unit of a stage may use. Picklable, so it travels to worker processes."""

    stage: str
    params: Any
    artifact: Artifact
    upstream: dict[str, Artifact]
    dataset_ref: DatasetRef
    upstream_params: dict[str, Any] = field(default_factory=dict)

    @cached_property
    def dataset(self) -> Any:
        return self.dataset_ref.open()

    def upstream_artifact(self, name: str) -> Artifact:
        """The artifact of a direct or indirect upstream stage."""
        if name not in self.upstream:
            raise KeyError(f"stage {self.stage!r} does not depend on {name!r}")
        return self.upstream[name]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("dataset", None)  # reopen in the worker rather than pickling file handles
        return state


class Stage(ABC):
    """A pipeline stage. Subclasses set the class attributes and implement ``units`` and ``run_unit``."""

    name: ClassVar[str]
    upstream: ClassVar[tuple[str, ...]] = ()
    code_version: ClassVar[int]
    Params: ClassVar[type]
    description: ClassVar[str] = ""
    # True: units run in the calling process whatever the executor (a long unit that uses every core
    # itself, e.g. training: a worker pool would only add a process and cap its threads)
    in_process: ClassVar[bool] = False

    @abstractmethod
    def units(self, ctx: StageContext) -> list[str]:
        """The stage's work units in a deterministic order, e.g. ``["00", "01"]`` or ``["00/w0000"]``."""

    @abstractmethod
    def run_unit(self, ctx: StageContext, unit: str, out_dir: Path) -> dict:
        """Compute one unit, writing its files into ``out_dir``; return JSON-able, deterministic stats.

        A ``skipped`` key (list of ``{"file", "problem"}``) lists bad inputs that were skipped; a
        ``timing`` dict (seconds) is moved to the unit's timings, which are not compared between runs.
        """

    def summarize(self, ctx: StageContext, unit_stats: dict[str, dict]) -> dict:
        """Stage-wide statistics for the manifest, from every unit's stats."""
        return {}

    def inspect_extra(self, artifact: Artifact, units: list[str]) -> dict:
        """Stage-specific statistics shown by ``sft3d inspect`` (tables as column lists)."""
        return {}

    def export_tree(self, ctx: StageContext, units: list[str], out: Path) -> int:
        """Stages whose output is a dataset write it here as a dataset tree; returns scans written."""
        return 0

    def scan_values(self, artifact: Artifact, units: list[str]) -> Iterator[tuple[str, str, np.ndarray]]:
        """Per-point values for export: ``(sequence, scan, (N,) int32)`` in each scan's point order."""
        raise NotImplementedError
