"""File-system moves that never leave a root: the store writes and deletes only inside its own
resolved root, exports only under ``--out``, and neither follows a symbolic link it did not make.

sft3d itself never creates a symbolic link inside a store or an export folder, so a link found there
was put there by someone else (a copied store, a shared cluster folder, an attacker): every write,
lock and delete checks the path's components below the root with ``lstat`` first and refuses with one
line naming the link. Files are created with ``O_NOFOLLOW`` (and temporaries with ``O_EXCL``), so a
link that appears between the check and the open is refused by the kernel too.

Names that become path components (sequences, scans, units, files recorded in a unit) come from
folders, manifests and Zarr attributes that anyone can edit: ``check_name`` admits
``[A-Za-z0-9_.-]+`` not starting with ``.`` or ``-`` — never ``..``, ``/`` or an option-like name.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
import uuid
from pathlib import Path

from ..errors import PipelineError

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
NAME_RULE = "letters, digits, '_', '.' and '-', not starting with '.' or '-'"


class UnsafePathError(PipelineError):
    """A path the store or an export would follow out of its root, or a name that is not one."""


def is_name(name: object) -> bool:
    """Whether ``name`` is usable as one path component (see the module docstring)."""
    return isinstance(name, str) and bool(_NAME.match(name)) and ".." not in name


def check_name(name: object, what: str, where: str | Path = "") -> str:
    """``name`` itself when it is a plain path component; else one line naming where it came from."""
    if not is_name(name):
        place = f"{where}: " if where else ""
        raise UnsafePathError(f"{place}{what} {name!r} is not a usable name ({NAME_RULE})")
    return str(name)


def check_relpath(rel: object, what: str, where: str | Path = "") -> str:
    """A '/'-separated relative path of plain names (e.g. ``samples/LIDAR_TOP``); else one line."""
    if not isinstance(rel, str) or not rel or not all(is_name(part) for part in rel.split("/")):
        raise UnsafePathError(f"{where}: {what} {rel!r} is not a relative path of plain names ({NAME_RULE})")
    return rel


def _first_link(root: Path, path: Path) -> Path | None:
    """The first component of ``path`` below ``root`` that is a symbolic link (None: none is)."""
    try:
        rel = path.relative_to(root)
    except ValueError:
        return path  # not below root at all: treated as a link out of it
    cur = root
    for part in rel.parts:
        cur = cur / part
        try:
            if stat.S_ISLNK(os.lstat(cur).st_mode):
                return cur
        except FileNotFoundError:
            return None  # what does not exist yet cannot be a link; the rest is created by us
    return None


def check_inside(root: Path, path: Path, action: str) -> Path:
    """``path`` when neither it nor any folder between ``root`` and it is a symbolic link and it lies
    under ``root``; else an UnsafePathError naming the link and what was refused."""
    root, path = Path(root), Path(path)
    if not path.is_absolute():
        path = root / path
    link = _first_link(root, path)
    if link is not None:
        if link == path and not _below(root, path):
            raise UnsafePathError(f"{path}: outside {root}; refusing to {action} there")
        target = os.readlink(link) if link.is_symlink() else "?"
        raise UnsafePathError(
            f"{link}: a symbolic link (to {target}), which sft3d never makes; refusing to {action} through it "
            "— remove the link or replace it with the folder it points to"
        )
    return path


def _below(root: Path, path: Path) -> bool:
    try:
        path.relative_to(root)
        return True
    except ValueError:
        return False


def mkdirs(root: Path, path: Path) -> Path:
    """``mkdir -p path`` inside ``root``, refusing any symbolic link on the way (checked after the
    creation too: a link swapped in meanwhile is found before anything is written into it)."""
    check_inside(root, path, "create a folder")
    path.mkdir(parents=True, exist_ok=True)
    return check_inside(root, path, "create a folder")


def open_nofollow(root: Path, path: Path, flags: int, mode: int = 0o644) -> int:
    """``os.open`` of a file inside ``root`` that refuses a symbolic link in the last component
    (``O_NOFOLLOW``: ELOOP) or in a folder on the way (checked first)."""
    check_inside(root, path, "open a file")
    try:
        return os.open(path, flags | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), mode)
    except OSError as e:
        if e.errno == 40:  # ELOOP: the last component is a link
            raise UnsafePathError(
                f"{path}: a symbolic link, which sft3d never makes; refusing to open it — remove it"
            ) from None
        raise


def write_exclusive(root: Path, path: Path, data: bytes) -> None:
    """Write a new file that must not exist yet (``O_CREAT | O_EXCL | O_NOFOLLOW``): a temporary that
    someone made in advance, link or not, is refused rather than written through. A failed write (a
    full disk) removes what it began."""
    fd = open_nofollow(root, path, os.O_WRONLY | os.O_CREAT | os.O_EXCL)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(path)
        raise
    os.close(fd)


def replace_atomically(root: Path, path: Path, data: bytes, fsync: bool = False) -> None:
    """Write ``path`` inside ``root`` as a whole: into a fresh sibling temporary (random name, created
    exclusively), optionally fsynced, renamed over ``path`` — a link at ``path`` is replaced, its target
    untouched, and a failed write leaves no temporary behind."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp")
    write_exclusive(root, tmp, data)
    try:
        if fsync:
            fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def remove_tree(root: Path, path: Path) -> bool:
    """Remove the folder ``path`` inside ``root`` (never through a link: ``shutil.rmtree`` unlinks
    links inside it without following them). True when it is gone now, False when it stays (in
    part or whole: e.g. a file without write permission)."""
    check_inside(root, path, "remove")
    if not path.exists():
        return True
    shutil.rmtree(path, ignore_errors=True)
    return not os.path.lexists(path)
