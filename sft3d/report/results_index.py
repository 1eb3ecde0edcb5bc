"""The measurement record's index (docs/results/README.md), generated from the records themselves.

Every page under ``docs/results/{paper,dev,notes,archive}/`` is one row: its title (the page's first
``# `` heading), when and at which commit it was made, the code versions it was made with, and
whether it is current at HEAD. A page with Parquet records beside it (``NAME*.parquet`` in its folder,
written by ``sft3d experiment``) takes its commit, date and code versions from their metadata; a page
without (a benchmark, a note) says them on its first line::

    <!-- record: date 2026-12-25; commit 6d8f223, e393961; code ground 1, aggregate 3 -->

"Current at HEAD" compares what the record names with this checkout's code (``current``): every
stage's code version the record names against HEAD's, and, where a runs record carries each run's
inference-parameter digest (``infer_params``), that digest against HEAD's for the run's own ``--set``s.

``python -m sft3d.report.results_index docs/results`` prints the index (``make docs`` writes it;
tests/test_docs.py checks that the committed one is what the records give now).
"""

from __future__ import annotations

import json
import re
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError, Sft3dError
from ..pipeline.fingerprint import fingerprint
from ..pipeline.runner import fingerprinted_params

SECTIONS = {
    "paper": "The paper's tables and the recipe (`sft3d experiment NAME`, NAME a shipped experiment)",
    "dev": "Development records: every choice of a default was made on these (`sft3d experiment FILE.toml`)",
    "notes": "Benchmarks and notes (pages without Parquet records)",
    "archive": "Archive: records of options deleted since, and superseded pages",
}
HEADER = re.compile(r"^<!-- record: (.*) -->$")
DIGITS = 12  # of the inference parameters' digest in a runs record, as of the fingerprints


@dataclass(frozen=True)
class Made:
    """When and with what a record was made: dates, commits, code versions (stage → version)."""

    dates: tuple[str, ...]
    commits: tuple[str, ...]
    code_versions: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Entry:
    section: str  # paper | dev | notes | archive
    page: Path  # relative to the results folder
    title: str
    made: Made
    current: str  # "yes …" | "no: …" | "unknown: …"


def infer_digest(params: Any) -> str:
    """The inference parameters that decide its labels, the model left out (the model's fingerprint
    is matched on its own): a digest of ``DIGITS`` hex digits."""
    doc = fingerprinted_params(params)
    if isinstance(doc, dict):
        doc.pop("model_digest", None)
    return fingerprint(doc)[:DIGITS]


def head_code_versions() -> dict[str, int]:
    """Every stage's code version in this checkout."""
    from ..stages import all_stages

    return {name: int(st.code_version) for name, st in all_stages().items()}


def parse_header(page: Path) -> Made | None:
    """The ``<!-- record: … -->`` first line of a page, or None when it has none."""
    lines = page.read_text().splitlines()
    m = HEADER.match(lines[0]) if lines else None
    if m is None:
        return None
    fields: dict[str, str] = {}
    for part in m.group(1).split(";"):
        key, _, value = part.strip().partition(" ")
        if key not in ("date", "commit", "code") or not value.strip() or key in fields:
            raise ConfigError(f"{page}: record header {part.strip()!r}: want 'date …; commit …[; code STAGE N, …]'")
        fields[key] = value.strip()
    if "date" not in fields or "commit" not in fields:
        raise ConfigError(f"{page}: record header needs a date and a commit")
    code = {}
    for item in filter(None, (s.strip() for s in fields.get("code", "").split(","))):
        stage, _, version = item.partition(" ")
        if not version.strip().isdigit():
            raise ConfigError(f"{page}: record header: code {item!r} is not 'STAGE N'")
        code[stage] = int(version)
    return Made((fields["date"],), tuple(c.strip() for c in fields["commit"].split(",")), code)


def parquet_records(page: Path) -> list[Path]:
    """The Parquet records beside a page: ``NAME.parquet``, ``NAME.runs.parquet``, ``NAME.*.runs.parquet``, …"""
    stem = page.stem
    return sorted(p for p in page.parent.glob(f"{stem}.*parquet") if p.name.split(".")[0] == stem)


