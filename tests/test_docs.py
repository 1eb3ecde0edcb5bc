"""The docs stay true: relative links resolve, every `sft3d …` command in a code block parses with
the real CLI (options and arguments, nothing run), every `make` target named exists, and the parameter
reference (docs/guide/parameters.md) and the measurement record's index (docs/results/README.md) are what the
code generates."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path
from typing import Literal

import click
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from pydantic import Field

from sft3d.cli import main
from sft3d.config.reference import field_comments, parameter_table, parameters_markdown
from sft3d.errors import ConfigError
from sft3d.params import StageParams
from sft3d.report.results_index import Made, entries, head_infer_digest, index_markdown

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", REPO / "CONTRIBUTING.md", *sorted((REPO / "docs").rglob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
PARAMETERS = REPO / "docs" / "guide" / "parameters.md"


def _code_lines(text: str):
    """Shell lines of the bash / shell / untyped code blocks, continuations joined, comments cut."""
    for lang, body in FENCE.findall(text):
        if lang not in ("", "bash", "sh", "shell", "console"):
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = line.strip().removeprefix("$ ")
            if line:
                yield line


def _commands(line: str, program: str):
    """Each `program …` invocation in a shell line (split at ; && || |), as its argument list."""
    try:
        words = shlex.split(line, comments=True)
    except ValueError:
        return
    cmd: list[str] = []
    for w in [*words, ";"]:
        if w in (";", "&&", "||", "|", ">", ">>"):
            if cmd:
                head = Path(cmd[0]).name
                if head == program:
                    yield cmd[1:]
            cmd = []
        else:
            cmd.append(w)


def _all_commands(program: str):
    for doc in DOCS:
        for line in _code_lines(doc.read_text()):
            for args in _commands(line, program):
                yield doc, line, args


def _parse(group: click.Group, parent: click.Context, args: list[str], doc: Path, line: str) -> None:
    """Parse ``args`` (a command name, then its options and arguments) as the CLI would, running nothing."""
    cmd = group.get_command(parent, args[0])
    assert cmd is not None, f"{doc.name}: `{line}`: no command {args[0]!r}"
    rest = list(args[1:])
    if isinstance(cmd, click.Group) and rest and not rest[0].startswith("-"):
        return _parse(cmd, click.Context(cmd, info_name=args[0], parent=parent), rest, doc, line)
    try:
        cmd.make_context(args[0], rest, parent=parent)
    except click.exceptions.Exit:
        pass  # --help
    except click.BadParameter as e:
        if "does not exist" not in e.format_message():  # an example's own file is not here: fine
            raise AssertionError(f"{doc.name}: `{line}` does not parse: {e.format_message()}") from None
    except click.UsageError as e:
        raise AssertionError(f"{doc.name}: `{line}` does not parse: {e.format_message()}") from None


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(doc):
    for target in LINK.findall(doc.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same page
        path = target.split("#", 1)[0]
        assert (doc.parent / path).exists(), f"{doc.relative_to(REPO)}: link to {target} resolves to nothing"


def test_every_sft3d_command_in_the_docs_parses():
    seen = 0
    for doc, line, args in _all_commands("sft3d"):
        if any(a.startswith(("<", "[")) or "…" in a or a == "..." for a in args):
            continue  # a placeholder (<DIR>, [--opt], …): a pattern, not a command
        if not args or args[0].startswith("-"):
            continue  # `sft3d --help` and the like
        seen += 1
        _parse(main, click.Context(main, info_name="sft3d"), args, doc, line)
    assert seen > 20  # the README shows many commands: the scan found them


def test_every_example_in_the_readme_commands_table_parses():
    """The README's commands table shows its examples as inline code in each row's last cell."""
    rows = [_cells(r) for r in (REPO / "README.md").read_text().splitlines() if r.startswith("| `")]
    examples = [m for r in rows for m in re.findall(r"`(sft3d [^`]+)`", r[-1])]
    assert len(examples) >= 15, examples
    for line in examples:
        for args in _commands(line, "sft3d"):
            _parse(main, click.Context(main, info_name="sft3d"), args, REPO / "README.md", line)


def test_every_make_target_named_in_the_docs_exists():
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, re.M))
    for doc, line, args in _all_commands("make"):
        for a in args:
            if a.startswith("-") or "=" in a:
                continue
            assert a in targets, f"{doc.name}: `{line}` names make target {a!r}, which the Makefile lacks"


def test_the_parameter_reference_is_what_the_code_generates():
    assert PARAMETERS.read_text() == parameters_markdown(), (
        "docs/guide/parameters.md differs from what the code generates: run `make docs` and commit it"
    )
    r = CliRunner().invoke(main, ["config", "--markdown"])
    assert r.exit_code == 0 and r.output == parameters_markdown()
    r = CliRunner().invoke(main, ["config", "--markdown", "--set", "synth.seed=1"])
    assert r.exit_code == 2 and "--markdown documents the code's defaults" in r.output


def _cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip())[1:-1]]


def _row(text: str, stage: str, param: str) -> list[str]:
    """The cells of ``param``'s row in the table under ``## stage``."""
    section = text.split(f"\n## {stage}\n", 1)[1].split("\n## ", 1)[0]
    rows = [_cells(line) for line in section.splitlines() if line.startswith(f"| `{param}` |")]
    assert len(rows) == 1, f"{stage}.{param}: {len(rows)} rows"
    return rows[0]


