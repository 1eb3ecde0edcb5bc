"""Helpers the LiDAR stages share: reading the ground artifact, window units, chunk units (a long
sequence split into units of bounded size), transforms, and the memory check before a big allocation."""

from __future__ import annotations

import contextlib
import re
import resource
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..errors import ConfigError
from ..io.ragged import RaggedGroup, RaggedParts
from ..ops.frames import to_frame  # noqa: F401  (re-exported for the stages)
from ..ops.windows import window_bounds
from ..pipeline.stage import Reader, StageContext


def ground_group(ctx: StageContext, seq_id: str) -> RaggedGroup:
    return ctx.input("ground").group(seq_id)


def sequence_scans(ctx: StageContext, seq_id: str) -> list[str]:
    """The scans of a sequence that the ground stage kept (all usable scans before it has run)."""
    ground = ctx.input("ground")
    if ground.has_unit(seq_id):
        return ground.scans(seq_id)
    return list(ctx.dataset.sequence(seq_id).scan_ids)


def window_unit(seq_id: str, k: int) -> str:
    """The unit name of window k of a sequence, e.g. 00/w0003."""
    return f"{seq_id}/w{k:04d}"


def window_units(ctx: StageContext, window: int, stride: int) -> list[str]:
    units = []
    for seq_id in ctx.dataset.sequence_ids:
        n = len(sequence_scans(ctx, seq_id))
        units += [window_unit(seq_id, k) for k in range(len(window_bounds(n, window, stride)))]
    return units


def parse_window_unit(unit: str) -> tuple[str, int]:
    seq_id, w = unit.split("/")
    return seq_id, int(w[1:])


# -- chunks: a sequence split into units of consecutive scans --------------------------------------
# A stage whose work is per scan (or per track that starts in a scan range) declares ``chunk_scans``:
# 0 keeps each sequence one unit named by the sequence ("00"), N > 0 splits a sequence of more than
# N scans into ceil(S / N) units ``00/c0000``, ``00/c0001``, … of consecutive scans. Its reader finds
# a sequence's units on disk (``units_on_disk``) and composes them into the whole sequence.
_CHUNK = re.compile(r"c\d{4,}")


def chunk_unit(seq_id: str, k: int) -> str:
    """The unit name of chunk k of a sequence, e.g. 00/c0003."""
    return f"{seq_id}/c{k:04d}"