def _metadata(path: Path) -> dict[str, str]:
    import pyarrow.parquet as pq

    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable Parquet file ({e})") from None
    return {k.decode(): v.decode() for k, v in meta.items() if k != b"ARROW:schema"}


def made_of_parquet(paths: list[Path]) -> Made:
    """Dates, commits and code versions of the records (in order, each once); code versions are the
    union of what they say (a record that names none adds none)."""
    dates: list[str] = []
    commits: list[str] = []
    code: dict[str, int] = {}
    for p in paths:
        meta = _metadata(p)
        if "commit" not in meta or "date" not in meta:
            raise ConfigError(f"{p}: no commit or date in its metadata (not written by sft3d experiment)")
        dates.append(meta["date"].split(" ")[0])
        commits.append(meta["commit"])
        code.update(json.loads(meta.get("code_versions", "{}")))
    return Made(tuple(dict.fromkeys(dates)), tuple(dict.fromkeys(commits)), code)


def runs_of(paths: list[Path]) -> list[dict]:
    import pyarrow.parquet as pq

    rows: list[dict] = []
    for p in paths:
        if p.name.endswith(".runs.parquet"):
            rows += pq.read_table(p).to_pylist()
    return rows


def head_infer_digest(eval_command: str) -> str:
    """HEAD's inference-parameter digest for a run's ``sft3d eval`` command (its dataset and
    ``--set``s, nothing read from disk); a deleted or unknown parameter raises ``Sft3dError``."""
    from ..config import FileConfig, parse_set, resolve_params

    args = shlex.split(eval_command)
    sets = [args[i + 1] for i, a in enumerate(args[:-1]) if a == "--set"]
    dataset = args[args.index("--dataset") + 1] if "--dataset" in args else "sim"
    overrides = {k: v for k, v in parse_set(sets).items() if k != "dataset"}
    return infer_digest(resolve_params(dataset, FileConfig(), overrides)["infer"])


def fingerprint_check(runs: list[dict]) -> tuple[int, int, str]:
    """Of the trained runs that carry ``infer_params``: how many, how many differ from HEAD's digest,
    and the first reason HEAD cannot resolve one ("" when all resolve)."""
    checked = differ = 0
    reason = ""
    for r in runs:
        if r.get("kind") != "trained" or not r.get("infer_params"):
            continue
        checked += 1
        try:
            same = head_infer_digest(r["eval_command"]) == r["infer_params"]
        except Sft3dError as e:
            reason = reason or str(e).split(" (")[0]  # the line without its list of known names
            same = False
        differ += not same
    return checked, differ, reason


def current(made: Made, head: dict[str, int], runs: list[dict]) -> str:
    """Whether a record is current at HEAD, and why not (see the module's docstring)."""
    if not made.code_versions:
        return "unknown: no code versions recorded"
    changed = [f"{s} {v} → {head[s]}" for s, v in made.code_versions.items() if s in head and head[s] != v]
    if changed:
        return "no: " + ", ".join(changed)
    checked, differ, reason = fingerprint_check(runs)
    if reason:
        return f"no: {reason}"
    if differ:
        return f"no: the inference parameters of {differ} of {checked} runs differ from HEAD's"
    if checked:
        return f"yes (code versions; inference parameters of {checked} runs)"
    return "yes (code versions; no fingerprints recorded)"


def title_of(page: Path) -> str:
    for line in page.read_text().splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    raise ConfigError(f"{page}: no '# ' title line")


def entries(results: Path, head: dict[str, int] | None = None) -> list[Entry]:
    """Every page of the record's tree, section by section, in name order."""
    head = head_code_versions() if head is None else head
    out = []
    stray = sorted(p.name for p in results.iterdir() if p.name not in SECTIONS and p.name != "README.md")
    if stray:
        raise ConfigError(f"{results}: {', '.join(stray)} outside the tree ({', '.join(SECTIONS)}): move them in")
    for section in SECTIONS:
        for page in sorted((results / section).rglob("*.md")):
            records = parquet_records(page)
            made = parse_header(page) if not records else made_of_parquet(records)
            if made is None:
                raise ConfigError(f"{page}: no Parquet record beside it and no '<!-- record: … -->' first line")
            state = current(made, head, runs_of(records))
            out.append(Entry(section, page.relative_to(results), title_of(page), made, state))
    return out


