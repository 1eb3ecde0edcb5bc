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

from .damage import damaged, reading

# Rows per chunk: ~1 M rows keeps chunks at a few MB and lets a reader fetch one scan cheaply.
CHUNK_ROWS = 1 << 20
# A streaming writer hands zarr this many chunks at once (a few MB buffered): one round trip to
# zarr's I/O thread per 8 chunks instead of per chunk, and zarr encodes them side by side (the
# ground stage's writes: 0.46 → 0.31 ms per 124k-point scan, measured between Patchwork++ calls).
FLUSH_CHUNKS = 8
# Every chunk is written, even one that holds only the fill value (zarr skips those by default and
# reads a missing chunk as the fill value, so a deleted chunk would read as zeros without a word):
# an array with this attribute that lacks a chunk is damaged. The zstd frames carry a checksum so a
# flipped byte fails to decode instead of decoding to other values.
ALL_CHUNKS = "all_chunks_written"
_ARRAY_CONFIG: Any = {"write_empty_chunks": True}


def _codec() -> ZstdCodec:
    return ZstdCodec(level=3, checksum=True)


def _create(group: zarr.Group, name: str, shape: tuple[int, ...], dtype: Any, chunks: tuple[int, ...]) -> zarr.Array:
    return group.create_array(
        name,
        shape=shape,
        dtype=dtype,
        chunks=chunks,
        compressors=_codec(),
        attributes={ALL_CHUNKS: True},
        config=_ARRAY_CONFIG,
    )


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
    z = _create(group, name, arr.shape, arr.dtype, chunks)
    if arr.size:
        z[...] = arr


