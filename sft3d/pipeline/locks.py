"""Per-unit advisory locks so that concurrent runs on one store never compute the same unit twice at once.

``flock`` locks vanish with the process that holds them, so a killed run never leaves a stale lock.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
from pathlib import Path

from .safefs import check_inside, mkdirs, open_nofollow


class _FlockFile:
    """A lock file held through ``flock`` by this process: open, try exclusive without waiting, release."""

    def __init__(self, path: Path, root: Path | None = None):
        """``root``: the store the lock file lives in; no link between it and the file is followed
        (a lock file made a link to a user's file would otherwise be truncated by its holder)."""
        self.path = path
        self.root = root if root is not None else path.parent
        self._fd: int | None = None

    def _open(self) -> int:
        mkdirs(self.root, self.path.parent)
        return open_nofollow(self.root, self.path, os.O_RDWR | os.O_CREAT)

    def _try_exclusive(self) -> int | None:
        """The open descriptor, locked exclusively; None (closed) when another process holds it."""
        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        return fd

    def is_held_elsewhere(self) -> bool:
        """Whether another process holds the lock now, found without creating or writing anything
        (a lock file that does not exist is held by nobody): what a dry run may ask."""
        try:
            fd = open_nofollow(self.root, self.path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        finally:
            os.close(fd)  # closing releases a lock taken through this descriptor
        return False

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None


class UnitLock(_FlockFile):
    """An exclusive lock on one unit of one artifact, held by this process."""

    def try_acquire(self) -> bool:
        """Take the lock without waiting; False when another process holds it."""
        fd = self._try_exclusive()
        if fd is None:
            return False
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
        self._fd = fd
        return True

    def holder(self) -> str:
        """Who holds the lock, as written by its holder ("pid 123 on host"), or "unknown"."""
        try:
            check_inside(self.root, self.path, "read a lock")
            info = json.loads(self.path.read_text() or "{}")
            return f"pid {info['pid']} on {info['host']}"
        except (OSError, ValueError, KeyError):
            return "unknown"


class UseLock(_FlockFile):
    """The "artifact in use" lock: runs hold it shared for as long as they read or write the artifact,
    gc takes it exclusively (without waiting) before removing the artifact, and skips it otherwise.

    The lock file lives outside the artifact (``<store>/.locks/``) and is never removed, so a run that
    waited for gc locks the same file that gc released."""

    def acquire_shared(self) -> None:
        """Wait (briefly: gc holds it only while removing one artifact) and hold it shared. On a store
        nobody may write (read-only, no permission) there is nothing gc could remove: not held."""
        try:
            fd = self._open()
        except OSError as e:
            if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
                return
            raise
        fcntl.flock(fd, fcntl.LOCK_SH)
        self._fd = fd

    def try_exclusive(self) -> bool:
        """Hold it exclusively when nobody uses the artifact; False (not held) otherwise."""
        self._fd = self._try_exclusive()
        return self._fd is not None
