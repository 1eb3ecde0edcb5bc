"""Rows of an earlier experiment record standing in for trained runs that this store does not hold.

A record (``NAME.runs.parquet``, written by ``sft3d experiment``) holds one row per trained run × test
set × id rule, with the fingerprint of the run's model (``train_fp``: its ``train``
artifact). The same fingerprint is the same training — the same code version, parameters, seeds and
steps (the store's contract; training is deterministic: a killed run resumes bit for bit) — but not
the same data: a dataset enters fingerprints by its root and sequence names, not its content. So on a
fresh store (another machine, a cleaned one) ``sft3d experiment --reuse-runs RECORD`` takes a run's
rows from the record instead of training and scoring it again only when, besides the model's
fingerprint, the record's rows were scored on the same test set (root), with the same id rule and the
same inference parameters, and the record's data are this command's (the first-scan digests of the
training data and the test sets: from the record's metadata, or from the ``NAME.md`` beside it for
records written before the metadata said them). A record that says it scored with another ``infer``
code version is refused. A run the store holds is never taken from a record: the store's own
artifacts win. The scoring code (``sft3d.eval``) has no version: a reused row is as the record's
commit scored it.
"""

from __future__ import annotations

import json
import math
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..pipeline.fingerprint import fingerprint
from ..pipeline.runner import fingerprinted_params
from .experiment_report import shown_path

# the stages whose code decides a trained row's scores after its training (its model's fingerprint
# covers the rest)
SCORING_STAGES = ("infer",)
NEEDED_COLUMNS = {"kind", "train_fp", "test_set", "test_root", "ids", "steps", "variant", "seed", "eval_command"}
DIGITS = 12  # of the inference parameters' digest in a row, as of the fingerprints


@dataclass(frozen=True)
class Wanted:
    """One row a trained run gives: where and how its model is scored."""

    test_set: str  # "sim" | "real"
    test_root: str  # as the tables name it (``shown_path``)
    ids: str  # the infer.ids rule
    infer_overrides: dict[str, str]  # the infer.* --set values of the inference (infer.model left out)
    infer_params: str  # digest of the inference's fingerprinted parameters (``infer_digest``)


@dataclass(frozen=True)
class Record:
    """One record given: its path (as given), commit, date, data identities and code versions."""

    path: str
    commit: str
    date: str
    data: dict  # "train" / test-set name → {"root", "digest", …}
    code_versions: dict  # stage → code version ({} when the record does not say)

    @property
    def source(self) -> str:
        return f"{self.path} @ {self.commit}"