class RaggedWriter:
    """Write a ragged group scan by scan without holding it all (a 4,541-scan sequence is 560 M
    points): rows are buffered and written in whole chunks (FLUSH_CHUNKS at a time), so zarr never
    reads a chunk back.

    With ``counts`` the scans' sizes are declared up front (and checked); with ``counts=None`` they are
    whatever ``add`` receives (offsets are written by ``close``). ``capacity``: rows a growing writer
    expects at most (e.g. the points of every scan, some of which may be skipped): the arrays are
    made that long at once and cut to the rows written by ``close``, so that writing a chunk does not
    also rewrite the array's metadata (which growing chunk by chunk costs: 0.1 ms per 124k-point scan).
    ``as_whole`` (growing only): the group's files are byte for byte those ``write_ragged`` writes for
    the same rows (chunks of ``min(CHUNK_ROWS, rows)``): the arrays are made at the first flush, or
    by ``close`` when every row fits one flush, so a stage that held a sequence's rows to write them
    whole can stream them instead and keep its output.
    """

    def __init__(
        self,
        path: Path,
        counts: list[int] | None,
        dtypes: dict[str, tuple[Any, tuple[int, ...]]],
        attrs: dict[str, Any],
        capacity: int = 0,
        as_whole: bool = False,
    ):
        if as_whole and (counts is not None or capacity):
            raise ValueError("as_whole is for a growing writer without a capacity")
        self.growing = counts is None
        self._dtypes = dtypes
        self.offsets = offsets_from_counts(counts) if counts is not None else None
        self._counts: list[int] = []
        n = int(self.offsets[-1]) if counts is not None else max(0, int(capacity))
        self.group = zarr.open_group(str(path), mode="w", zarr_format=3)
        self.group.attrs.update(attrs)
        if not self.growing:
            _write_array(self.group, "offsets", self.offsets)
        self.arrays: dict[str, zarr.Array] = {}
        if not as_whole:
            self._make_arrays(n, CHUNK_ROWS if self.growing else max(1, min(CHUNK_ROWS, n)))
        self._buf: dict[str, list[np.ndarray]] = {k: [] for k in dtypes}
        self._buf_rows = 0
        self._written = 0
        self._scan = 0

    def _make_arrays(self, n: int, chunk_rows: int) -> None:
        for name, (dtype, tail) in self._dtypes.items():
            self.arrays[name] = _create(self.group, name, (n,) + tuple(tail), dtype, (chunk_rows,) + tuple(tail))

    def add(self, **values: np.ndarray) -> None:
        """The next scan's rows, one array per name."""
        if self.growing:
            want = len(next(iter(values.values())))
            self._counts.append(want)
        else:
            want = int(self.offsets[self._scan + 1] - self.offsets[self._scan])
        for name, v in values.items():
            if len(v) != want:
                raise ValueError(f"scan {self._scan}: {name} has {len(v)} rows, expected {want}")
            self._buf[name].append(np.asarray(v))
        self._scan += 1
        self._buf_rows += want
        if self._buf_rows >= FLUSH_CHUNKS * CHUNK_ROWS:
            self._flush(final=False)

    def _flush(self, final: bool) -> None:
        if self._buf_rows == 0:
            return
        joined = {k: np.concatenate(v) for k, v in self._buf.items()}
        take = self._buf_rows if final else (self._buf_rows // CHUNK_ROWS) * CHUNK_ROWS
        end = self._written + take
        if not self.arrays:  # as_whole: a first flush before close holds ≥ CHUNK_ROWS rows
            self._make_arrays(end, max(1, min(CHUNK_ROWS, end)))
        for k, arr in joined.items():
            z = self.arrays[k]
            if take and end > z.shape[0]:  # growing past the capacity: longer by what comes
                z.resize((end,) + z.shape[1:])
            if take:
                z[self._written : end] = arr[:take]
            self._buf[k] = [arr[take:]]
        self._written += take
        self._buf_rows -= take

    def close(self) -> np.ndarray:
        """Write what is buffered; returns the offsets."""
        self._flush(final=True)
        if not self.arrays:  # as_whole and no rows at all
            self._make_arrays(0, 1)
        if self.growing:
            for z in self.arrays.values():
                if z.shape[0] != self._written:  # fewer rows than the capacity (e.g. skipped scans)
                    z.resize((self._written,) + z.shape[1:])
            self.offsets = offsets_from_counts(self._counts)
            _write_array(self.group, "offsets", self.offsets)
        elif self._scan != len(self.offsets) - 1:
            raise ValueError(f"{self._scan} scans written, {len(self.offsets) - 1} declared")
        return self.offsets


# arrays up to this many rows are read whole on first use; larger ones a chunk at a time
WHOLE_READ_ROWS = 8 * CHUNK_ROWS


class RaggedGroup:
    """Read side: ``group.scan("ground", i)`` or the whole concatenated array with ``group["ground"]``.

    Reading scan by scan straight through zarr decompresses a whole chunk per call (~10 ms), which
    dominated stages that visit every scan: arrays up to WHOLE_READ_ROWS are read whole once and
    kept, bigger ones are read chunk by chunk (the last two chunks kept)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._checked: dict[str, zarr.Array] = {}
        with reading(self.path):
            self.group = zarr.open_group(str(path), mode="r", zarr_format=3)
            self.attrs: dict[str, Any] = dict(self.group.attrs)
        with reading(self.path / "offsets"):
            self.offsets = np.asarray(self._array("offsets")[...])
        self._arrays: dict[str, np.ndarray] = {}
        self._chunks: dict[str, dict[int, np.ndarray]] = {}

    def _array(self, name: str) -> zarr.Array:
        """The zarr array ``name``, once checked to hold every chunk it was written with."""
        if name not in self._checked:
            with reading(self.path / name):
                arr = self.group[name]
                if not isinstance(arr, zarr.Array):
                    raise KeyError(name)
                if arr.attrs.get(ALL_CHUNKS) and arr.nchunks_initialized != arr.nchunks:
                    missing = arr.nchunks - arr.nchunks_initialized
                    raise damaged(self.path / name, f"{missing} of its {arr.nchunks} chunks are missing")
            self._checked[name] = arr
        return self._checked[name]

    @property
    def n_scans(self) -> int:
        return len(self.offsets) - 1

    def names(self) -> list[str]:
        return sorted(k for k in self.group.array_keys() if k != "offsets")

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            arr = self._array(name)
            with reading(self.path / name):
                self._arrays[name] = np.asarray(arr[...])
        return self._arrays[name]

    def scan(self, name: str, i: int) -> np.ndarray:
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        arr = self._array(name)
        if name in self._arrays or arr.shape[0] <= WHOLE_READ_ROWS:
            return self[name][a:b]
        size = arr.chunks[0]
        cache = self._chunks.setdefault(name, {})
        parts = []
        for k in range(a // size, (b - 1) // size + 1 if b > a else a // size + 1):
            if k not in cache:
                if len(cache) >= 2:
                    cache.pop(min(cache))
                with reading(self.path / name):
                    cache[k] = np.asarray(arr[k * size : min((k + 1) * size, arr.shape[0])])
            lo, hi = max(a, k * size) - k * size, min(b, (k + 1) * size) - k * size
            parts.append(cache[k][lo:hi])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def split(self, name: str) -> list[np.ndarray]:
        """The whole array, split into one view per scan."""
        whole = self[name]
        return [whole[self.offsets[i] : self.offsets[i + 1]] for i in range(self.n_scans)]


class RaggedParts:
    """Read side of one ragged sequence stored as consecutive groups (e.g. a sequence's chunks, each
    written by its own unit): the same reads as ``RaggedGroup`` with scan indices counted over the
    parts in order. Attributes are the first part's, with ``concat_attrs`` (lists) joined over every
    part. A part's arrays are read only when one of its scans is."""

    def __init__(self, paths: list[Path], concat_attrs: tuple[str, ...] = ()):
        if not paths:
            raise ValueError("RaggedParts needs at least one group")
        self.paths = [Path(p) for p in paths]
        self.path = self.paths[0].parent
        self.parts = [RaggedGroup(p) for p in self.paths]
        self.attrs: dict[str, Any] = dict(self.parts[0].attrs)
        for key in concat_attrs:
            self.attrs[key] = [v for part in self.parts for v in part.attrs.get(key, [])]
        counts = [part.n_scans for part in self.parts]
        self._first = offsets_from_counts(counts)  # first scan of each part, then the total
        rows = offsets_from_counts([int(part.offsets[-1]) for part in self.parts])
        shifted = [part.offsets[1:] + rows[k] for k, part in enumerate(self.parts)]
        self.offsets = np.concatenate([np.zeros(1, np.int64), *shifted]).astype(np.int64)

    @property
    def n_scans(self) -> int:
        return int(self._first[-1])

    def names(self) -> list[str]:
        return self.parts[0].names()

    def _locate(self, i: int) -> tuple[RaggedGroup, int]:
        if not 0 <= i < self.n_scans:
            raise IndexError(f"scan {i} of {self.n_scans}")
        k = int(np.searchsorted(self._first, i, side="right")) - 1
        return self.parts[k], i - int(self._first[k])

    def scan(self, name: str, i: int) -> np.ndarray:
        part, j = self._locate(i)
        return part.scan(name, j)

    def __getitem__(self, name: str) -> np.ndarray:
        return np.concatenate([part[name] for part in self.parts])

    def split(self, name: str) -> list[np.ndarray]:
        return [view for part in self.parts for view in part.split(name)]
