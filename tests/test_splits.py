"""The declared simulated splits (sft3d/sim/splits.py): disjoint by construction, written with a
manifest by `sft3d simulate --split`, never confused with another folder's sequences."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from sft3d.app.simulate import split_present
from sft3d.cli import main
from sft3d.sim import splits
from sft3d.sim.splits import (
    DEVELOPMENT,
    KITTI00,
    MANIFEST,
    SPLITS,
    TEST,
    TRAINING,
    Split,
    read_manifest,
    split_of,
)
from sft3d.sim.writer import first_scan_bytes, simulate

REPO = Path(__file__).resolve().parents[1]


def test_no_training_sequence_is_a_development_or_test_sequence():
    assert set(SPLITS) == {"training", "development", "test", "kitti00"}
    declared = list(SPLITS.values())
    for k, a in enumerate(declared):
        for b in declared[k + 1 :]:
            assert not a.sequences() & b.sequences(), (a.name, b.name)
    assert len({s.folder for s in SPLITS.values()}) == 4
    assert TEST.n_sequences >= 3  # a test set of several sequences, not one
    # what make uses is what the code declares
    makefile = (REPO / "Makefile").read_text()
    for target, split in (("sim", TRAINING), ("sim-dev", DEVELOPMENT), ("sim-test", TEST), ("sim-kitti00", KITTI00)):
        assert f"{target}: setup\n\t$(BIN)/sft3d simulate --split {split.name}\n" in makefile
    assert "--root data/sim_dev" in makefile and DEVELOPMENT.folder == "data/sim_dev"
    assert TEST.folder == "data/sim_test" and TRAINING.folder == "data/sim"


def test_simulate_split_writes_a_manifest_once_and_refuses_other_data(tmp_path, monkeypatch):
    small = Split("development", 9, 2, 3, str(tmp_path / "dev"), "a small stand-in")
    monkeypatch.setitem(SPLITS, "development", small)
    runner = CliRunner()
    r = runner.invoke(main, ["simulate", "--split", "development", "-q"])
    assert r.exit_code == 0, r.output
    out = Path(small.folder)
    record = read_manifest(out)
    assert record == {"format": "semantickitti", "seed": 9, "n_sequences": 2, "n_scans": 3, "split": "development"}
    assert sorted(p.name for p in (out / "sequences").iterdir()) == ["00", "01"]
    # the same split again: nothing written
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    r = runner.invoke(main, ["simulate", "--split", "development", "-q"])
    assert r.exit_code == 0 and "already holds the development split" in r.output
    assert before == {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    # a folder of other sequences is never taken for the split
    other = tmp_path / "other"
    simulate(other, 2, 3, seed=10)
    r = runner.invoke(main, ["simulate", "--split", "development", "--out", str(other), "-q"])
    assert r.exit_code != 0 and "holds other data than the development split" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_a_split_that_grew_adds_its_new_sequences_and_keeps_the_old(tmp_path, monkeypatch):
    """A folder of the split's first sequences (an earlier, smaller declaration: the same seed and
    scans) gets the missing ones; the ones there are not rewritten, and all equal a fresh write."""
    out = tmp_path / "train"
    runner = CliRunner()
    monkeypatch.setitem(SPLITS, "training", Split("training", 6, 1, 3, str(out), "the earlier declaration"))
    assert runner.invoke(main, ["simulate", "--split", "training", "-q"]).exit_code == 0
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != MANIFEST}
    monkeypatch.setitem(SPLITS, "training", Split("training", 6, 3, 3, str(out), "grown to three sequences"))
    r = runner.invoke(main, ["simulate", "--split", "training", "-q"])
    assert r.exit_code == 0 and "holds the first 1 of the training split's 3 sequences: adding the rest" in r.output
    assert {p: p.stat().st_mtime_ns for p in before} == before  # sequence 00 untouched
    assert read_manifest(out)["n_sequences"] == 3 and split_of(out) == "training"
    fresh = tmp_path / "fresh"
    simulate(fresh, 3, 3, seed=6)
    files = sorted(p.relative_to(fresh) for p in fresh.rglob("*") if p.is_file() and p.name != MANIFEST)
    assert files == sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file() and p.name != MANIFEST)
    assert all((fresh / f).read_bytes() == (out / f).read_bytes() for f in files)
    # another seed's first sequence is no earlier version: refused
    monkeypatch.setitem(SPLITS, "training", Split("training", 7, 4, 3, str(out), "another seed"))
    r = runner.invoke(main, ["simulate", "--split", "training", "-q"])
    assert r.exit_code != 0 and "holds other data than the training split" in r.output


def test_a_folder_written_before_manifests_is_adopted_only_if_it_is_the_split(tmp_path):
    small = Split("tiny", 4, 1, 3, str(tmp_path / "x"), "a small stand-in")
    out = Path(small.folder)
    simulate(out, 1, 3, seed=4)  # the writer alone, as older sft3d wrote folders: no manifest
    assert (out / "sequences" / "00" / "velodyne" / "000000.bin").read_bytes() == first_scan_bytes(4, 0, 3)[0]
    assert read_manifest(out) is None
    assert split_present(out, small)  # rendered scan 0 again: the same bytes, so adopted
    assert json.loads((out / MANIFEST).read_text())["seed"] == 4
    (out / MANIFEST).unlink()
    other = Split("tiny", 5, 1, 3, small.folder, "another seed")
    try:
        split_present(out, other)
    except Exception as e:  # ConfigError: one line naming the folder
        assert str(out) in str(e) and "holds other data" in str(e)
    else:
        raise AssertionError("another seed's folder was taken for the split")


def test_split_of_reads_the_declared_splits():
    assert splits.describe().count("\n") == 3 and "seed 200" in splits.describe()
    assert "4541 scans along ../shared/data/" in splits.describe()


def test_split_of_a_folder(tmp_path):
    assert split_of(tmp_path) is None
    (tmp_path / MANIFEST).write_text(
        json.dumps({"format": "semantickitti", "seed": 200, "n_sequences": 3, "n_scans": 120})
    )
    assert split_of(tmp_path) == "test"
    (tmp_path / MANIFEST).write_text("not json")
    assert split_of(tmp_path) is None


KITTI_POSES = REPO.parent / "shared" / "data" / "semkitti-seq00-0to5" / "sequences" / "00"


@pytest.mark.skipif(not KITTI_POSES.is_dir(), reason="needs ../shared/data (KITTI 00's poses_full.txt)")
def test_a_split_along_a_trajectory_is_told_apart_by_its_poses(tmp_path, monkeypatch):
    """kitti00 as a 3-scan stand-in: written along the poses file with the file's digest in the
    manifest; the same seed and sizes on a generated street is another split's data, and so is the
    same split along an edited poses file."""
    out = tmp_path / "k"
    small = Split(
        "kitti00", KITTI00.seed, 1, 3, str(out), "stand-in",
        trajectory=str(KITTI_POSES / "poses_full.txt"), calib=str(KITTI_POSES / "calib.txt"),
    )  # fmt: skip
    monkeypatch.setitem(SPLITS, "kitti00", small)
    runner = CliRunner()
    r = runner.invoke(main, ["simulate", "--split", "kitti00", "-q"])
    assert r.exit_code == 0, r.output
    record = read_manifest(out)
    assert record["trajectory"]["name"] == "poses_full.txt" and record["trajectory"]["start"] == 0
    assert len(record["trajectory"]["poses_blake2b"]) == 32 and split_of(out) == "kitti00"
    assert len(list((out / "sequences" / "00" / "velodyne").glob("*.bin"))) == 3
    generated = tmp_path / "g"
    simulate(generated, 1, 3, seed=KITTI00.seed)
    from sft3d.sim.splits import manifest, write_manifest

    write_manifest(generated, manifest("semantickitti", KITTI00.seed, 1, 3, "kitti00"))
    assert split_of(generated) is None
    edited = tmp_path / "poses.txt"
    edited.write_text((KITTI_POSES / "poses_full.txt").read_text().replace("1", "2", 1))
    monkeypatch.setitem(SPLITS, "kitti00", Split("kitti00", KITTI00.seed, 1, 3, str(out), "x", trajectory=str(edited)))
    assert split_of(out) is None
    r = runner.invoke(main, ["simulate", "--split", "kitti00", "--trajectory", str(edited), "-q"])
    assert r.exit_code != 0 and "no --trajectory" in r.output
    monkeypatch.setitem(SPLITS, "kitti00", Split("kitti00", 1, 1, 3, str(out), "x", trajectory=str(tmp_path / "no")))
    r = runner.invoke(main, ["simulate", "--split", "kitti00", "-q"])
    assert r.exit_code != 0 and "which is not there" in r.output and len(r.output.strip().splitlines()) == 1
