"""What a unit read from outside the store, so that an edited input makes that unit stale.

While a unit runs, every file a dataset adapter reads is noted (``note_read``, called by the adapters'
base classes); at commit the unit's record gets each such file's size, times and content digest
(``inputs``). ``status`` and ``run`` compare the record with the file system, as DVC does: a file
whose size and times are unchanged is taken as unchanged; one whose times changed alone (a dataset
copied to another disk, a ``touch``) is hashed again, and when its content is the same the record is
updated instead of the unit recomputed; any other difference makes the unit stale, with the file and
what changed as the cause. ``verify --inputs`` hashes every input whatever its times.

Files are named by absolute path: the dataset's root is part of every fingerprint, so a dataset moved
elsewhere is another dataset anyway. Folders (sft3d's own synthetic sequences, already digested as
artifacts) are not recorded.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from pathlib import Path

from ..errors import PipelineError
from .digests import ALGORITHM, file_digest
from .store import write_json_atomic

_reads: ContextVar[set[str] | None] = ContextVar("sft3d_unit_reads", default=None)
SEEN = ".inputs-seen.json"


def note_read(path: str | Path) -> None:
    """Note that the running unit read ``path`` (nothing when no unit is being recorded)."""
    reads = _reads.get()
    if reads is not None:
        reads.add(os.path.abspath(path))


@contextmanager
def recording() -> Iterator[set[str]]:
    """Collect the files noted while the block runs (the paths, absolute)."""
    reads: set[str] = set()
    token = _reads.set(reads)
    try:
        yield reads
    finally:
        _reads.reset(token)


def _stat(path: str) -> os.stat_result | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return None if stat.S_ISDIR(st.st_mode) else st


class SeenDigests:
    """Digests of input files as last hashed, with the size and times they had then: a file whose
    size and times are still those is not hashed again (by this process, or by any run on the store,
    through ``<store>/.inputs-seen.json``). Losing an entry (two runs saving at once) costs one hash."""

    def __init__(self, store_root: Path | None = None):
        self.path = Path(store_root) / SEEN if store_root is not None else None
        self.entries: dict[str, dict] = self._load()
        self.dirty = False

    def _load(self) -> dict[str, dict]:
        if self.path is None:
            return {}
        try:
            with open(self.path, encoding="utf-8") as f:
                doc = json.load(f)
        except (OSError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def describe(self, path: str) -> dict | None:
        """``{"size", "mtime_ns", "ctime_ns", "blake2b"}`` of a file now (None: missing, a folder)."""
        st = _stat(path)
        if st is None:
            return None
        now = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns}
        seen = self.entries.get(path)
        if isinstance(seen, dict) and all(seen.get(k) == v for k, v in now.items()) and ALGORITHM in seen:
            return {**now, ALGORITHM: seen[ALGORITHM]}
        entry = {**now, ALGORITHM: file_digest(Path(path))}
        self.entries[path] = entry
        self.dirty = True
        return dict(entry)

    def save(self) -> None:
        """Best effort (a read-only store keeps no record: files are hashed again next time)."""
        if self.path is None or not self.dirty:
            return
        try:
            write_json_atomic(self.path, self.entries)
            self.dirty = False
        except (OSError, PipelineError):
            pass


_process_seen = SeenDigests()  # per process: ground then aggregate read the same scans


def digest_inputs(paths: Iterable[str], seen: SeenDigests | None = None) -> dict[str, dict]:
    """The record of the files a unit read: path → ``describe(path)``, for those that are files."""
    seen = seen or _process_seen
    out = {}
    for p in sorted(set(paths)):
        d = seen.describe(p)
        if d is not None:
            out[p] = d
    return out


@dataclass(frozen=True)
class InputChange:
    """A recorded input that is not what the unit read: ``what`` says how (one short phrase)."""

    path: str
    what: str

    def line(self) -> str:
        return f"input {self.path} {self.what}"


def check_inputs(recorded: object, seen: SeenDigests, rehash: bool = False) -> list[InputChange]:
    """How a unit's recorded inputs differ from the files now (empty: they are what it read). A file
    whose times alone changed is hashed again and, its content the same, is not a change (``seen``
    then remembers its new times). ``rehash``: hash every file, whatever its times."""
    changes: list[InputChange] = []
    for path, want in sorted(recorded.items()) if isinstance(recorded, dict) else ():
        if not isinstance(want, dict):
            continue
        st = _stat(path)
        if st is None:
            changes.append(InputChange(path, "is missing"))
            continue
        if st.st_size != want.get("size"):
            changes.append(InputChange(path, f"has {st.st_size} bytes, {want.get('size')} were read"))
            continue
        if (st.st_mtime_ns, st.st_ctime_ns) == (want.get("mtime_ns"), want.get("ctime_ns")) and not rehash:
            continue  # as it was read (DVC's rule: size and times unchanged is content unchanged)
        if rehash:
            seen.entries.pop(path, None)
        now = seen.describe(path)
        if now is None:
            changes.append(InputChange(path, "is missing"))
        elif now[ALGORITHM] != want.get(ALGORITHM):
            changes.append(InputChange(path, f"was edited ({ALGORITHM} differs from what was read)"))
    return changes