def chunk_bounds(n_scans: int, chunk_scans: int) -> list[tuple[int, int]]:
    """[start, end) of each chunk of a sequence of ``n_scans`` scans: one for the whole sequence when
    ``chunk_scans`` is 0 or not below it, else ceil(n / chunk_scans) of sizes within one of each other."""
    if not chunk_scans or n_scans <= chunk_scans:
        return [(0, n_scans)]
    m = -(-n_scans // chunk_scans)
    cuts = [k * n_scans // m for k in range(m + 1)]
    return list(zip(cuts[:-1], cuts[1:]))


def sequence_units(seq_id: str, n_scans: int, chunk_scans: int) -> list[str]:
    """The units of one sequence: the sequence itself, or its chunks in order."""
    n = len(chunk_bounds(n_scans, chunk_scans))
    return [seq_id] if n == 1 else [chunk_unit(seq_id, k) for k in range(n)]


def parse_unit(unit: str) -> tuple[str, int | None]:
    """(sequence, chunk index or None for a whole-sequence unit)."""
    seq_id, _, chunk = unit.partition("/")
    if chunk and _CHUNK.fullmatch(chunk):
        return seq_id, int(chunk[1:])
    return unit, None


def chunk_units(ctx: StageContext, chunk_scans: int) -> list[str]:
    """Every sequence's units over the scans the ground stage kept (the dataset's before it ran)."""
    units: list[str] = []
    for seq_id in ctx.dataset.sequence_ids:
        units += sequence_units(seq_id, len(sequence_scans(ctx, seq_id)), chunk_scans)
    return units


def dataset_chunk_units(ctx: StageContext, chunk_scans: int) -> list[str]:
    """Every sequence's units over the dataset's scans (for the stages that read scans, not ground's
    masks: ground itself, infer); one unit per sequence when ``chunk_scans`` is 0."""
    units: list[str] = []
    for seq_id in ctx.dataset.sequence_ids:
        units += sequence_units(seq_id, len(ctx.dataset.sequence(seq_id).scan_ids), chunk_scans)
    return units


def chunk_range(unit: str, n_scans: int, chunk_scans: int) -> tuple[int, int, dict]:
    """[start, end) of a unit in its sequence's ``n_scans`` kept scans, and the attrs that say which
    chunk it is (``{"chunk": {"index", "of", "start"}}``; empty for a whole-sequence unit)."""
    _, k = parse_unit(unit)
    if k is None:
        return 0, n_scans, {}
    bounds = chunk_bounds(n_scans, chunk_scans)
    if k >= len(bounds):
        raise ValueError(f"unit {unit}: a sequence of {n_scans} scans has {len(bounds)} chunks")
    start, end = bounds[k]
    return start, end, {"chunk": {"index": k, "of": len(bounds), "start": start}}


def units_on_disk(unit_dir: Callable[[str], Path], seq_id: str, group: str) -> list[str]:
    """The units that hold a sequence, in scan order, read from disk: the sequence's own unit, or its
    chunks (the first chunk's zarr ``group`` says in its ``chunk`` attrs how many there are)."""
    first = unit_dir(chunk_unit(seq_id, 0)) / group
    if (unit_dir(seq_id) / group).exists() or not first.exists():
        return [seq_id]
    return [chunk_unit(seq_id, k) for k in range(int(RaggedGroup(first).attrs["chunk"]["of"]))]


class ChunkedReader(Reader):
    """A reader of a stage whose units are whole sequences or their chunks: ``UNIT_FILE`` is the group
    every unit writes (its chunk attrs say how many chunks there are)."""

    UNIT_FILE: ClassVar[str]

    def units_of(self, seq_id: str) -> list[str]:
        """The units that hold a sequence, in scan order (read from disk)."""
        return units_on_disk(self.unit_dir, seq_id, self.UNIT_FILE)

    def has_unit(self, unit: str) -> bool:
        """A unit is done; a sequence is done when its unit or every one of its chunks is."""
        if parse_unit(unit)[1] is not None:
            return super().has_unit(unit)
        return all(self.artifact.is_unit_done(u) for u in self.units_of(unit))


def ragged_sequence(paths: list[Path], concat_attrs: tuple[str, ...] = ("scans",)) -> RaggedGroup | RaggedParts:
    """One sequence's ragged group from its units' groups in order (one group: itself)."""
    return RaggedGroup(paths[0]) if len(paths) == 1 else RaggedParts(paths, concat_attrs=concat_attrs)


def size_histogram(values: np.ndarray, edges: tuple) -> dict[str, list]:
    """Counts per bin [e_i, e_i+1) (last bin open), as columns for inspect's tables."""
    bounds = list(edges) + [np.inf]
    labels = [
        (f"{int(a)}" if b - 1 == a else f"{int(a)}–{int(b) - 1}") if np.isfinite(b) else f"≥ {int(a)}"
        for a, b in zip(bounds[:-1], bounds[1:])
    ]
    counts = [int(((values >= a) & (values < b)).sum()) for a, b in zip(bounds[:-1], bounds[1:])]
    if len(values) and values.min() < edges[0]:
        labels.insert(0, f"< {int(edges[0])}")
        counts.insert(0, int((values < edges[0]).sum()))
    return {"bin": labels, "count": counts}


# -- memory ----------------------------------------------------------------------------------------
_NO_LIMIT = 1 << 60  # cgroup v1 writes "no limit" as a number near 2⁶³


def _read_int(path: str | Path, pattern: str | None = None) -> int | None:
    """An integer from a /proc or /sys file (the first match of ``pattern``'s group), None if absent."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        text = Path(path).read_text()
        return int(re.search(pattern, text).group(1) if pattern else text.strip())
    return None


def _cgroup_room() -> int | None:
    """Bytes the cgroup (SLURM's --mem, a container's limit) still allows, v2 or v1."""
    for limit, usage in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        lim, used = _read_int(limit), _read_int(usage)
        if lim is not None and used is not None and lim < _NO_LIMIT:
            return max(lim - used, 0)
    return None


def _address_space_room() -> int | None:
    """Bytes ``ulimit -v`` (RLIMIT_AS) still lets this process map."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    mapped = _read_int("/proc/self/status", r"VmSize:\s+(\d+) kB")
    if soft == resource.RLIM_INFINITY or mapped is None:
        return None
    return max(soft - 1024 * mapped, 0)


def free_memory() -> int | None:
    """Bytes this process can still allocate: the least of the machine's available memory, the cgroup's
    room and the address-space limit's; None where none is known (not Linux)."""
    available = _read_int("/proc/meminfo", r"MemAvailable:\s+(\d+) kB")
    rooms = [1024 * available if available is not None else None, _cgroup_room(), _address_space_room()]
    known = [r for r in rooms if r is not None]
    return min(known) if known else None


def gigabytes(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


def refuse_unless_it_fits(need: int, what: str, advice: str) -> None:
    """ConfigError (one line: ``what`` need ≈ X GB and Y GB is free: ``advice``) when ``need`` bytes exceed
    the memory free, before the allocation would end the run with a MemoryError or the OOM killer."""
    free = free_memory()
    if free is not None and need > free:
        raise ConfigError(f"{what} need ≈ {gigabytes(need)} of memory and {gigabytes(free)} is free: {advice}")
