"""Trusting the store, attacked as a careless or hostile user would: `gc` pointed at folders that are
not stores (a dataset, a source checkout, a store holding someone's own folders) removes nothing and
a dry run writes nothing. Real runs on a small SemanticKITTI tree."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from sft3d.cli import main


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under ``root`` with its size and mtime: what "touched nothing" compares."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if p.is_file() else 0, st.st_mtime_ns)
    return out


def gc(*args: str) -> object:
    r = CliRunner().invoke(main, ["gc", *args])
    assert "Traceback" not in r.output, r.output
    return r


@pytest.fixture
def data_folder(small_tree, tmp_path) -> Path:
    """A dataset folder (scans, labels, poses) of the user's own."""
    d = tmp_path / "x"
    shutil.copytree(small_tree, d)
    return d


@pytest.mark.parametrize("dry_run", [True, False])
def test_gc_on_a_dataset_folder_removes_nothing_and_fails(data_folder, dry_run):
    before = snapshot(data_folder)
    r = gc("--store", str(data_folder), "--root", str(data_folder), *(["--dry-run"] if dry_run else []))
    assert r.exit_code != 0
    assert r.output.strip().splitlines() == [
        f"error: {data_folder}: not an sft3d store (no .sft3d-store, which a store gets with its first "
        "artifact); gc removes nothing here — check --store"
    ]
    assert snapshot(data_folder) == before  # no .locks either


def test_gc_on_a_folder_with_an_unrelated_subfolder_or_a_checkout_removes_nothing(small_tree, tmp_path):
    checkout = tmp_path / "checkout"
    for rel in ("sft3d/train/loop.py", "docs/results/train.md", "tests/golden/a.json", "ground/notes.txt"):
        (checkout / rel).parent.mkdir(parents=True, exist_ok=True)
        (checkout / rel).write_text("mine\n")
    before = snapshot(checkout)
    for extra in (["--dry-run"], []):
        r = gc("--store", str(checkout), "--root", str(small_tree), *extra)
        assert r.exit_code == 1 and "not an sft3d store" in r.output
    assert snapshot(checkout) == before


def test_gc_in_a_store_leaves_alone_what_the_store_did_not_make(small_tree, tmp_path):
    store = tmp_path / "store"
    base = ["--root", str(small_tree), "--store", str(store)]
    runner = CliRunner()
    assert runner.invoke(main, ["run", "ground", "-q", *base]).exit_code == 0
    assert runner.invoke(main, ["run", "ground", "-q", *base, "--set", "ground.sensor_height=1.9"]).exit_code == 0
    assert (store / ".sft3d-store").is_file() and (store / "ground" / ".sft3d-stage").is_file()
    # the user's own folders: beside the stages, inside a stage folder, and one shaped like an artifact
    mine = [store / "notes" / "a.txt", store / "ground" / "my-notes" / "b.txt", store / "ground" / "abc" / "c.bin"]
    for p in mine:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("mine\n")
    leftover = store / "ground" / "0123456789ab" / ".tmp" / "00-1-deadbeef"  # the engine's own leftover
    leftover.mkdir(parents=True)

    before = snapshot(store)
    r = gc("--dry-run", *base)
    assert r.exit_code == 0, r.output
    assert snapshot(store) == before  # a dry run writes nothing (no lock files)
    listed = [line.split()[2] for line in r.output.splitlines() if line.startswith("would remove")]
    assert str(store / "ground" / "0123456789ab") in listed and len(listed) == 2  # + the 1.9 artifact
    assert not any("notes" in p or p.endswith("/abc") for p in listed)

    r = gc(*base)
    assert r.exit_code == 0, r.output
    assert all(p.read_text() == "mine\n" for p in mine)
    assert not leftover.exists()
    assert len([d for d in (store / "ground").iterdir() if (d / "fingerprint.json").exists()]) == 1
