"""Is an artifact still what was written? The cheap check (``status``: every recorded file exists with
its size) and the full one (``verify``: every byte against its digest), unit by unit."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import DamagedFileError
from .safefs import UnsafePathError
from .store import LOCKS, MANIFEST, TMP, UNIT_RECORD, Artifact, check_unit_name


@dataclass
class Damage:
    """What is wrong with one unit of an artifact (``unit`` None: the manifest itself)."""

    stage: str
    unit: str | None
    problems: list[str]


@dataclass
class ArtifactCheck:
    """The outcome of checking one artifact: how many units were checked, which are damaged, and which
    carry no digests (written before digests were recorded: only their presence could be checked)."""

    stage: str
    path: str
    checked: int = 0
    damaged: list[Damage] = field(default_factory=list)
    undigested: list[str] = field(default_factory=list)
    # ``verify --inputs``: units whose inputs (files read outside the store) or upstream units changed
    stale: dict[str, list[str]] = field(default_factory=dict)
    inputs_checked: bool = False

    def redo_command(self) -> str:
        """The command that recomputes exactly the damaged units (and rewrites the manifest)."""
        units = [d.unit for d in self.damaged if d.unit is not None]
        if units:
            return f"sft3d run {self.stage} " + " ".join(f"--redo-unit {u}" for u in units)
        return f"sft3d commit {self.stage}" if self.damaged else ""


def units_on_disk(art: Artifact) -> list[str]:
    """Finished units found on disk (directories holding a unit record), sorted."""
    out = []
    for rec in sorted(art.path.rglob(UNIT_RECORD)):
        rel = rec.parent.relative_to(art.path)
        if rel.parts and rel.parts[0] not in (TMP, LOCKS):
            out.append("/".join(rel.parts))
    return out


def _records(art: Artifact, check: ArtifactCheck) -> dict[str, dict | None]:
    """Unit → record as the manifest holds it (None: read the unit's own record), for a complete
    artifact; the units on disk for a partial one or one whose manifest does not decode."""
    if art.is_complete():
        try:
            manifest = art.manifest() or {}
            units = dict(manifest["units"])
        except (DamagedFileError, KeyError, TypeError, ValueError):
            check.damaged.append(Damage(art.stage, None, [f"{MANIFEST} is not valid JSON"]))
        else:
            return _named_units(art, check, units)
    return dict.fromkeys(units_on_disk(art))


def _named_units(art: Artifact, check: ArtifactCheck, units: dict) -> dict[str, dict | None]:
    """The manifest's units whose names are unit names; any other (``../../etc``, an absolute path)
    is damage of the manifest, never a path that is read."""
    good = {}
    for unit, record in units.items():
        try:
            check_unit_name(unit)
        except UnsafePathError:
            check.damaged.append(Damage(art.stage, None, [f"{MANIFEST} names unit {unit!r}, not a unit name"]))
            continue
        good[unit] = record if isinstance(record, dict) else None
    return good


def check_artifact(art: Artifact, full: bool) -> ArtifactCheck:
    """Check every finished unit of ``art``: sizes (``full=False``) or every byte (``full=True``)."""
    check = ArtifactCheck(art.stage, str(art.path))
    for unit, record in _records(art, check).items():
        check.checked += 1
        if (record is not None and "files" not in record) or (record is None and _undigested(art, unit)):
            check.undigested.append(unit)
        problems = art.unit_problems(unit, full, record)
        if problems:
            check.damaged.append(Damage(art.stage, unit, problems))
    return check


def _undigested(art: Artifact, unit: str) -> bool:
    try:
        return "files" not in art.unit_record(unit)
    except (OSError, DamagedFileError):
        return False
