"""Per-scan label files other tools read: ``DIR/<sequence>/<scan>.seg`` or SemanticKITTI ``.label``."""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable, Iterable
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


# nuScenes: UNIT's reader finds a file under its segments folder by the sweep's own folder (these two)
NUSCENES_FOLDERS = ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP")


def unit_place(adapter: str, seq: str, scan: str, scan_file: Path | None = None) -> tuple[str, str]:
    """``(folder, stem)`` of a scan's files in UNIT's layouts, relative to the segments folder (or to
    a prediction folder ``assets/<experiment>``): segments are ``<folder>/<stem>_<w>.seg``, UNIT's
    predictions ``<folder>/<stem>.seg``. SemanticKITTI ``(<seq>, <scan>)``; PandaSet
    ``(<scene>/lidar, <NN>)``; nuScenes, from the sweep file ``scan_file``:
    ``({samples|sweeps}/LIDAR_TOP, <file name less .bin>)``."""
    if adapter == "semantickitti":
        return seq, scan
    if adapter == "pandaset":
        return f"{seq}/lidar", scan
    if adapter == "nuscenes":
        f = Path(str(scan_file))
        folder = f"{f.parent.parent.name}/{f.parent.name}"
        if scan_file is None or folder not in NUSCENES_FOLDERS or not f.name.endswith(".bin"):
            raise PipelineError(
                f"{f}: UNIT's nuScenes reader expects sweep files named *.bin in {' or '.join(NUSCENES_FOLDERS)}"
            )
        return folder, f.name[: -len(".bin")]
    raise PipelineError(f"UNIT's layouts: no {adapter} layout (datasets: semantickitti, nuscenes, pandaset)")


def _is_seg(name: str) -> bool:
    return name.endswith(".seg")


def check_unit_out(
    out: Path,
    folders: Iterable[str],
    force: bool = False,
    words: Iterable[str] = UNIT_PATH_WORDS,
    replaceable: Callable[[str], bool] = _is_seg,
    what: str = ".seg files",
) -> None:
    """Refuse (one line, nothing written) an export folder UNIT's reader would misread: a path holding
    one of ``words`` (SemanticKITTI's reader edits them), or a folder of the export (``"00"``,
    ``"samples/LIDAR_TOP"``) that already holds files (unless ``force`` and ``replaceable`` admits
    every name in it — by default ``.seg`` files, ``what`` in the message — which the export then
    replaces as a whole)."""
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
        foreign = [n for n in held if not replaceable(n)]
        if held and (not force or foreign):
            why = f"pass --force to replace its {what}" if not force else f"{foreign[0]!r} is not one of its {what}"
            raise PipelineError(
                f"{d}: holds {len(held)} file(s) already and UNIT's reader needs exactly one file per scan in it; "
                f"choose another --out or remove the folder ({why})"
            )


def check_no_other_folders(out: Path, parent: str, names: list[str]) -> None:
    """Refuse (one line) a folder ``out/<parent>`` holding anything but ``names``: UNIT's sequence lists
    would read a sequence left there by someone else (or an earlier, larger export) with this one."""
    d = check_inside(Path(out).resolve(), Path(out).resolve() / check_relpath(parent, "folder", out), "write a file")
    if not d.is_dir():
        return
    other = sorted(p.name for p in d.iterdir() if p.name not in names)
    if other:
        span = f"{names[0]}–{names[-1]}" if len(names) > 1 else names[0]
        raise PipelineError(
            f"{d / other[0]}: not one of this export's {len(names)} sequence(s) ({span}), and UNIT's sequence lists "
            "would read it with them; remove it or choose another --out"
        )


def write_unit_tree(items: Iterable[tuple[str, str, np.ndarray]], out: Path) -> int:
    """Write every ``(folder, name, values)`` as ``out/<folder>/<name>`` (``encode_unit``; ``folder`` a
    relative path of plain names, e.g. ``00`` or ``samples/LIDAR_TOP``); returns the number of files.
    See ``write_folders_aside``: each folder is renamed into place once all were written."""
    return write_folders_aside(out, ((folder, name, encode_unit(values)) for folder, name, values in items))


def write_folders_aside(
    out: Path, items: Iterable[tuple[str, str, bytes]], unit_of: Callable[[str], str] | None = None
) -> int:
    """Write every ``(folder, name, data)`` as ``out/<folder>/<name>``; returns the number of files.
    ``unit_of(folder)`` names the folder renamed into place as a whole (default: ``folder`` itself;
    e.g. ``sequences/00`` for ``sequences/00/velodyne``). Everything goes first into a fresh temporary
    folder of ``out``'s own (exclusive files, no link followed), and each unit is renamed into place
    only once all were written: a failure leaves ``out`` as it was, and a folder of the export never
    holds a temporary. A unit already there (``check_unit_out`` admitted it) is replaced whole."""
    out = Path(out).resolve()
    made_out = not out.exists()
    mkdirs(out, out)
    tmp = mkdirs(out, out / f".sft3d-unit-{uuid.uuid4().hex[:12]}.tmp")
    n, folders, units = 0, set(), []
    try:
        for folder, name, data in items:
            d = tmp / check_relpath(folder, "folder", out)
            if folder not in folders:
                unit = check_relpath(unit_of(folder) if unit_of else folder, "folder", out)
                if folder != unit and not folder.startswith(unit + "/"):
                    raise ValueError(f"{folder!r} is not inside the unit folder {unit!r}")
                if unit not in units:
                    units.append(unit)
                mkdirs(out, d)
                folders.add(folder)
            write_exclusive(out, d / check_name(name, "file name", d), data)
            n += 1
        for i, unit in enumerate(units):
            dest = check_inside(out, out / unit, "write a folder")
            mkdirs(out, dest.parent)
            if dest.is_dir() and any(dest.iterdir()):
                os.rename(dest, tmp / f".old-{i}")  # no folder of the export starts with "."
            os.rename(tmp / unit, dest)  # onto nothing or an empty folder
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
