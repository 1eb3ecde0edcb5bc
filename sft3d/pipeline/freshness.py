"""Is a complete artifact still what its inputs make? Per unit: the files it read outside the store
(``inputs``, see inputs.py) and the upstream units it was computed from (``upstream_digests``).

A fingerprint says which code, parameters and upstream *versions* made an artifact; it cannot see a
scan edited in place, nor an upstream unit recomputed from that edited scan. So each unit also records
a digest of the upstream units it stands on: those of its own group (the first part of the unit name,
e.g. the sequence ``00`` of ``00/w0003``), or every unit of an upstream stage that has no such group
(a model trained on all sequences). When an upstream unit is recomputed with different bytes, the
units standing on it no longer match and are recomputed in turn, down the DAG, and only those.
Records written before these existed carry neither and are never stale for it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

from ..errors import DamagedFileError
from .inputs import SeenDigests, check_inputs
from .store import Artifact
from .verify import units_on_disk

INPUTS = "inputs"
UPSTREAM = "upstream_digests"
SHOWN = 3  # causes named per stage in status; the rest counted


def _group(unit: str) -> str:
    return unit.split("/", 1)[0]


def unit_records(art: Artifact) -> dict[str, dict]:
    """Unit → record of an artifact: the manifest's when complete, else the finished units' own."""
    try:
        manifest = art.manifest()
    except DamagedFileError:
        manifest = None
    if manifest is not None and isinstance(manifest.get("units"), dict):
        return {u: r for u, r in manifest["units"].items() if isinstance(r, dict)}
    out = {}
    for unit in units_on_disk(art) if art.path.is_dir() else ():
        try:
            out[unit] = art.unit_record(unit)
        except (OSError, DamagedFileError):
            continue
    return out


class UpstreamState:
    """The upstream artifacts of one stage, read once: the digest a unit records of each."""

    def __init__(self, upstream: dict[str, Artifact]):
        self.upstream = upstream
        self._records: dict[str, dict[str, dict]] = {}
        self._digests: dict[tuple[str, str], str] = {}  # (stage, group): the windows of a sequence share one

    def records(self, stage: str) -> dict[str, dict]:
        if stage not in self._records:
            self._records[stage] = unit_records(self.upstream[stage])
        return self._records[stage]

    def digest(self, stage: str, unit: str) -> str:
        """What ``unit`` stands on in ``stage``: the files of the upstream units of its group (all of
        them when the stage has none), as one sha256."""
        key = (stage, _group(unit))
        if key not in self._digests:
            records = self.records(stage)
            same = sorted(u for u in records if _group(u) == key[1])
            chosen = same or sorted(records)
            # the records are JSON already: sorted keys make the text canonical
            doc = {u: records[u].get("files", {}) for u in chosen}
            text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
            self._digests[key] = hashlib.sha256(text.encode()).hexdigest()[:32]
        return self._digests[key]

    def digests(self, unit: str) -> dict[str, str]:
        return {stage: self.digest(stage, unit) for stage in sorted(self.upstream)}


@dataclass
class Staleness:
    """The units of a complete artifact that are no longer what their inputs make, with why."""

    stage: str
    units: dict[str, list[str]] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.units)

    def causes(self) -> list[str]:
        """A few lines for status: the first causes, each with the units it concerns."""
        by_cause: dict[str, list[str]] = {}
        for unit, causes in sorted(self.units.items()):
            for c in causes:
                by_cause.setdefault(c, []).append(unit)
        lines = []
        for cause, units in list(by_cause.items())[:SHOWN]:
            shown = ", ".join(units[:4]) + (" …" if len(units) > 4 else "")
            lines.append(f"{cause} (unit {shown})")
        if len(by_cause) > SHOWN:
            lines.append(f"… and {len(by_cause) - SHOWN} more changes")
        return lines


def stale_units(
    art: Artifact,
    upstream: dict[str, Artifact],
    seen: SeenDigests,
    units: list[str] | None = None,
    rehash: bool = False,
) -> Staleness:
    """Which of ``units`` (default: all) of the complete ``art`` read inputs that changed since, or stand
    on upstream units that changed since."""
    state = UpstreamState({k: a for k, a in upstream.items() if a.exists()})
    out = Staleness(art.stage)
    for unit, record in sorted(unit_records(art).items()):
        if units is not None and unit not in units:
            continue
        causes = [c.line() for c in check_inputs(record.get(INPUTS, {}), seen, rehash)]
        recorded = record.get(UPSTREAM, {})
        for stage, want in sorted(recorded.items()) if isinstance(recorded, dict) else ():
            if stage in state.upstream and state.digest(stage, unit) != want:
                causes.append(f"upstream {stage} changed since it was computed")
        if causes:
            out.units[unit] = causes
    return out
