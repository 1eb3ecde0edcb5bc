"""Edited inputs are noticed: a scan, poses.txt or times.txt changed in place after a run makes the
units that read it (and those standing on them) STALE with the file named; `run` recomputes exactly
those, to the bytes a fresh store computes from the edited data; a changed time alone (a copy, a
`touch`) costs a hash, not a recomputation. And `simulate --out` never overwrites a dataset unasked.
Real runs on a small SemanticKITTI tree."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import output_files
from kitti_tree import write_kitti_tree

from sft3d.cli import main


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """2 sequences × 4 scans, copied by each test (which edits its copy)."""
    root = tmp_path_factory.mktemp("edits") / "data"
    write_kitti_tree(root, n_sequences=2, n_scans=4, seed=3)
    return root


@pytest.fixture
def cli(dataset, tmp_path):
    """A private copy of the dataset and a store with ground → link built from it (the records name
    the files of the copy)."""
    root, store = tmp_path / "data", tmp_path / "store"
    shutil.copytree(dataset, root)

    def invoke(*args, expect=0, at=None):
        r = CliRunner().invoke(main, [*args, "--root", str(at or root), "--store", str(store)])
        assert r.exit_code == expect, (r.output, r.exception)
        assert "Traceback" not in r.output
        return r

    invoke.root, invoke.store = root, store
    invoke("run", "link", "-q")
    return invoke


def states(cli) -> dict[str, dict]:
    return {s["stage"]: s for s in json.loads(cli("status", "--json").output)}


def edit_scan(path, dz: float = 0.4, n: int = 200) -> None:
    """Lift the first ``n`` points of a scan (same size, new content)."""
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    pts[:n, 2] += dz
    pts.tofile(path)


def test_an_edited_scan_makes_the_units_that_read_it_stale_and_run_recomputes_only_those(cli, tmp_path):
    scan = cli.root / "sequences" / "00" / "velodyne" / "000002.bin"
    edit_scan(scan)
    st = states(cli)
    assert st["ground"]["state"] == "STALE" and st["aggregate"]["state"] == "STALE"
    assert st["ground"]["causes"][0] == f"input {scan} was edited (blake2b differs from what was read) (unit 00)"
    # cluster reads no scan itself: stale because what it stands on is
    assert st["cluster"]["state"] == "STALE" and st["cluster"]["causes"][0].startswith("upstream ground is stale: ")
    r = cli("verify", "--inputs", "ground", expect=1)
    assert f"ground 00: STALE: input {scan} was edited" in r.output

    r = cli("run", "link")
    assert "ground: stale: input" in r.output
    assert all(s["state"] == "FRESH" for s in states(cli).values() if s["stage"] in ("ground", "link"))
    # only sequence 00 was computed again, down to link
    lines = [ln for ln in r.output.splitlines() if "units to run" in ln]
    assert lines and all("1 of 2 units" in ln for ln in lines), r.output
    # the same bytes as a fresh store on the edited data
    fresh = tmp_path / "fresh"
    r = CliRunner().invoke(main, ["run", "link", "-q", "--root", str(cli.root), "--store", str(fresh)])
    assert r.exit_code == 0, r.output
    for stage in ("ground", "aggregate", "cluster", "link"):
        (a,) = [d for d in (cli.store / stage).iterdir() if (d / "manifest.json").exists()]
        (b,) = [d for d in (fresh / stage).iterdir() if (d / "manifest.json").exists()]
        assert output_files(a) == output_files(b), stage


@pytest.mark.parametrize("name", ["poses.txt", "times.txt"])
def test_edited_poses_or_times_make_their_sequence_stale(cli, name):
    path = cli.root / "sequences" / "01" / name
    lines = path.read_text().splitlines()
    if name == "poses.txt":
        vals = lines[1].split()
        vals[3] = f"{float(vals[3]) + 0.5:.12e}"  # the second scan half a metre off
        lines[1] = " ".join(vals)
    else:
        lines[2] = f"{float(lines[2]) + 0.01:.6e}"
    path.write_text("\n".join(lines) + "\n")
    st = states(cli)
    stale = st["aggregate"]
    assert stale["state"] == "STALE" and f"input {path} " in stale["causes"][0] and "unit 01/" in stale["causes"][0]
    cli("run", "link", "-q")
    assert states(cli)["link"]["state"] == "FRESH"


def test_a_changed_time_alone_is_a_hash_not_a_recomputation(cli):
    scan = cli.root / "sequences" / "00" / "velodyne" / "000001.bin"
    st0 = os.stat(scan)
    os.utime(scan, ns=(st0.st_atime_ns, st0.st_mtime_ns + 10**9))  # what a copy to another disk does
    assert all(s["state"] in ("FRESH", "MISSING") for s in states(cli).values())
    seen = json.loads((cli.store / ".inputs-seen.json").read_text())
    assert seen[str(scan)]["mtime_ns"] == st0.st_mtime_ns + 10**9  # remembered: not hashed again
    r = cli("run", "link")
    assert "already fresh" in r.output or "units to run" not in r.output


def test_a_changed_point_count_is_recomputed_not_a_traceback(cli):
    scan = cli.root / "sequences" / "01" / "velodyne" / "000003.bin"
    pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    pts[: len(pts) - 500].tofile(scan)
    labels = cli.root / "sequences" / "01" / "labels" / "000003.label"
    np.fromfile(labels, dtype=np.uint32)[: len(pts) - 500].tofile(labels)
    st = states(cli)
    assert st["ground"]["state"] == "STALE" and "bytes" in st["ground"]["causes"][0]
    cli("run", "objects", "-q")
    assert states(cli)["objects"]["state"] == "FRESH"


def test_simulate_refuses_a_folder_that_holds_a_dataset_unless_forced(tmp_path):
    out = tmp_path / "sim"
    runner = CliRunner()
    args = ["simulate", "--out", str(out), "--scans", "2", "--seed", "1", "-q"]
    assert runner.invoke(main, args).exit_code == 0
    before = {p: p.read_bytes() for p in sorted(out.rglob("*.bin"))}
    r = runner.invoke(main, [*args[:-3], "--seed", "2", "-q"])
    assert r.exit_code == 2, r.output
    assert r.output.strip() == (
        f"error: {out}: already holds a simulated semantickitti dataset (seed 1, 1 × 2 scans); simulating into "
        "it would overwrite its scans (and make every artifact built from it stale): choose another --out, or "
        "pass --force to replace it"
    )
    assert {p: p.read_bytes() for p in sorted(out.rglob("*.bin"))} == before
    r = runner.invoke(main, [*args[:-3], "--seed", "2", "-q", "--force"])
    assert r.exit_code == 0, r.output
    assert f"{out}: --force: replacing a simulated semantickitti dataset (seed 1, 1 × 2 scans)" in r.output
    assert {p: p.read_bytes() for p in sorted(out.rglob("*.bin"))} != before
    # a SemanticKITTI tree of someone's own (no manifest) is a dataset too
    kitti = tmp_path / "kitti"
    write_kitti_tree(kitti, n_sequences=1, n_scans=2, seed=0)
    r = runner.invoke(main, ["simulate", "--out", str(kitti), "--scans", "2", "-q"])
    assert r.exit_code == 2 and "already holds a SemanticKITTI tree (sequences 00)" in r.output


def test_a_shard_of_a_stage_above_a_stale_one_refuses_and_discards_nothing(cli):
    """A SLURM array task runs one slice of one stage: it must not discard (and leave PARTIAL) the
    upstream stage that the other tasks read; the target's own stale units are its slice's only."""
    scan = cli.root / "sequences" / "01" / "velodyne" / "000000.bin"
    edit_scan(scan)
    r = cli("run", "aggregate", "--shard", "0/2", expect=1)
    line = r.output.strip().splitlines()[-1]
    assert line.startswith("error: upstream 'ground' of 'aggregate' is STALE (input ") and "run ground first" in line
    assert states(cli)["ground"]["state"] == "STALE"  # still complete, nothing discarded
    cli("run", "ground", "--shard", "0/2", "-q")  # sequence 00's slice: its units are not stale
    assert states(cli)["ground"]["state"] == "STALE"
    cli("run", "ground", "--shard", "1/2", "-q")
    assert states(cli)["ground"]["state"] == "FRESH"