def test_the_parameter_reference_reads_defaults_bounds_choices_and_comments_from_the_code():
    text = parameters_markdown()
    # the comment lines above the field; Field(600, ge=0, le=10_000)
    name, typ, default, bounds, meaning = _row(text, "synth", "n_objects")
    assert (name, typ, default, bounds) == ("`n_objects`", "int", "`600`", "≥ 0, ≤ 10000")
    assert meaning.startswith("paper: at most this many objects in each scan (N_s); scene: objects tried")
    assert _row(text, "infer", "carry")[1:4] == ["str", '`"chain"`', 'one of `"chain"`, `"hop"`']  # Literal
    assert _row(text, "infer", "link_iou")[3] == "> 0, < 1"
    assert _row(text, "aggregate", "window")[4] == "scans per window"  # the comment on the line
    assert _row(text, "cluster", "knn")[4].startswith("neighbours per cell")  # after a multi-line Field(...)
    assert _row(text, "synth", "occlusion")[1:3] == ["bool or unset", "`unset`"]
    assert _row(text, "ground", "num_sectors_each_zone")[1:3] == ["list of int", "`[16, 32, 54, 32]`"]
    assert _row(text, "ground", "sensor_height")[4] == "–"  # no comment: no meaning invented
    assert _row(text, "pretrain", "steps")[2] == "`300`"  # derived: round(train.steps × stage1_fraction)
    assert "computed from `train`'s parameters" in text.split("\n## pretrain\n", 1)[1]
    assert "| `nuscenes` | `aggregate.z_scale` | `0.25` |" in text
    assert "/work/" not in text and "/home/" not in text  # nothing of this machine


class _Demo(StageParams):
    """A model for the comment reader's edge cases."""

    # a block of comments far above: a blank line ends it

    plain: int = 1
    # above, continued
    # on a second line
    both: float = Field(0.5, gt=0, le=1)  # and on the line
    hash_in_string: str = "a # b"  # the comment, not the string
    described: bool = Field(True, description="the description wins")  # not this comment
    choice: Literal["a|b", "c"] = "c"  # pipes | escaped


def test_the_comment_reader_takes_the_block_above_and_the_line_and_nothing_else():
    assert field_comments(_Demo) == {
        "plain": "",
        "both": "above, continued on a second line and on the line",
        "hash_in_string": "the comment, not the string",
        "described": "not this comment",
        "choice": "pipes | escaped",
    }
    rows = {r[0]: r for r in map(_cells, parameter_table(_Demo)[2:])}
    assert rows["`plain`"][4] == "–"
    assert rows["`both`"][1:] == ["float", "`0.5`", "> 0, ≤ 1", "above, continued on a second line and on the line"]
    assert rows["`described`"][4] == "the description wins"
    assert rows["`choice`"][3:] == ['one of `"a\\|b"`, `"c"`', "pipes \\| escaped"]


# --- the measurement record's index (docs/results/README.md) ------------------------------------

RESULTS = REPO / "docs" / "results"


def test_the_results_index_is_what_the_records_give():
    assert (RESULTS / "README.md").read_text() == index_markdown(RESULTS), (
        "docs/results/README.md differs from what the records give: run `make docs` and commit it"
    )


