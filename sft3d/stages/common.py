"""Helpers the LiDAR stages share: reading the ground artifact, window units, transforms, and the
memory check before a big allocation."""

from __future__ import annotations

import contextlib
import re
import resource
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..io.ragged import RaggedGroup
from ..ops.frames import to_frame  # noqa: F401  (re-exported for the stages)
from ..ops.windows import window_bounds
from ..pipeline.stage import StageContext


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