def _versions(code: dict[str, int], head: dict[str, int] | None = None) -> str:
    """``stage N, …``; with ``head``: "HEAD's" for the stages at HEAD's versions, then the others."""
    if head and all(code.get(s) == v for s, v in head.items()):
        rest = ", ".join(f"{s} {v}" for s, v in code.items() if s not in head)
        return "HEAD's" + (f" (and {rest})" if rest else "")
    return ", ".join(f"{s} {v}" for s, v in code.items()) or "–"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


INTRO = """\
<!-- generated by `make docs` (python -m sft3d.report.results_index docs/results): edit the pages, not this file -->
# The measurement record

Every figure the README and the guide quote comes from one of these pages; each page names the
command, the commit, the date and the machine of its runs. What was tried and dropped is recorded
here too, never in the [user guide](../guide/README.md). Unless a page says otherwise, "this machine"
is the project's development machine: 2 CPU cores, no GPU, a speed that drifts by up to 2× within an
hour (so single wall times are not bounds).

**Where a page goes.** `paper/NAME/`: the four files `sft3d experiment NAME` writes for a shipped
experiment (`sft3d/experiments/NAME.toml`: the table `NAME.md`, its summary `NAME.parquet`, one row
per run `NAME.runs.parquet`, the claims `NAME.claims.parquet`); `dev/NAME/`: the same for any other
definition (`sft3d/experiments/dev/`, a file of one's own); `notes/`: a page without Parquet records
(a benchmark, a measurement made by hand), whose first line says when and with what it was made:
`<!-- record: date 2026-12-25; commit 6d8f223; code ground 1, aggregate 3 -->` (`code`: the stages
it measured, with their code versions then); `archive/`: records of options deleted since (each
names the last commit that has its option) and superseded pages.

**Current at HEAD** is computed, not written: a record is current when every stage's code version
it names (the Parquet metadata's `code_versions`, or the header's `code`) is HEAD's
(`code_version` in `sft3d/stages/`), and, for the runs whose rows carry the digest of their
inference parameters (`infer_params`), HEAD resolves the same parameters from each run's own
`--set`s (its `eval_command`) to the same digest. A record that names no code versions is
"unknown". What this cannot see: a change of code without a bump of its `code_version`, and the
training parameters (a model's fingerprint names the data's absolute root, so it is compared only
where the store that made it is); the pages themselves say what changed since where it matters.

Code versions at HEAD: {head}.
"""

OUTRO = """
Names of the simulated data changed on 2026-12-21: the runs before then call the seed-100 sequence
"held out" and keep it in `data/sim_test`; today seed 100 is the development split (`data/sim_dev`,
where every choice is made) and `data/sim_test` is the test split (seed 200, 3 × 120 scans), which
only scores finished recipes (`make test-scores`, `sft3d experiment recipe`).
"""


def index_markdown(results: Path, head: dict[str, int] | None = None) -> str:
    """docs/results/README.md as the records under ``results`` give it."""
    head = head_code_versions() if head is None else head
    lines = [INTRO.format(head=_versions(head))]
    rows = entries(results, head)
    for section, heading in SECTIONS.items():
        mine = [e for e in rows if e.section == section]
        if not mine:
            continue
        lines += [
            f"## {heading}",
            "",
            "| page | made | commit | code versions | current at HEAD |",
            "|---|---|---|---|---|",
        ]
        for e in mine:
            link = f"[{_cell(e.title)}]({e.page.as_posix()})"
            made = ", ".join(e.made.dates)
            commits = ", ".join(e.made.commits)
            lines.append(
                f"| {link} | {made} | {_cell(commits)} | {_versions(e.made.code_versions, head)} | {_cell(e.current)} |"
            )
        lines.append("")
    return "\n".join(lines) + OUTRO


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    results = Path(args[0] if args else "docs/results")
    try:
        sys.stdout.write(index_markdown(results))
    except Sft3dError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
