"""Ragged per-scan arrays in Zarr v3: each array is the concatenation over scans, with an int64
``offsets`` array (n_scans + 1) so that scan ``i`` is rows ``offsets[i]:offsets[i+1]``.

One group per sequence (or window), written whole by one worker (appending scan by scan is ~5× slower).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

# Rows per chunk: ~1 M rows keeps chunks at a few MB and lets a reader fetch one scan cheaply.
CHUNK_ROWS = 1 << 20


def offsets_from_counts(counts: list[int] | np.ndarray) -> np.ndarray:
    """(S + 1,) int64 offsets from per-scan row counts."""
    off = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(np.asarray(counts, dtype=np.int64), out=off[1:])
    return off


def write_ragged(path: Path, arrays: dict[str, np.ndarray], offsets: np.ndarray, attrs: dict[str, Any]) -> None:
    """Write a group with ``offsets`` and the given row-aligned arrays (all with ``offsets[-1]`` rows)."""
    n = int(offsets[-1])
    group = zarr.open_group(str(path), mode="w", zarr_format=3)
    group.attrs.update(attrs)
    _write_array(group, "offsets", np.asarray(offsets, dtype=np.int64))
    for name, arr in arrays.items():
        arr = np.ascontiguousarray(arr)
        if arr.shape[0] != n:
            raise ValueError(f"array {name!r} has {arr.shape[0]} rows, offsets say {n}")
        _write_array(group, name, arr)


def _write_array(group: zarr.Group, name: str, arr: np.ndarray) -> None:
    # Explicit chunks: zarr's "auto" splits an (N, 4) array by column.
    chunks = (max(1, min(CHUNK_ROWS, arr.shape[0])),) + arr.shape[1:]
    z = group.create_array(name, shape=arr.shape, dtype=arr.dtype, chunks=chunks, compressors=ZstdCodec(level=3))
    if arr.size:
        z[...] = arr


class RaggedGroup:
    """Read side: ``group.scan("ground", i)`` or the whole concatenated array with ``group["ground"]``.

    An array is read whole on first use and kept: reading scan by scan through zarr decompresses a
    whole chunk per call (~10 ms), which dominated stages that visit every scan."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.group = zarr.open_group(str(path), mode="r", zarr_format=3)
        self.offsets = np.asarray(self.group["offsets"][...])
        self.attrs = dict(self.group.attrs)
        self._arrays: dict[str, np.ndarray] = {}

    @property
    def n_scans(self) -> int:
        return len(self.offsets) - 1

    def names(self) -> list[str]:
        return sorted(k for k in self.group.array_keys() if k != "offsets")

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            self._arrays[name] = np.asarray(self.group[name][...])
        return self._arrays[name]

    def scan(self, name: str, i: int) -> np.ndarray:
        return self[name][int(self.offsets[i]) : int(self.offsets[i + 1])]

    def split(self, name: str) -> list[np.ndarray]:
        """The whole array, split into one view per scan."""
        whole = self[name]
        return [whole[self.offsets[i] : self.offsets[i + 1]] for i in range(self.n_scans)]
