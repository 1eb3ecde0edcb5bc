"""Rows of an earlier experiment record standing in for trained runs that this store does not hold.

A record (``NAME.runs.parquet``, written by ``sft3d experiment``) holds one row per trained run × test
set × id rule, with the fingerprint of the run's model (``train_fp``: its ``train`` or ``retrain``
artifact). The same fingerprint is the same training — the same code version, parameters, seeds, steps
and training data (the store's contract; training is deterministic: a killed run resumes bit for bit).
So on a fresh store (another machine, a cleaned one) ``sft3d experiment --reuse-runs RECORD`` takes such
a run's rows from the record instead of training and scoring it again, when the record scored the same
test set (the same root; the same first-scan digest and inference code version where the record says
them: records written since this module existed do) with the same id rule. A run the store holds is
never taken from a record: the store's own artifacts win.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError

# the stages whose code decides a trained row's scores after its training (its model's fingerprint
# covers the rest)
SCORING_STAGES = ("infer",)


@dataclass(frozen=True)
class Record:
    path: str  # as given on the command line
    commit: str
    date: str
    data: dict  # test-set name → data identity ({} when the record does not say)
    code_versions: dict  # stage → code version ({} when the record does not say)

    @property
    def source(self) -> str:
        return f"{self.path} @ {self.commit}"


@dataclass
class ReusedRuns:
    """The trained rows of the records given, by (model fingerprint, test set, test root, id rule, steps)."""

    records: list[Record] = field(default_factory=list)
    rows: dict[tuple, tuple[Record, dict]] = field(default_factory=dict)
    used: dict[str, set[str]] = field(default_factory=dict)  # record path → model fingerprints taken

    @classmethod
    def load(cls, paths: tuple[str, ...] | list[str]) -> ReusedRuns:
        out = cls()
        for path in paths:
            rec, rows = _read(path)
            out.records.append(rec)
            for row in rows:
                if row.get("kind") != "trained" or not row.get("train_fp"):
                    continue
                out.rows.setdefault(_key(row), (rec, row))
        return out

    def rows_for(self, model_fp: str, wanted: list[tuple[str, str, str]], steps: int) -> list[dict] | None:
        """The record's rows of the run whose model has fingerprint ``model_fp``, one per wanted
        (test-set name, test root, id rule), as found; None unless every one is there (a run is
        taken whole or trained)."""
        found = []
        for test_set, test_root, ids in wanted:
            hit = self.rows.get((model_fp, test_set, test_root, ids, steps))
            if hit is None:
                return None
            found.append(hit)
        out = []
        for rec, row in found:
            self.used.setdefault(rec.path, set()).add(model_fp)
            out.append({**row, "reused_from": rec.source})
        return out

    def has(self, model_fp: str, wanted: list[tuple[str, str, str]], steps: int) -> bool:
        return all((model_fp, t, r, i, steps) in self.rows for t, r, i in wanted)

    def check(self, data: dict[str, dict], code_versions: dict[str, int | str]) -> None:
        """Refuse a record that says it scored other test data or with other scoring code than here."""
        for rec in self.records:
            for name, ident in rec.data.items():
                here = data.get(name)
                if (
                    name != "train"
                    and here
                    and ident.get("root") == here["root"]
                    and ident.get("digest") != here["digest"]
                ):
                    raise ConfigError(
                        f"{rec.path}: its test set {name} ({here['root']}) had first-scan digest "
                        f"{ident.get('digest')}, here {here['digest']}: other data, its rows cannot stand in"
                    )
            for stage in SCORING_STAGES:
                theirs = rec.code_versions.get(stage)
                if theirs is not None and str(theirs) != str(code_versions.get(stage)):
                    raise ConfigError(
                        f"{rec.path}: scored with {stage} code version {theirs}, here "
                        f"{code_versions.get(stage)}: its rows cannot stand in (run without --reuse-runs)"
                    )

    def notes(self) -> list[str]:
        """One line per record whose rows were taken, for the tables."""
        out = []
        for rec in self.records:
            n = len(self.used.get(rec.path, ()))
            if not n:
                continue
            said = (
                "" if rec.code_versions else "; that record does not say its test data's digest or infer's code version"
            )
            out.append(
                f"the rows of {n} trained run(s) come from {rec.path} (commit {rec.commit}, {rec.date}), "
                f"found by their model's fingerprint, not trained here{said}"
            )
        return out


def _key(row: dict) -> tuple:
    return (row["train_fp"], row["test_set"], row["test_root"], row["ids"], int(row["steps"]))


def _read(path: str) -> tuple[Record, list[dict]]:
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: no such record (give an experiment's NAME.runs.parquet)")
    try:
        table = pq.read_table(p)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ConfigError(f"{path}: not a Parquet table ({type(e).__name__}: {e})") from None
    need = {"kind", "train_fp", "test_set", "test_root", "ids", "steps", "variant", "seed"}
    missing = sorted(need - set(table.column_names))
    if missing:
        raise ConfigError(f"{path}: not an experiment's runs table (no column {', '.join(missing)})")
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    rec = Record(
        path=path,
        commit=meta.get("commit", "unknown"),
        date=meta.get("date", "unknown"),
        data=json.loads(meta.get("data", "{}")),
        code_versions=json.loads(meta.get("code_versions", "{}")),
    )
    return rec, table.to_pylist()
