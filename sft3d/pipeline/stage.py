"""What a stage declares, and the context one of its units runs in.

The engine knows nothing of LiDAR: a dataset is an opaque identity (fingerprinted) plus an opener
that the stage's own code knows how to use.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

from .store import Artifact


@dataclass(frozen=True)
class DatasetRef:
    """How to open the dataset: ``opener(identity, options)``.

    ``identity`` goes into every fingerprint and is opaque to the engine; ``options`` (e.g. what to
    do with a bad scan) do not, because they never change a result that gets written. ``same_data``
    names the identity's keys that say "the same data" (an artifact made with other values of the
    other keys, e.g. another sequence list, is STALE rather than unrelated); empty: the whole identity.
    """

    identity: dict
    opener: Callable[[dict, dict], Any]
    options: dict = field(default_factory=dict)
    same_data: tuple[str, ...] = ()

    def is_same_data(self, other_identity: dict) -> bool:
        keys = self.same_data or tuple(set(self.identity) | set(other_identity))
        return all(other_identity.get(k) == self.identity.get(k) for k in keys)

    def open(self) -> Any:
        return self.opener(self.identity, self.options)


class Reader:
    """Read access to one finished artifact. A stage subclasses it to name its own files (its
    ``Stage.Reader``); downstream stages get an instance from ``ctx.input(name)`` and never spell
    another stage's file names."""

    def __init__(self, artifact: Artifact, params: Any = None):
        self.artifact = artifact
        self.params = params

    def unit_dir(self, unit: str) -> Path:
        return self.artifact.unit_dir(unit)

    def has_unit(self, unit: str) -> bool:
        return self.artifact.is_unit_done(unit)


@dataclass
class StageContext:
    """Everything one unit of a stage may use. Picklable, so it travels to worker processes."""

    stage: str
    params: Any
    artifact: Artifact
    upstream: dict[str, Artifact]
    dataset_ref: DatasetRef
    upstream_params: dict[str, Any] = field(default_factory=dict)
    upstream_readers: dict[str, type[Reader]] = field(default_factory=dict)

    @cached_property
    def dataset(self) -> Any:
        return self.dataset_ref.open()

    def upstream_artifact(self, name: str) -> Artifact:
        """The artifact of a direct or indirect upstream stage."""
        if name not in self.upstream:
            raise KeyError(f"stage {self.stage!r} does not depend on {name!r}")
        return self.upstream[name]

    def input(self, name: str) -> Any:
        """The reader of an upstream stage's artifact (that stage's ``Reader``; typed ``Any`` because the
        engine does not know the stages' reader classes)."""
        art = self.upstream_artifact(name)
        return self.upstream_readers.get(name, Reader)(art, self.upstream_params.get(name))

    def work_dir(self, unit: str) -> Path:
        """A working folder of ``unit`` (e.g. checkpoints) that survives a kill, is kept by resume and
        by gc while this artifact's fingerprint is current, and is not removed when the unit commits."""
        return self.artifact.work_dir(unit)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("dataset", None)  # reopen in the worker rather than pickling file handles
        return state


class Stage(ABC):
    """A pipeline stage. Subclasses set the class attributes and implement ``units`` and ``run_unit``."""

    name: ClassVar[str]
    upstream: ClassVar[tuple[str, ...]] = ()
    code_version: ClassVar[int]
    # The typed parameters (defaults; the configuration layer validates and resolves them) and the
    # class downstream stages read this stage's artifact through.
    Params: ClassVar[type]
    Reader: ClassVar[type[Reader]] = Reader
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