@dataclass
class ReusedRuns:
    """The trained rows of the records given, by (model fingerprint, test set, test root, id rule, steps)."""

    records: list[Record] = field(default_factory=list)
    rows: dict[tuple, list[tuple[Record, dict]]] = field(default_factory=dict)
    used: dict[tuple[str, str], set[str]] = field(default_factory=dict)  # (experiment, record) → models taken

    @classmethod
    def load(cls, paths: tuple[str, ...] | list[str]) -> ReusedRuns:
        out = cls()
        for path in paths:
            rec, rows = _read(path)
            out.records.append(rec)
            for row in rows:
                if row.get("kind") == "trained" and row.get("train_fp"):
                    out.rows.setdefault(_key(row), []).append((rec, row))
        return out

    def _find(self, model_fp: str, w: Wanted, steps: int) -> tuple[Record, dict] | None:
        for rec, row in self.rows.get((model_fp, w.test_set, w.test_root, w.ids, steps), []):
            if _same_inference(row, w):
                return rec, row
        return None

    def has(self, model_fp: str, wanted: list[Wanted], steps: int) -> bool:
        """Whether every wanted row of the run is in a record (nothing is marked used)."""
        return all(self._find(model_fp, w, steps) is not None for w in wanted)

    def rows_for(self, experiment: str, model_fp: str, wanted: list[Wanted], steps: int) -> list[dict] | None:
        """The records' rows of the run whose model has fingerprint ``model_fp``, one per wanted row,
        each with ``reused_from``; None unless every one is there (a run is taken whole or trained)."""
        found = [self._find(model_fp, w, steps) for w in wanted]
        if any(hit is None for hit in found):
            return None
        out = []
        for rec, row in (hit for hit in found if hit is not None):
            self.used.setdefault((experiment, rec.path), set()).add(model_fp)
            out.append({**row, "reused_from": rec.source})
        return out

    def check(self, data: dict[str, dict], code_versions: dict[str, Any]) -> None:
        """Refuse a record that scored other data, or with other inference code, than this command."""
        for rec in self.records:
            for name, theirs in rec.data.items():
                here = data.get(name)
                if here is None or (name != "train" and theirs.get("root") != here["root"]):
                    continue  # a test set this command does not score there: no row of it can match
                if theirs.get("digest") != here["digest"]:
                    what = "training data" if name == "train" else f"test set {name}"
                    raise ConfigError(
                        f"{rec.path}: its {what} ({theirs.get('root')}) had first-scan digest "
                        f"{theirs.get('digest')}, here {here['digest']} ({here['root']}): other data, its rows "
                        "cannot stand in"
                    )
            for stage in SCORING_STAGES:
                theirs_v = rec.code_versions.get(stage)
                if theirs_v is not None and str(theirs_v) != str(code_versions.get(stage)):
                    raise ConfigError(
                        f"{rec.path}: scored with {stage} code version {theirs_v}, here "
                        f"{code_versions.get(stage)}: its rows cannot stand in (run without --reuse-runs)"
                    )

    def notes(self, experiment: str) -> list[str]:
        """One line per record whose rows this experiment took, for its tables."""
        out = []
        for rec in self.records:
            n = len(self.used.get((experiment, rec.path), ()))
            if not n:
                continue
            said = "" if rec.code_versions else "; that record does not say infer's code version"
            out.append(
                f"the rows of {n} trained run(s) come from {rec.path} (commit {rec.commit}, {rec.date}), "
                f"found by their model's fingerprint, not trained here{said}"
            )
        return out


def infer_digest(params: Any) -> str:
    """The inference parameters that decide its labels, the model left out (the model's fingerprint
    is matched on its own): a digest of ``DIGITS`` hex digits."""
    doc = fingerprinted_params(params)
    if isinstance(doc, dict):
        doc.pop("model_digest", None)
    return fingerprint(doc)[:DIGITS]


def infer_overrides(sets: tuple[str, ...] | list[str]) -> dict[str, str]:
    """The ``infer.*`` ``--set`` values (the last of each name, as the configuration applies them),
    ``infer.model`` left out (where the model lies is not what it is)."""
    out = {}
    for s in sets:
        name, _, value = s.partition("=")
        if name.startswith("infer.") and name != "infer.model":
            out[name] = value
    return out


def _same_inference(row: dict, w: Wanted) -> bool:
    """Whether the record's row was inferred as the wanted row is: by the digest of its inference
    parameters where the record has it, else by the infer.* overrides of its ``eval_command``."""
    if row.get("infer_params"):
        return row["infer_params"] == w.infer_params
    args = shlex.split(row["eval_command"])
    sets = [args[i + 1] for i, a in enumerate(args[:-1]) if a == "--set"]
    return infer_overrides(sets) == w.infer_overrides


def _key(row: dict) -> tuple:
    return (row["train_fp"], row["test_set"], shown_path(row["test_root"]), row["ids"], int(row["steps"]))


