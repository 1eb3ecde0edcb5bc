"""The artifact store: ``<store>/<stage>/<fp[:12]>/`` directories with atomic units and a manifest.

Layout of one artifact::

    <store>/<stage>/<fp[:12]>/
        fingerprint.json      what the fingerprint was computed from (written first)
        <unit>/               one directory per finished unit, renamed into place whole
            unit.json         the unit's stats and timings
            ...               the stage's files (Zarr groups, Parquet tables)
        .tmp/                 units being written (never read)
        .locks/               per-unit lock files
        manifest.json         written last: the stage is complete exactly when it exists
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import DamagedFileError, PipelineError
from .digests import check_files, digest_files
from .fingerprint import canonical_json
from .locks import UnitLock, UseLock
from .safefs import UnsafePathError, check_inside, is_name, mkdirs, remove_tree, replace_atomically, write_exclusive

MANIFEST = "manifest.json"
FINGERPRINT = "fingerprint.json"
UNIT_RECORD = "unit.json"
TMP = ".tmp"
LOCKS = ".locks"
RESULTS_MARKER = ".results"
# Written when the store makes its first artifact or results folder: gc acts only inside a folder that
# carries it, so a mistyped --store (a dataset, a source checkout) is refused instead of emptied.
STORE_MARKER = ".sft3d-store"
# Written into every stage folder the store creates: what gc may look inside besides the stages the
# configuration declares.
STAGE_MARKER = ".sft3d-stage"
# Entries the engine itself creates inside an artifact directory before (or without) its fingerprint
# record: the temporary units, the unit locks and the units' working folders (``<unit>.work``).
ENGINE_LEFTOVERS = (TMP, LOCKS)
WORK_SUFFIX = ".work"
FP_DIGITS = 12


def check_unit_name(unit: object, where: str | Path = "") -> None:
    """Unit names are relative paths of plain components, e.g. ``00`` or ``00/w0003`` (names from a
    manifest or a stage's declaration: never ``..``, an absolute path or an empty part)."""
    parts = unit.split("/") if isinstance(unit, str) else []
    if not parts or not all(is_name(p) for p in parts):
        place = f"{where}: " if where else ""
        raise UnsafePathError(f"{place}invalid unit name {unit!r} (plain names joined by '/', e.g. 00/w0003)")


def write_json_atomic(path: Path, doc: Any) -> None:
    """Write JSON to a temporary sibling (created exclusively, never through a link), fsync, then
    rename over ``path`` (a link at ``path`` is replaced, never written through)."""
    data = (json.dumps(doc, indent=2, sort_keys=True) + "\n").encode("utf-8")
    replace_atomically(path.parent, path, data, fsync=True)


def read_json(path: Path) -> Any:
    """A JSON record of the store; one that does not decode is a DamagedFileError naming the fix."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise damaged(path, f"not valid JSON ({e})") from None


def damaged(path: str | Path, cause: str) -> DamagedFileError:
    """The one-line error for a file of the store that cannot be read, with how to recompute it."""
    hint = redo_hint(Path(path))
    return DamagedFileError(path, f"damaged: {cause}" + (f"; {hint}" if hint else ""))


def locate(path: Path) -> tuple[Path, str | None] | None:
    """The artifact directory holding ``path`` and the unit whose directory holds it (None when the
    path is outside every unit, e.g. the manifest), or None outside every artifact."""
    path = Path(path).absolute()
    unit_dir = None
    for d in (path, *path.parents):
        if unit_dir is None and d.is_dir() and (d / UNIT_RECORD).is_file():
            unit_dir = d
        if d.is_dir() and (d / FINGERPRINT).is_file():
            unit = "/".join(unit_dir.relative_to(d).parts) if unit_dir is not None else None
            return d, unit
    return None


def redo_hint(path: Path) -> str:
    """How to recompute what ``path`` belongs to: one unit, the manifest, or (unknown) verify first."""
    where = locate(path)
    if where is None:
        return ""
    art_dir, unit = where
    stage = art_dir.parent.name
    same = "with the same dataset options"
    if Path(path).absolute() == art_dir / MANIFEST:
        return f"rewrite it with `sft3d commit {stage}` {same}"
    if unit:
        return f"recompute it with `sft3d run {stage} --redo-unit {unit}` {same}"
    return f"find the damaged units with `sft3d verify {stage}` {same}"


def mark_store(root: Path) -> None:
    """Make ``root`` (and its marker) if it is not a store yet; a store is a folder with the marker."""
    marker = Path(root) / STORE_MARKER
    check_inside(root, marker, "mark the store")
    if not os.path.lexists(marker):
        Path(root).mkdir(parents=True, exist_ok=True)
        write_json_atomic(marker, {"sft3d_store": 1, "created": time.time()})


def is_store(root: Path) -> bool:
    marker = Path(root) / STORE_MARKER
    return marker.is_file() and not marker.is_symlink()


def mark_folder(root: Path, folder: Path, marker_name: str, text: str) -> None:
    """``folder`` (made inside ``root``, never through a link) with its marker file, created
    exclusively: a dangling link in the marker's place is refused, not followed."""
    mkdirs(root, folder)
    marker = folder / marker_name
    if not os.path.lexists(marker):
        try:
            write_exclusive(root, marker, text.encode())
        except FileExistsError:
            pass  # another run marked it meanwhile
    check_inside(root, marker, "mark a folder")


def mark_stage_dir(root: Path, stage_dir: Path) -> None:
    mark_folder(root, stage_dir, STAGE_MARKER, "a stage folder of an sft3d store\n")


def made_by_engine(d: Path) -> bool:
    """Whether a directory without a fingerprint record holds only what the engine puts into an
    artifact directory (temporary units, locks, working folders): left by a run stopped before its
    record was written, or by one whose artifact was removed under it. Anything else was not written
    by sft3d, and gc never removes it."""
    try:
        entries = list(d.iterdir())
    except OSError:
        return False
    return all(
        e.is_dir() and not e.is_symlink() and (e.name in ENGINE_LEFTOVERS or e.name.endswith(WORK_SUFFIX))
        for e in entries
    )


def dir_size(path: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


@dataclass(frozen=True)
class Artifact:
    """One stage output version on disk. Cheap to construct and to pickle (it is just paths)."""

    store_root: Path
    stage: str
    fp: str

    @property
    def path(self) -> Path:
        return self.store_root / self.stage / self.fp[:FP_DIGITS]

    @property
    def short(self) -> str:
        return self.fp[:FP_DIGITS]

    # --- state -------------------------------------------------------------------------------
    def exists(self) -> bool:
        return (self.path / FINGERPRINT).exists()

    def is_complete(self) -> bool:
        return (self.path / MANIFEST).exists()

    def manifest(self) -> dict | None:
        p = self.path / MANIFEST
        return read_json(p) if p.exists() else None

    def fingerprint_doc(self) -> dict | None:
        p = self.path / FINGERPRINT
        return read_json(p) if p.exists() else None

    def unit_dir(self, unit: str) -> Path:
        return self.path / unit

    def work_dir(self, unit: str) -> Path:
        """``<artifact>/<unit>.work/``, created on demand: a unit's working files (e.g. training
        checkpoints). Never renamed, never removed by resume or by gc while the artifact is current."""
        check_unit_name(unit)
        return mkdirs(self.store_root, self.path / f"{unit}{WORK_SUFFIX}")

    def remove_work_dir(self, unit: str) -> None:
        """Remove ``<unit>.work/`` (when the unit's inputs changed, its checkpoints are of other data)."""
        check_unit_name(unit)
        remove_tree(self.store_root, self.path / f"{unit}{WORK_SUFFIX}")

    def is_unit_done(self, unit: str) -> bool:
        return (self.unit_dir(unit) / UNIT_RECORD).exists()

    def unit_record(self, unit: str) -> dict:
        return read_json(self.unit_dir(unit) / UNIT_RECORD)

    def done_units(self, units: list[str]) -> list[str]:
        return [u for u in units if self.is_unit_done(u)]

    def unit_problems(self, unit: str, full: bool, record: dict | None = None) -> list[str]:
        """What is wrong with a finished unit's files (empty: intact, or written before digests were
        recorded). ``full`` re-reads every byte; otherwise existence and sizes only. ``record``: the
        unit's record as the manifest holds it (default: read its unit.json)."""
        try:
            record = record if record is not None else self.unit_record(unit)
        except FileNotFoundError:
            return [f"{UNIT_RECORD} is missing"]
        except DamagedFileError:
            return [f"{UNIT_RECORD} is not valid JSON"]
        if not self.is_unit_done(unit):
            return [f"{UNIT_RECORD} is missing"]
        if self.unit_dir(unit).is_symlink():
            return ["the unit's folder is a symbolic link, which the store never makes"]
        return check_files(self.unit_dir(unit), record.get("files", {}), full)

    def check_unit(self, unit: str) -> None:
        """Re-read every byte of a finished unit against its recorded digests: a DamagedFileError
        naming the first damaged file and how to recompute the unit. What a read that must not act on
        damaged bytes (a model's weights) pays: ≈ 2 ms per MB."""
        problems = self.unit_problems(unit, full=True)
        if problems:
            rel = problems[0].split(" ")[0]
            raise damaged(self.unit_dir(unit) / rel, problems[0].removeprefix(rel).strip())

    def remove_unit(self, unit: str) -> None:
        """Take a finished unit out (renamed aside first, so a reader never sees half of it); the
        stage is no longer complete. The caller holds the unit's lock."""
        check_unit_name(unit)
        final = check_inside(self.store_root, self.unit_dir(unit), "remove a unit")
        if final.exists():
            aside = self.path / TMP / f"{unit.replace('/', '__')}-removed-{uuid.uuid4().hex[:8]}"
            mkdirs(self.store_root, aside.parent)
            os.rename(final, aside)
            remove_tree(self.store_root, aside)
        check_inside(self.store_root, self.path / MANIFEST, "remove the manifest").unlink(missing_ok=True)

    def lock(self, unit: str) -> UnitLock:
        return UnitLock(self.path / LOCKS / (unit.replace("/", "__") + ".lock"), self.store_root)

    def use_lock(self) -> UseLock:
        """Held shared by every run that reads or writes this artifact; gc removes it only when it
        can hold it exclusively."""
        return use_lock(self.store_root, self.stage, self.short)

    def units_locked(self) -> list[str]:
        """Lock files of units that some process holds now (their units are being computed)."""
        lock_dir = check_inside(self.store_root, self.path / LOCKS, "read the locks")
        if not lock_dir.is_dir():
            return []
        return [f.name for f in sorted(lock_dir.glob("*.lock")) if UnitLock(f, self.store_root).is_held_elsewhere()]

    # --- writing -------------------------------------------------------------------------------
    def begin(self, doc: dict) -> None:
        """Create the artifact directory and record the fingerprint inputs (idempotent); the store and
        the stage folder get their markers on the way."""
        mark_store(self.store_root)
        mark_stage_dir(self.store_root, self.path.parent)
        mkdirs(self.store_root, self.path)
        existing = self.fingerprint_doc()
        if existing is None:
            write_json_atomic(self.path / FINGERPRINT, {"fingerprint": self.fp, "created": time.time(), "inputs": doc})
        elif existing.get("fingerprint") != self.fp:
            raise PipelineError(
                f"{self.path}: holds fingerprint {existing.get('fingerprint')}, expected {self.fp} "
                "(a 12-digit prefix collision; remove the directory)"
            )

    def new_tmp_dir(self, unit: str) -> Path:
        tmp = self.path / TMP / f"{unit.replace('/', '__')}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        mkdirs(self.store_root, tmp.parent)
        tmp.mkdir()  # new and ours: what the unit writes below it is never a link we follow
        return tmp

    def commit_unit(self, tmp: Path, unit: str, record: dict) -> bool:
        """Write the unit record into ``tmp`` and rename it into place.

        Returns False (and discards ``tmp``) when another run finished the same unit first; outputs
        are deterministic, so either copy is the same. The record gets a digest and the size of every
        file the unit wrote (``files``), which ``verify`` and ``status`` check later, and the seconds
        hashing took (``timing.digest_s``: what trusting the store costs this unit).
        """
        t0 = time.perf_counter()
        files = digest_files(tmp, skip=(UNIT_RECORD,))
        timing = {**record.get("timing", {}), "digest_s": round(time.perf_counter() - t0, 4)}
        record = {**record, "files": files, "timing": timing}
        write_json_atomic(tmp / UNIT_RECORD, record)
        final = self.unit_dir(unit)
        mkdirs(self.store_root, final.parent)
        if os.path.lexists(final):
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        try:
            # rename() onto an existing *empty* directory replaces it silently, onto a non-empty one
            # it fails: either way a complete unit is never overwritten by a partial one.
            os.rename(tmp, final)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        return True

    def write_manifest(self, doc: dict) -> None:
        write_json_atomic(check_inside(self.store_root, self.path / MANIFEST, "write the manifest"), doc)


def use_lock(store_root: Path, stage: str, dir_name: str) -> UseLock:
    """The in-use lock of the directory ``<store>/<stage>/<dir_name>`` (an artifact or a leftover)."""
    return UseLock(store_root / LOCKS / f"{stage}--{dir_name}.lock", store_root)


class Store:
    """A directory of artifacts, one subdirectory per stage."""

    def __init__(self, root: str | Path):
        # resolved once: the root may itself be a link (a scratch folder on a cluster); nothing below
        # it may be one
        self.root = Path(root).resolve()

    def artifact(self, stage: str, fp: str) -> Artifact:
        return Artifact(self.root, stage, fp)

    def artifacts(self, stage: str) -> list[Artifact]:
        """Every artifact of ``stage`` that has a fingerprint record, most recently created first."""
        stage_dir = self.root / stage
        if not stage_dir.is_dir():
            return []
        found = []
        for d in stage_dir.iterdir():
            p = d / FINGERPRINT
            if d.is_dir() and p.exists():
                try:
                    doc = read_json(p)
                except (OSError, DamagedFileError):
                    continue
                found.append((doc.get("created", 0.0), Artifact(self.root, stage, doc["fingerprint"])))
        found.sort(key=lambda t: -t[0])
        return [a for _, a in found]

    def stage_dirs(self, known: frozenset[str] | set[str] = frozenset()) -> list[str]:
        """Folders of stage artifacts: those the store marked when it made them, and those named after
        a stage in ``known`` (stores written before stage folders were marked). Never a declared
        results folder, never a folder the store did not make."""
        if not self.root.is_dir():
            return []
        return sorted(
            d.name
            for d in self.root.iterdir()
            if d.is_dir()
            and not d.is_symlink()
            and not d.name.startswith(".")
            and not (d / RESULTS_MARKER).exists()
            and ((d / STAGE_MARKER).exists() or d.name in known)
        )

    def linked_stage_dirs(self, known: frozenset[str] | set[str] = frozenset()) -> list[Path]:
        """Symbolic links in the store's root that stand where a stage folder would (a known stage's
        name, or a link to a marked stage folder): sft3d never makes them, and gc refuses to act."""
        if not self.root.is_dir():
            return []
        return sorted(
            d
            for d in self.root.iterdir()
            if d.is_symlink() and (d.name in known or (d / STAGE_MARKER).exists() or (d / FINGERPRINT).exists())
        )

    def results_dir(self, name: str) -> Path:
        """``<store>/<name>/``, declared as a folder of results that are not artifacts (e.g. evaluation
        tables, which depend on a prediction source rather than a fingerprint): created on demand,
        marked, never taken for a stage and never removed by gc."""
        check_unit_name(name)
        mark_store(self.root)
        d = self.root / name
        mark_folder(self.root, d, RESULTS_MARKER, "results, not artifacts: gc leaves this folder alone\n")
        return d

    def results_dirs(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(d.name for d in self.root.iterdir() if (d / RESULTS_MARKER).exists())


def same_doc(a: Any, b: Any) -> bool:
    return canonical_json(a) == canonical_json(b)
