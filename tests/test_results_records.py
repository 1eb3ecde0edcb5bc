"""Every committed experiment table is what its runs record gives: ``sft3d experiment NAME --from-runs
docs/results/…/NAME.runs.parquet`` (``experiment_report.remake``) writes the same summary rows, the
same claims and verdicts, and the same Markdown tables, to the digit, as the committed files."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from sft3d.cli import main
from sft3d.experiments import DEFINITIONS_DIR

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "docs" / "results"
# records no definition of today can remake: their options were deleted (archive/), or the page
# was put together by hand from runs of two training splits (NAME.1x120 / NAME.3x120.runs.parquet)
NOT_REMADE = {
    "archive/backbone",
    "archive/mixed_targets",
    "archive/self_training",
    "archive/split_grow",
    "archive/split_grow_box",
    "archive/track_match",
    "dev/infer_split/infer_split.1x120",
    "dev/infer_split/infer_split.3x120",
    "dev/training_data/training_data.1x120",
    "dev/training_data/training_data.3x120",
}


def _records() -> list[Path]:
    return sorted(RESULTS.rglob("*.runs.parquet"))


def _key(record: Path) -> str:
    return record.relative_to(RESULTS).as_posix().removesuffix(".runs.parquet")


REMADE = [r for r in _records() if _key(r) not in NOT_REMADE]


def test_every_record_is_remade_or_said_why_not():
    assert {_key(r) for r in _records()} - {_key(r) for r in REMADE} == NOT_REMADE
    assert len(REMADE) >= 15  # the paper's eight tables and the development records


def _definition(record: Path) -> Path:
    name = record.name.split(".")[0]
    section = record.relative_to(RESULTS).parts[0]
    return DEFINITIONS_DIR / f"{name}.toml" if section == "paper" else DEFINITIONS_DIR / "dev" / f"{name}.toml"


def _table_lines(md: str) -> list[str]:
    return [line for line in md.splitlines() if line.startswith("| ")]


@pytest.mark.parametrize("record", REMADE, ids=_key)
def test_a_committed_table_regenerates_from_its_runs_record(record, tmp_path):
    definition = _definition(record)
    name = record.name.split(".")[0]
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["experiment", str(definition), "--from-runs", str(record), "--out", str(out)])
    assert res.exit_code == 0, res.output
    folder = "paper" if record.relative_to(RESULTS).parts[0] == "paper" else "dev"
    again = out / folder / name  # the tree's rule: a shipped definition's tables in paper/, others in dev/
    committed = pq.read_table(record.parent / f"{name}.parquet").to_pylist()
    remade = pq.read_table(again / f"{name}.parquet").to_pylist()
    assert len(remade) == len(committed)
    for mine, theirs in zip(remade, committed):  # older summaries lack later columns (ids)
        assert {k: mine.get(k) for k in theirs} == theirs
    claims = record.parent / f"{name}.claims.parquet"
    if claims.exists():
        assert pq.read_table(again / f"{name}.claims.parquet").to_pylist() == pq.read_table(claims).to_pylist()
    # the generated tables are the committed page's first tables (hand-written notes may follow)
    mine_md = _table_lines((again / f"{name}.md").read_text())
    theirs_md = _table_lines((record.parent / f"{name}.md").read_text())
    assert len(mine_md) > 2 and theirs_md[: len(mine_md)] == mine_md
