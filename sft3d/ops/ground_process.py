"""Patchwork++ in a child process, so that SIGTERM or Ctrl-C stops a run within milliseconds.

``estimateGround`` is C++ that holds the GIL until it returns: in the run's own process no signal
handler runs before it is done (``ground.num_iter`` at 10⁹ never returned). Here the calls run in one
long-lived child per process that runs units; the parent waits on a pipe, where a signal interrupts it
at once, and kills the child (SIGKILL) before the exception goes on: the unit is discarded as any
interrupted unit is. The child ignores SIGINT and SIGTERM (its parent stops it) and dies with the
thread that started it (``PR_SET_PDEATHSIG``, Linux), so a parent killed with ``kill -9`` leaves none.

Scans go through shared memory (a ``memfd``: points in, ground indices out; through the pipe where
its size is refused, e.g. under ``ulimit -f``) and a few bytes through the pipes: the stage is
≈ 0.3–0.5 ms per 124k-point scan slower than with Patchwork++ in its own process, ≈ 3 %
(docs/results/notes/benchmarks.md). The child runs the same ``ops.ground`` code on the same points: the
masks are the same bits. It is started with ``python -m sft3d.ops.ground_process`` and imports only
numpy, pypatchworkpp and ``sft3d.ops.ground`` (``sft3d.ops`` imports nothing): ≈ 0.1 s, once per
process that runs ground units.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import ctypes.util
import json
import mmap
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
from typing import Any

import numpy as np

from ..errors import PipelineError

# a request: command (1 byte), points, shared-memory size; a reply: status (1 byte), count (ground
# points, or the length of the message that follows)
_REQUEST = struct.Struct("<cqq")
_REPLY = struct.Struct("<cq")
_POINT_BYTES = 4 * 4 + 4  # (x, y, z, intensity) float32 in, one int32 ground index out
_MIN_CAPACITY = 1 << 18  # points the shared memory holds at first (grown ×2 as needed)
# glibc: serve Patchwork++'s per-scan buffers from the heap, as pipeline.executors does in every
# process that runs units (fresh mmaps made its calls 15–40 % slower)
_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(64 << 20), "MALLOC_TRIM_THRESHOLD_": str(128 << 20)}
PR_SET_PDEATHSIG = 1


def _read_exactly(fd: int, n: int) -> bytes:
    """``n`` bytes from ``fd``; EOFError when the other side closed it first."""
    chunks, got = [], 0
    while got < n:
        chunk = os.read(fd, n - got)
        if not chunk:
            raise EOFError
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _shared_file() -> int:
    """A file descriptor of anonymous memory both processes map (a temporary file where no memfd)."""
    if hasattr(os, "memfd_create"):
        return os.memfd_create("sft3d-ground")
    fd, path = tempfile.mkstemp(prefix="sft3d-ground-")
    os.unlink(path)
    return fd


class PatchworkProcess:
    """The parent's side: ``configure(settings)`` makes a fresh Patchwork++ object in the child,
    ``ground(points)`` is its (N,) bool mask of (N, 4) float32 points. Any exception during a call
    (a signal's included) kills the child first; the next ``configure`` starts another.

    Points go through shared memory while it can be sized; where it cannot (``ulimit -f`` limits a
    memfd's size too), through the pipe (a request's ``capacity`` 0 says so to the child)."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        self.pid = os.getpid()
        self.shm_fd = -1
        self.mm: mmap.mmap | None = None
        self.capacity = 0  # points the shared memory holds; 0: none, points go through the pipe

    # -- life cycle -------------------------------------------------------------------------------
    def _start(self) -> None:
        with contextlib.suppress(OSError):
            self.shm_fd = _shared_file()
            self._resize(_MIN_CAPACITY)
        reply_r, reply_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(os.getpid()), str(reply_w), str(self.shm_fd)],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,  # the C++ code prints to stdout
                pass_fds=(reply_w, self.shm_fd) if self.shm_fd >= 0 else (reply_w,),
                env={**os.environ, **_MALLOC_ENV},
                bufsize=0,
            )
        finally:
            os.close(reply_w)
        self.reply = reply_r
        self.requests = self.proc.stdin.fileno()

    def _resize(self, capacity: int) -> None:
        """Room for ``capacity`` points in the shared memory; where it cannot grow, none (the pipe)."""
        self._unmap()
        try:
            os.ftruncate(self.shm_fd, capacity * _POINT_BYTES)
            self.mm = mmap.mmap(self.shm_fd, capacity * _POINT_BYTES)
            self.capacity = capacity
        except OSError:
            self.capacity = 0

    def _unmap(self) -> None:
        with contextlib.suppress(BufferError):  # a view of it still alive: freed with the view
            if self.mm is not None:
                self.mm.close()
        self.mm, self.capacity = None, 0

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None and self.pid == os.getpid()

    def kill(self) -> None:
        """Stop the child now (SIGKILL: it may be inside the C++ code) and free what it held."""
        if self.proc is not None and self.pid == os.getpid():
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            self.proc.stdin.close()
            os.close(self.reply)
        self._unmap()
        if self.shm_fd >= 0:
            os.close(self.shm_fd)
        self.proc, self.shm_fd = None, -1

    def close(self) -> None:
        """Stop the child (at exit): it holds nothing of the run's."""
        self.kill()

    # -- calls ------------------------------------------------------------------------------------
    def _call(self, command: bytes, n: int, payload: bytes = b"", indices: bool = False) -> tuple[int, bytes]:
        """Send a request, wait for its reply: (count, the ground indices' bytes where ``indices``)."""
        if not self.alive():
            raise PipelineError("Patchwork++'s process is not running: configure it first")
        message, data = None, b""
        try:
            _write_all(self.requests, _REQUEST.pack(command, n, self.capacity) + payload)
            status, count = _REPLY.unpack(_read_exactly(self.reply, _REPLY.size))
            if status == b"E":
                message = _read_exactly(self.reply, count).decode()
            elif indices:
                data = _read_exactly(self.reply, 4 * count)
        except (EOFError, BrokenPipeError):
            code = self.proc.wait()
            self.kill()
            how = f"signal {-code}" if code < 0 else f"exit code {code}"
            raise PipelineError(f"Patchwork++'s process ended ({how}) in the middle of a call") from None
        except BaseException:  # a signal (Terminated, KeyboardInterrupt) or an error: the child goes
            self.kill()
            raise
        if message is not None:
            raise PipelineError(f"Patchwork++ failed: {message}")
        return count, data

    def configure(self, settings: dict[str, Any]) -> None:
        """A fresh Patchwork++ object in the child with ``settings`` (``pypatchworkpp.Parameters``'s
        names); starts the child first where there is none."""
        if not self.alive():
            self.kill()
            self._start()
        payload = json.dumps(settings).encode()
        self._call(b"C", len(payload), payload)

    def ground(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool ground mask of (N, 4) float32 sensor-frame points by the configured object."""
        n = len(points)
        if n > self.capacity and self.mm is not None:
            self._resize(max(n, 2 * self.capacity))
        mask = np.zeros(n, dtype=bool)
        if self.capacity:
            np.copyto(np.frombuffer(self.mm, np.float32, 4 * n).reshape(n, 4), points, casting="same_kind")
            count, _ = self._call(b"G", n)
            mask[np.frombuffer(self.mm, np.int32, count, offset=16 * self.capacity)] = True
        else:
            _, data = self._call(b"G", n, np.ascontiguousarray(points, dtype=np.float32).tobytes(), indices=True)
            mask[np.frombuffer(data, np.int32)] = True
        return mask


_process: PatchworkProcess | None = None
_lock = threading.Lock()


def shared_process() -> PatchworkProcess:
    """This process's child (one per process that runs units; a forked process gets its own)."""
    global _process
    with _lock:
        if _process is None or _process.pid != os.getpid():
            _process = PatchworkProcess()
            atexit.register(_process.close)
        return _process


# -- the child's side -------------------------------------------------------------------------------
def _die_with_parent(parent: int) -> None:
    """SIGKILL when the thread that started this process ends (Linux); gone already: exit."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: the child ends on EOF after its current scan
        pass
    if os.getppid() != parent:
        os._exit(0)


def _serve(requests: int, reply: int, shm_fd: int) -> None:
    """Answer the parent's requests until it closes the pipe."""
    from .ground import ground_indices, patchwork_from_settings

    pp, mm, capacity = None, None, 0
    while True:
        try:
            command, n, new_capacity = _REQUEST.unpack(_read_exactly(requests, _REQUEST.size))
        except EOFError:
            return
        if new_capacity and new_capacity != capacity:
            mm, capacity = mmap.mmap(shm_fd, new_capacity * _POINT_BYTES), new_capacity
        try:
            if command == b"C":
                pp, out = patchwork_from_settings(json.loads(_read_exactly(requests, n))), b""
                count = 0
            else:
                points = _read_exactly(requests, 16 * n) if not new_capacity else mm
                idx = ground_indices(pp, np.frombuffer(points, np.float32, 4 * n).reshape(n, 4))
                count, out = len(idx), b""
                if new_capacity:
                    np.frombuffer(mm, np.int32, count, offset=16 * capacity)[:] = idx
                else:
                    out = np.ascontiguousarray(idx, dtype=np.int32).tobytes()
        except Exception as err:  # every failure (bad_alloc included) goes back as one line
            message = f"{type(err).__name__}: {err}".encode()
            _write_all(reply, _REPLY.pack(b"E", len(message)) + message)
            continue
        _write_all(reply, _REPLY.pack(b"K", count) + out)


def main(argv: list[str]) -> None:
    parent, reply, shm_fd = (int(a) for a in argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _die_with_parent(parent)
    _serve(0, reply, shm_fd)


if __name__ == "__main__":
    main(sys.argv[1:])
