"""Per-scan label files other tools read: ``DIR/<sequence>/<scan>.seg`` or SemanticKITTI ``.label``."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..pipeline.safefs import check_inside, check_name, mkdirs, write_exclusive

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
    """Write every ``(sequence, scan, values)`` as ``out/<sequence>/<scan>.<fmt>``; returns the number
    of files written. Names come from artifacts anyone can edit: each must be a plain name, nothing is
    written through a link, and each file goes to a fresh temporary (created exclusively) renamed
    into place, so a prepared temporary or a link in the final name's place is never written through."""
    out = Path(out).resolve()
    n = 0
    for seq, scan, values in items:
        d = out / check_name(seq, "sequence name", out)
        name = f"{check_name(scan, 'scan name', d)}.{fmt}"
        mkdirs(out, d)
        write_file(out, d / name, encode(values, fmt))
        n += 1
    return n


def write_file(out: Path, path: Path, data: bytes) -> None:
    """Write ``path`` (inside the export folder ``out``) through a fresh temporary created exclusively
    and renamed into place: a link at the final name is replaced, its target left untouched."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    write_exclusive(out, tmp, data)
    os.replace(tmp, path)


def move_files_in(out: Path, src_dir: Path, dest_dir: Path) -> None:
    """Move every file of ``src_dir`` (a fresh folder of ours) into ``dest_dir`` inside ``out``, then
    remove ``src_dir``: files written by code that opens paths itself land without following links."""
    mkdirs(out, dest_dir)
    for f in sorted(src_dir.iterdir()):
        os.replace(f, check_inside(out, dest_dir / f.name, "write a file"))
    src_dir.rmdir()


def read_seg(path: Path) -> np.ndarray:
    """(N,) int32 values of a ``.seg`` file."""
    return np.fromfile(path, dtype="<i4")
