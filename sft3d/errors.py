"""Errors a user can cause, each rendered by the CLI as one line and an exit code (never a traceback)."""

from __future__ import annotations

import errno
from pathlib import Path

# An I/O failure (read-only store, full disk, file size limit, permissions) is the machine's answer,
# not a bug: one line naming the path and the cause, this exit code.
IO_EXIT_CODE = 4
_HINTS = {
    errno.EROFS: "the store is on a read-only file system: pass --store DIR on a writable one",
    errno.EACCES: "no permission: pass --store DIR where you may write",
    errno.ENOSPC: "the disk is full: free space (sft3d gc --dry-run lists what may go) or pass --store DIR",
    errno.EFBIG: "a file exceeds the file size limit (ulimit -f)",
    errno.EDQUOT: "the disk quota is exhausted: free space or pass --store DIR",
}
# the same failures while writing into a folder the user named (``--out``): that folder is to blame
_OUT_HINTS = {
    errno.EROFS: "--out is on a read-only file system: pass --out DIR on a writable one",
    errno.EACCES: "no permission: pass --out DIR where you may write",
    errno.ENOSPC: "the disk is full: free space or pass --out DIR on another disk",
    errno.EFBIG: _HINTS[errno.EFBIG],
    errno.EDQUOT: "the disk quota is exhausted: free space or pass --out DIR on another disk",
}


class Sft3dError(Exception):
    """Base class: the message is shown as is, the process exits with ``exit_code``."""

    exit_code = 1


class InputError(Sft3dError):
    """A problem with an input file: bad data, missing file, inconsistent sizes."""

    exit_code = 2

    def __init__(self, path: str | Path, problem: str):
        # args must be exactly the constructor arguments so the error pickles across processes.
        super().__init__(str(path), problem)
        self.path = str(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


class ConfigError(Sft3dError):
    """A problem with options, the config file or a ``--set`` override."""

    exit_code = 2


class PipelineError(Sft3dError):
    """The pipeline cannot do what was asked (e.g. commit a stage with missing units)."""

    exit_code = 1


class DamagedFileError(InputError):
    """A file of the artifact store that cannot be decoded (truncated, flipped, deleted): the message
    names the file, the cause and how to recompute just the damaged unit."""

    exit_code = 3


class Terminated(KeyboardInterrupt):
    """SIGTERM (``timeout``, SLURM's time limit, ``kill``): handled as Ctrl-C is — the running unit or
    training step is finished or discarded, a checkpoint saved, one line — and the exit code is 143."""


def raise_terminated(signum, frame) -> None:
    raise Terminated()


def os_error_line(err: OSError, hints: dict[int, str] | None = None, place: str | Path | None = None) -> str:
    """``PATH: cause[; what to do]`` for an I/O failure (the exception's own text when it names no
    path): the store's hints unless ``hints`` are given; ``place`` names where it happened when the
    exception names no file (a write on an open file, e.g. a full disk)."""
    cause = err.strerror or str(err)
    where = " → ".join(str(f) for f in (err.filename, err.filename2) if f is not None) or str(place or "")
    hint = (_HINTS if hints is None else hints).get(err.errno or 0)
    return (f"{where}: {cause}" if where else cause) + (f" ({hint})" if hint else "")


class OutputError(Sft3dError):
    """An I/O failure writing into a folder the user named (``--out``), not the store: one line naming
    the path, the cause and what to do about that folder; the exit code of an I/O failure."""

    exit_code = IO_EXIT_CODE


def output_error(err: OSError, out: str | Path) -> OutputError:
    """The one-line ``OutputError`` of an I/O failure while writing into ``out``."""
    return OutputError(os_error_line(err, _OUT_HINTS, out))
