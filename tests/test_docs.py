"""The docs stay true: relative links resolve, every `sft3d …` command in a code block parses with
the real CLI (options and arguments, nothing run), every `make` target named exists."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

from sft3d.cli import main

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", REPO / "CONTRIBUTING.md", *sorted((REPO / "docs").rglob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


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
        if w in (";", "&&", "||", "|"):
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


def test_every_make_target_named_in_the_docs_exists():
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([a-z][\w-]*):", makefile, re.M))
    for doc, line, args in _all_commands("make"):
        for a in args:
            if a.startswith("-") or "=" in a:
                continue
            assert a in targets, f"{doc.name}: `{line}` names make target {a!r}, which the Makefile lacks"