def test_every_page_of_the_record_is_in_the_index_once():
    index = (RESULTS / "README.md").read_text()
    pages = sorted(p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*.md") if p.name != "README.md")
    assert len(pages) > 30
    for page in pages:
        assert index.count(f"]({page})") == 1, page


def _record(path: Path, code_versions: dict | None, rows: list[dict]) -> None:
    meta = {b"command": b"sft3d experiment x", b"commit": b"abc1234", b"date": b"2026-12-24 00:54 UTC"}
    if code_versions is not None:
        meta[b"code_versions"] = json.dumps(code_versions).encode()
    table = pa.Table.from_pylist(rows) if rows else pa.table({"kind": pa.array([], pa.string())})
    pq.write_table(table.replace_schema_metadata(meta), path)


def _trained_row(sets: list[str], digest: str) -> dict:
    command = shlex.join(["sft3d", "eval", "--dataset", "sim", *[w for s in sets for w in ("--set", s)]])
    return {"kind": "trained", "infer_params": digest, "eval_command": command}


def test_current_at_head_compares_code_versions_and_inference_digests(tmp_path):
    head = {"train": 8, "infer": 4}
    at_head = head_infer_digest("sft3d eval --dataset sim --set infer.merge=0.5")
    default = head_infer_digest("sft3d eval --dataset sim")
    assert at_head != default  # the digest sees a parameter
    assert head_infer_digest("sft3d eval --dataset sim --set infer.model=elsewhere --set train.seed=3") == default
    (tmp_path / "paper" / "t").mkdir(parents=True)
    (tmp_path / "dev" / "d").mkdir(parents=True)
    (tmp_path / "notes").mkdir()
    (tmp_path / "archive").mkdir()
    for folder, name in (("paper/t", "t"), ("dev/d", "d"), ("archive", "old")):
        (tmp_path / folder / f"{name}.md").write_text(f"# Table {name}\n\ntext\n")
    # current: the same versions (a stage HEAD no longer has is not compared) and the same digest
    _record(tmp_path / "paper/t/t.runs.parquet", {**head, "relabel": 1}, [_trained_row(["infer.merge=0.5"], at_head)])
    # one run's inference parameters differ from what HEAD resolves for its --sets
    _record(
        tmp_path / "dev/d/d.runs.parquet",
        head,
        [_trained_row([], default), _trained_row(["infer.merge=0.5"], default)],
    )
    _record(tmp_path / "archive/old.parquet", {"train": 7, "infer": 4}, [])
    (tmp_path / "notes" / "bench.md").write_text(
        "<!-- record: date 2026-12-15 – 2026-12-22; commit bbf9ce8, 2a343c6; code infer 4 -->\n# Bench\n"
    )
    (tmp_path / "notes" / "old.md").write_text("<!-- record: date 2026-12-15; commit bbf9ce8 -->\n# Old\n")
    got = {e.page.as_posix(): e for e in entries(tmp_path, head)}
    assert got["paper/t/t.md"].current == "yes (code versions; inference parameters of 1 runs)"
    assert got["paper/t/t.md"].made == Made(("2026-12-24",), ("abc1234",), {**head, "relabel": 1})
    assert got["dev/d/d.md"].current == "no: the inference parameters of 1 of 2 runs differ from HEAD's"
    assert got["archive/old.md"].current == "no: train 7 → 8"
    assert got["notes/bench.md"].made == Made(("2026-12-15 – 2026-12-22",), ("bbf9ce8", "2a343c6"), {"infer": 4})
    assert got["notes/bench.md"].current == "yes (code versions; no fingerprints recorded)"
    assert got["notes/old.md"].current == "unknown: no code versions recorded"
    assert list(got) == ["paper/t/t.md", "dev/d/d.md", "notes/bench.md", "notes/old.md", "archive/old.md"]
    text = index_markdown(tmp_path, head)
    assert "| [Table t](paper/t/t.md) | 2026-12-24 | abc1234 | HEAD's (and relabel 1) | yes (" in text
    assert "| [Old](notes/old.md) | 2026-12-15 | bbf9ce8 | – | unknown: no code versions recorded |" in text
    # a run naming a parameter HEAD no longer has
    _record(tmp_path / "dev/d/d.runs.parquet", head, [_trained_row(["infer.split_grow=15"], default)])
    assert entries(tmp_path, head)[1].current == "no: --set: unknown parameter infer.split_grow"


@pytest.mark.parametrize(
    "first_line, message",
    [
        ("# no header", "no Parquet record beside it and no '<!-- record: … -->' first line"),
        ("<!-- record: date 2026-12-15 -->", "record header needs a date and a commit"),
        ("<!-- record: date 2026-12-15; commit abc; code train eight -->", "code 'train eight' is not 'STAGE N'"),
        ("<!-- record: date 2026-12-15; when abc -->", "record header 'when abc'"),
    ],
)
def test_a_bad_page_is_one_line_naming_it(tmp_path, first_line, message):
    (tmp_path / "notes").mkdir()
    page = tmp_path / "notes" / "x.md"
    page.write_text(first_line + "\n# X\n")
    with pytest.raises(ConfigError, match=re.escape(message)) as e:
        entries(tmp_path, {})
    assert str(e.value).startswith(str(page))
    (tmp_path / "loose.md").write_text("# Loose\n")
    with pytest.raises(ConfigError, match=r"loose\.md outside the tree"):
        entries(tmp_path, {})