def _read(path: str) -> tuple[Record, list[dict]]:
    """The record's metadata and rows; one-line errors for what is not a readable runs record."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{path}: no such record (give an experiment's NAME.runs.parquet)")
    table = _table(path)
    data, code_versions, meta = _metadata(path, table)
    rec = Record(path, meta.get("commit", "unknown"), meta.get("date", "unknown"), data, code_versions)
    rows = table.to_pylist()
    for n, row in enumerate(rows, 1):
        if row.get("kind") == "trained" and row.get("train_fp"):  # the rows that may stand in
            _check_row(path, n, row)
    return rec, rows


def _table(path: str):
    import pyarrow.parquet as pq

    from ..eval.rules import METRIC_KEYS

    try:
        table = pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the same user error
        raise ConfigError(f"{path}: not a Parquet table ({type(e).__name__}: {e})") from None
    missing = sorted((NEEDED_COLUMNS | set(METRIC_KEYS)) - set(table.column_names))
    if missing:
        raise ConfigError(f"{path}: not an experiment's runs table (no column {', '.join(missing)})")
    return table


def _metadata(path: str, table) -> tuple[dict, dict, dict[str, str]]:
    """The record's data identities and code versions (checked to be JSON objects), and its metadata."""
    p = Path(path)
    try:
        meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        data = json.loads(meta["data"]) if "data" in meta else _data_of_markdown(p)
        code_versions = json.loads(meta.get("code_versions", "{}"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: its metadata is not valid JSON ({e})") from None
    if not data:
        raise ConfigError(
            f"{path}: does not say which data it scored (no metadata, no {_markdown_of(p).name} beside it): "
            "its rows cannot stand in"
        )
    if not isinstance(data, dict) or not all(isinstance(d, dict) for d in data.values()):
        raise ConfigError(f"{path}: its metadata 'data' is not an object of data identities ({{name: {{root, …}}}})")
    if not isinstance(code_versions, dict):
        raise ConfigError(f"{path}: its metadata 'code_versions' is not an object ({{stage: version}})")
    return data, code_versions, meta


def _is_text(v: object) -> bool:
    return isinstance(v, str)


def _is_text_or_empty(v: object) -> bool:
    return v is None or isinstance(v, str)


def _is_count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_number_or_empty(v: object) -> bool:
    """A score, a count or a time as the tables hold them: empty (None, NaN) or a finite number."""
    if v is None:
        return True
    return isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isinf(v)


def _row_columns() -> dict[str, tuple[Any, str]]:
    """Column → (check, what it must hold) of a trained row that may stand in for a run: the columns
    it is found by and those copied into this command's tables (optional ones only where present)."""
    from ..eval.rules import METRIC_KEYS

    text = (_is_text, "text")
    out: dict[str, tuple[Any, str]] = {c: text for c in ("train_fp", "test_set", "test_root", "ids", "eval_command")}
    out.update({c: (_is_text_or_empty, "text or empty") for c in ("infer_params", "pred_stage", "pred_fp", "note")})
    out["steps"] = (_is_count, "a whole number of training steps")
    out["seed"] = (_is_count, "a seed: a whole number ≥ 0")
    out.update({c: (_is_number_or_empty, "a finite number or empty") for c in (*METRIC_KEYS, "n_gt", "seconds")})
    return out


def _check_row(path: str, n: int, row: dict) -> None:
    """One line naming the record, the row (from 1) and the column of a value this command cannot use."""
    for col, (ok, what) in _row_columns().items():
        if col in row and not ok(row[col]):
            held = "is empty" if row[col] is None else f"holds {repr(row[col])[:40]}"
            raise ConfigError(f"{path}: row {n}: column {col!r} {held} (expected {what})")
    if not row.get("infer_params"):  # its inference is then read from its command line
        try:
            shlex.split(row["eval_command"])
        except ValueError as e:
            raise ConfigError(f"{path}: row {n}: column 'eval_command' is not a command line ({e})") from None


def _markdown_of(runs: Path) -> Path:
    return runs.with_name(runs.name.removesuffix(".runs.parquet") + ".md")


# "- training data: `data/sim` (preset sim; …; first-scan digest 8def…)" and "- test set sim: `…` (…)"
_DATA_LINE = re.compile(
    r"^- (?:training data|(?:test|development) set (?P<name>\w+)): `(?P<root>[^`]*)` \(.*first-scan digest (?P<digest>[0-9a-f]+)\)$"
)


def _data_of_markdown(runs: Path) -> dict:
    """The data identities the ``NAME.md`` beside an older record names (its header's data lines)."""
    md = _markdown_of(runs)
    if not md.is_file():
        return {}
    out = {}
    for line in md.read_text().splitlines():
        m = _DATA_LINE.match(line)
        if m:
            out[m["name"] or "train"] = {"root": m["root"], "digest": m["digest"]}
    return out
