"""Per-scan label files other tools read: ``DIR/<sequence>/<scan>.seg`` or SemanticKITTI ``.label``."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..errors import PipelineError
from ..pipeline.safefs import (
    check_inside,
    check_name,
    check_relpath,
    mkdirs,
    remove_tree,
    replace_atomically,
    write_exclusive,
)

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
    replace_atomically(out, path, data)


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


# -- UNIT's layout (valeoai/UNIT: ROOT/assets/segments_gridsample/<seq>/<scan>_<w>.seg) ----------------
UNIT_MAX_ID = int(np.iinfo(np.int16).max)  # its reader reads int16: 32,767 segments per window at most
# Words UNIT's reader edits in the path as a string (``dataset/sequences`` → ``assets/…``, ``velodyne`` → "")
UNIT_PATH_WORDS = ("sequences", "velodyne")


def encode_unit(values: np.ndarray) -> bytes:
    """Raw little-endian int16, one per point: −1 noise, 0 ground, 1..K segments (K ≤ 32,767)."""
    values = np.asarray(values)
    if len(values) and (values.min() < -1 or values.max() > UNIT_MAX_ID):
        raise ValueError(f"values {int(values.min())}..{int(values.max())} do not fit UNIT's int16 (−1..{UNIT_MAX_ID})")
    return values.astype("<i2").tobytes()


def unit_file_name(scan: str, w: int) -> str:
    return f"{scan}_{w}.seg"


def check_unit_out(
    out: Path, folders: Iterable[str], force: bool = False, words: Iterable[str] = UNIT_PATH_WORDS
) -> None:
    """Refuse (one line, nothing written) an export folder UNIT's reader would misread: a path holding
    one of ``words`` (SemanticKITTI's reader edits them), or a folder of the export (``"00"``,
    ``"samples/LIDAR_TOP"``) that already holds files (unless ``force`` and they are all ``.seg`` files,
    which the export then replaces as a whole)."""
    out = Path(out).resolve()
    for word in words:
        if word in str(out):
            raise PipelineError(
                f"{out}: holds the word {word!r}, which UNIT's reader replaces in its paths as a string; "
                "choose an --out whose path has neither 'sequences' nor 'velodyne'"
            )
    for folder in folders:
        d = check_inside(out, out / check_relpath(folder, "folder", out), "write a file")
        if not d.is_dir():
            continue
        held = sorted(p.name for p in d.iterdir())
        if held and (not force or any(not n.endswith(".seg") for n in held)):
            why = "pass --force to replace its .seg files" if not force else f"{held[0]!r} is not a .seg file"
            raise PipelineError(
                f"{d}: holds {len(held)} file(s) already and UNIT's reader needs exactly one file per scan in it; "
                f"choose another --out or remove the folder ({why})"
            )


def write_unit_tree(items: Iterable[tuple[str, str, np.ndarray]], out: Path) -> int:
    """Write every ``(folder, name, values)`` as ``out/<folder>/<name>`` (``encode_unit``; ``folder`` a
    relative path of plain names, e.g. ``00`` or ``samples/LIDAR_TOP``); returns the number of files.
    Everything goes first into a fresh temporary folder of ``out``'s own (exclusive files, no link
    followed), and each folder is renamed into place only once all were written: a failure leaves
    ``out`` as it was, and a folder of the export never holds a temporary. A folder already there
    (``check_unit_out`` admitted it) is replaced whole."""
    out = Path(out).resolve()
    made_out = not out.exists()
    mkdirs(out, out)
    tmp = mkdirs(out, out / f".sft3d-unit-{uuid.uuid4().hex[:12]}.tmp")
    n, folders = 0, []
    try:
        for folder, name, values in items:
            d = tmp / check_relpath(folder, "folder", out)
            if folder not in folders:
                mkdirs(out, d)
                folders.append(folder)
            write_exclusive(out, d / check_name(name, "file name", d), encode_unit(values))
            n += 1
        for i, folder in enumerate(folders):
            dest = check_inside(out, out / folder, "write a folder")
            mkdirs(out, dest.parent)
            if dest.is_dir() and any(dest.iterdir()):
                os.rename(dest, tmp / f".old-{i}")  # no folder of the export starts with "."
            os.rename(tmp / folder, dest)  # onto nothing or an empty folder
    except BaseException:
        remove_tree(out, tmp)
        if made_out:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    remove_tree(out, tmp)
    return n


def read_unit(path: Path) -> np.ndarray:
    """(N,) int16 values of a UNIT ``.seg`` file."""
    return np.fromfile(path, dtype="<i2")
