"""Trusting the store, part three, attacked as someone who hands a user a store would: a link planted
where the store keeps a lock, its temporaries, a stage folder or a marker; names in manifests and Zarr
attributes that climb out of the store or the export folder; a prepared temporary file. Every target
stays byte-identical and every refusal is one line. Real runs on a small SemanticKITTI tree."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zarr
from click.testing import CliRunner

from sft3d.cli import main
from sft3d.pipeline.digests import digest_files

HELD = "import fcntl, sys, time; f = open(sys.argv[1]); fcntl.flock(f, fcntl.LOCK_SH); print('held', flush=True); time.sleep(60)"


@pytest.fixture(scope="module")
def linked(small_tree, tmp_path_factory):
    """A store with ground → link complete on ``small_tree`` (each test copies it)."""
    store = tmp_path_factory.mktemp("trust_store") / "store"
    r = CliRunner().invoke(main, ["run", "link", "-q", "--root", str(small_tree), "--store", str(store)])
    assert r.exit_code == 0, r.output
    return store


@pytest.fixture
def cli(small_tree, linked, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(linked, store, symlinks=True)

    def invoke(*args, expect=0):
        r = CliRunner().invoke(main, [*args, "--root", str(small_tree), "--store", str(store)])
        assert r.exit_code == expect, (r.output, r.exception)
        assert "Traceback" not in r.output
        return r

    invoke.store = store
    return invoke


def art(store: Path, stage: str) -> Path:
    (d,) = [p for p in (store / stage).iterdir() if (p / "manifest.json").exists()]
    return d


def precious(tmp_path: Path) -> Path:
    """A user's own folder with a file and a subfolder: what a planted link points to."""
    d = tmp_path / "precious"
    (d / "sub").mkdir(parents=True)
    (d / "thesis.tex").write_text("years of work\n")
    (d / "sub" / "data.bin").write_bytes(b"\x00\x01" * 100)
    return d


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def one_error_line(r) -> str:
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


def resign_unit(artifact: Path, unit: str) -> None:
    """Recompute the digests a unit and its manifest record, as an attacker who edits files would."""
    record_path = artifact / unit / "unit.json"
    record = json.loads(record_path.read_text())
    record["files"] = digest_files(artifact / unit, skip=("unit.json",))
    record_path.write_text(json.dumps(record))
    manifest = json.loads((artifact / "manifest.json").read_text())
    manifest["units"][unit] = record
    (artifact / "manifest.json").write_text(json.dumps(manifest))


def test_a_lock_file_made_a_link_to_a_users_file_is_never_truncated(cli, tmp_path):
    mine = tmp_path / "notes.txt"
    mine.write_text("my notes\n")
    lock = art(cli.store, "link") / ".locks" / "00.lock"
    lock.unlink(missing_ok=True)
    lock.symlink_to(mine)
    r = cli("run", "link", "--redo-unit", "00", "-q", expect=1)
    assert "a symbolic link" in one_error_line(r) and str(lock) in r.output
    assert mine.read_text() == "my notes\n"


def test_a_tmp_folder_made_a_link_is_never_emptied_by_gc(cli, tmp_path):
    target = precious(tmp_path)
    before = tree_bytes(target)
    tmp = art(cli.store, "ground") / ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.symlink_to(target, target_is_directory=True)
    for extra in ([], ["--dry-run"]):
        r = cli("gc", *extra, expect=1)
        assert f"error: {tmp}: a symbolic link" in one_error_line(r)
    assert tree_bytes(target) == before


def test_a_stage_folder_linked_to_another_store_is_left_alone_by_gc(cli, small_tree, tmp_path):
    other = tmp_path / "other-store"
    shutil.copytree(cli.store, other, symlinks=True)
    before = tree_bytes(other / "ground")
    # this store's ground folder replaced by a link to the other store's, which holds an extra artifact
    # (another configuration's: gc of this configuration would remove it)
    r = CliRunner().invoke(
        main,
        ["run", "ground", "-q", "--root", str(small_tree), "--store", str(other), "--set", "ground.sensor_height=1.9"],
    )
    assert r.exit_code == 0, r.output
    before = tree_bytes(other / "ground")
    shutil.rmtree(cli.store / "ground")
    (cli.store / "ground").symlink_to(other / "ground", target_is_directory=True)
    r = cli("gc", expect=1)
    assert "a symbolic link where a stage folder would be" in one_error_line(r)
    assert tree_bytes(other / "ground") == before
    r = cli("run", "ground", "--redo-unit", "00", "-q", expect=1)  # nor is it written through
    assert "a symbolic link" in one_error_line(r)
    assert tree_bytes(other / "ground") == before


