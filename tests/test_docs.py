"""The docs stay true: relative links resolve, every `sft3d …` command in a code block parses with
the real CLI (options and arguments, nothing run), every `make` target named exists, and the parameter
reference (docs/guide/parameters.md) is what the code generates."""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Literal

import click
import pytest
from click.testing import CliRunner
from pydantic import Field

from sft3d.cli import main
from sft3d.config.reference import field_comments, parameter_table, parameters_markdown
from sft3d.params import StageParams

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
