"""Per-scan label files other tools read: ``DIR/<sequence>/<scan>.seg`` or SemanticKITTI ``.label``."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

FORMATS = ("seg", "label")


def encode(values: np.ndarray, fmt: str) -> bytes:
    """``seg``: raw little-endian int32, one per point. ``label``: uint32 with the value in the high 16
    bits (SemanticKITTI instance field); values ≤ 0 (ground, noise) become 0, "no instance"."""
    values = np.asarray(values)
    if fmt == "seg":
        return values.astype("<i4", copy=False).tobytes()
    if fmt == "label":
        v = np.where(values > 0, values, 0).astype(np.int64)
        if v.max(initial=0) > 0xFFFF:
            raise ValueError(f"value {int(v.max())} does not fit the 16-bit instance field of a .label file")
        return (v.astype("<u4") << np.uint32(16)).tobytes()
    raise ValueError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")


def export_scans(items: Iterable[tuple[str, str, np.ndarray]], out: Path, fmt: str) -> int:
    """Write every ``(sequence, scan, values)``; returns the number of files written."""
    n = 0
    for seq, scan, values in items:
        d = out / seq
        d.mkdir(parents=True, exist_ok=True)
        final = d / f"{scan}.{fmt}"
        tmp = d / f".{scan}.{fmt}.tmp"
        tmp.write_bytes(encode(values, fmt))
        os.replace(tmp, final)
        n += 1
    return n


def read_seg(path: Path) -> np.ndarray:
    """(N,) int32 values of a ``.seg`` file."""
    return np.fromfile(path, dtype="<i4")
