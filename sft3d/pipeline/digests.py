"""Content digests of the files a unit wrote: recorded in its unit record at commit, re-checked by
``verify`` (every byte) and by ``status`` (existence and sizes only, a few stat calls per unit).

A record is ``{relative path: {"size": bytes, "blake2b": 32 hex digits}}`` over every file under the
unit's directory except the unit record itself (written after the digests).
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

ALGORITHM = "blake2b"
DIGEST_BYTES = 16
BLOCK = 1 << 20


def file_digest(path: Path, algorithm: str = ALGORITHM) -> str:
    """A file's digest, read in 1 MiB blocks (hex): blake2b-128 (the store's), or any ``hashlib``
    algorithm by name (e.g. ``sha256``, what model folders record)."""
    h = hashlib.blake2b(digest_size=DIGEST_BYTES) if algorithm == ALGORITHM else hashlib.new(algorithm)
    with open(path, "rb") as f:
        while block := f.read(BLOCK):
            h.update(block)
    return h.hexdigest()


def _files(root: Path, skip: frozenset[str]) -> list[str]:
    out = []
    for dirpath, _dirs, names in os.walk(root):
        rel = os.path.relpath(dirpath, root)
        for name in names:
            p = name if rel == "." else f"{rel}/{name}".replace(os.sep, "/")
            if p not in skip:
                out.append(p)
    return sorted(out)


def digest_files(root: Path, skip: tuple[str, ...] = ()) -> dict[str, dict]:
    """``{path: {"size", "blake2b"}}`` of every file under ``root`` (paths relative, '/'-separated)."""
    return {
        p: {"size": (root / p).stat().st_size, ALGORITHM: file_digest(root / p)} for p in _files(root, frozenset(skip))
    }


def _in_linked_folder(root: Path, rel: str, linked: dict[str, bool]) -> bool:
    """Whether a folder between ``root`` and the file ``rel`` is a symbolic link (each folder looked
    at once per call: a unit's Zarr chunks share a few folders)."""
    folder = rel.rpartition("/")[0]
    if not folder:
        return False
    if folder not in linked:
        linked[folder] = os.path.islink(root / folder) or _in_linked_folder(root, folder, linked)
    return linked[folder]


def _plain_relpath(rel: object) -> bool:
    """A recorded file must be a relative path below its unit: no ``..``, no absolute path."""
    if not isinstance(rel, str) or not rel or rel.startswith("/"):
        return False
    return all(part not in ("", ".", "..") for part in rel.split("/"))


def check_files(root: Path, files: dict[str, dict], full: bool) -> list[str]:
    """Problems of the recorded ``files`` under ``root``, one short phrase each (empty: intact).

    ``full=False`` checks existence and sizes; ``full=True`` also every byte against the digests."""
    problems = []
    linked: dict[str, bool] = {}  # folder (relative) → whether it or a folder above it is a link
    for rel, want in sorted(files.items()):
        if not _plain_relpath(rel) or not isinstance(want, dict):
            problems.append(f"{rel!r} is recorded, which is no file of the unit (not a plain relative path)")
            continue
        p = root / rel
        try:
            st = os.lstat(p)  # one call: the size, and whether the file itself is a link
        except OSError:
            problems.append(f"{rel} is missing")
            continue
        if stat.S_ISLNK(st.st_mode) or _in_linked_folder(root, rel, linked):
            problems.append(f"{rel} is a symbolic link or lies in one, which the store never writes")
            continue
        size = st.st_size
        if size != want["size"]:
            problems.append(f"{rel} has {size} bytes, {want['size']} were written")
        elif full and file_digest(p) != want[ALGORITHM]:
            problems.append(f"{rel} differs from what was written ({ALGORITHM} mismatch)")
    return problems