def test_a_dangling_stage_marker_link_creates_nothing_where_it_points(small_tree, tmp_path):
    store = tmp_path / "store"
    (store / "ground").mkdir(parents=True)
    (store / ".sft3d-store").write_text("{}")
    target = tmp_path / "elsewhere" / "planted"
    target.parent.mkdir()
    (store / "ground" / ".sft3d-stage").symlink_to(target)
    r = CliRunner().invoke(main, ["run", "ground", "-q", "--root", str(small_tree), "--store", str(store)])
    assert r.exit_code == 1 and "a symbolic link" in one_error_line(r)
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_a_scan_name_that_climbs_out_of_the_export_folder_is_refused(cli, tmp_path):
    link_art = art(cli.store, "link")
    group = zarr.open_group(link_art / "00" / "labels.zarr", mode="r+")
    scans = list(group.attrs["scans"])
    scans[0] = "/../../../escaped"
    group.attrs["scans"] = scans
    resign_unit(link_art, "00")
    assert "intact" in cli("verify", "link").output  # the digests say nothing: the attack is the name
    out = tmp_path / "exports" / "x"
    r = cli("export", "link", "--out", str(out), expect=1)
    assert "scan name '/../../../escaped' is not a usable name" in one_error_line(r)
    assert not list(tmp_path.rglob("escaped*"))


def test_a_prepared_temporary_file_in_the_export_folder_is_never_written_through(cli, tmp_path):
    out = tmp_path / "exports"
    cli("export", "link", "--out", str(out))
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    planted = out / "00" / ".000000.seg.tmp"
    planted.symlink_to(victim)
    (out / "00" / "000001.seg").unlink()
    (out / "00" / "000001.seg").symlink_to(victim)  # a link in a final file's place
    cli("export", "link", "--out", str(out))
    assert victim.read_text() == "keep me\n"
    assert not (out / "00" / "000001.seg").is_symlink() and (out / "00" / "000001.seg").stat().st_size > 0


def test_a_manifest_unit_that_climbs_out_of_the_store_is_damage_never_read(cli, tmp_path):
    link_art = art(cli.store, "link")
    outside = tmp_path / "etc"
    shutil.copytree(link_art / "00", outside)  # a unit-shaped folder outside the store
    manifest = json.loads((link_art / "manifest.json").read_text())
    rel = os.path.relpath(outside, link_art)
    manifest["units"][rel] = manifest["units"]["00"]
    (link_art / "manifest.json").write_text(json.dumps(manifest))
    r = cli("verify", "link", expect=1)
    assert f"link (manifest): DAMAGED: manifest.json names unit {rel!r}, not a unit name" in r.output


def test_a_unit_record_naming_a_file_outside_the_unit_is_damage(cli, tmp_path):
    ground = art(cli.store, "ground")
    record = json.loads((ground / "00" / "unit.json").read_text())
    secret = tmp_path / "secret"
    secret.write_bytes(b"s" * 10)
    rel = os.path.relpath(secret, ground / "00")
    record["files"][rel] = {"size": 10, "blake2b": "0" * 32}
    (ground / "00" / "unit.json").write_text(json.dumps(record))
    manifest = json.loads((ground / "manifest.json").read_text())
    manifest["units"]["00"] = record
    (ground / "manifest.json").write_text(json.dumps(manifest))
    r = cli("verify", "ground", expect=1)
    assert "not a plain relative path" in r.output


@pytest.mark.parametrize("name", ["a b", ".hid", "-x"])
def test_a_sequence_folder_whose_name_is_no_name_is_one_line(small_tree, tmp_path, name):
    root = tmp_path / "data"
    shutil.copytree(small_tree, root)
    shutil.copytree(root / "sequences" / "00", root / "sequences" / name)
    r = CliRunner().invoke(main, ["run", "ground", "-q", "--root", str(root), "--store", str(tmp_path / "s")])
    assert r.exit_code == 2, r.output
    assert one_error_line(r) == (
        f"error: {root}: sequence {name!r}: not usable as a sequence name (letters, digits, '_', '.' and '-', "
        "not starting with '.' or '-'); rename the folder or leave it out"
    )


def test_export_of_an_unknown_stage_is_one_line(cli, tmp_path):
    r = cli("export", "nosuch", "--out", str(tmp_path / "x"), expect=1)
    assert one_error_line(r).startswith("error: unknown stage 'nosuch' (stages: ground, aggregate")
    r = cli("export", "../../x", "--out", str(tmp_path / "x"), expect=1)
    assert "stage '../../x' is not a usable name" in one_error_line(r)


@pytest.mark.slow
def test_gc_reports_as_left_what_a_run_started_using_after_the_listing(cli, small_tree):
    """The listing and the removal are apart in time: what a run starts using meanwhile stays, and gc
    says so instead of "removed"."""
    from sft3d.app.project import Options, open_pipeline

    cli("run", "ground", "-q", "--set", "ground.sensor_height=1.9")
    pipe = open_pipeline(Options(root=str(small_tree), store=str(cli.store)))
    (item,) = pipe.gc(dry_run=True)
    lock = cli.store / ".locks" / f"ground--{item.path.name}.lock"
    holder = subprocess.Popen([sys.executable, "-c", HELD, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        (result,) = pipe._remove([item])
        assert result.path == item.path and result.removed is False and item.path.is_dir()
    finally:
        holder.kill()
        holder.wait()
    (result,) = pipe._remove([item])
    assert result.removed is True and not item.path.exists()
