"""validmap and objects in chunks of a long sequence (issue 43, item 4): ``chunk_scans = N`` splits a
sequence into units ``00/c0000`` … of ≤ N scans, and the readers compose them into exactly the
whole-sequence values — the valid maps array for array, the object database (objects, frames, point
pool) row for row, and so every synthetic sequence made from them. The chunks run as shards, under a
real SLURM, resume after a kill, and ``status`` / ``verify`` / ``inspect`` read them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import output_files, sim_args

from sft3d.app.project import Options, open_pipeline
from sft3d.cli import main
from sft3d.data import registry
from sft3d.pipeline import Shard
from sft3d.pipeline.runner import fingerprinted_params
from sft3d.stages.common import chunk_range, sequence_units
from sft3d.stages.objects import ObjectsParams, _owned_tracks
from sft3d.stages.validmap import ValidMapParams

sys.path.insert(0, str(Path(__file__).parent / "golden"))
from digests import SIM_SETS, artifact_digests  # noqa: E402

CHUNKS = ("validmap.chunk_scans=4", "objects.chunk_scans=4")  # 15 scans → 4 chunks of 3–4 scans
CHUNK_UNITS = [f"00/c000{k}" for k in range(4)]
KITTI_00_10 = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)


def _pipe(root, store, *sets, dataset="sim"):
    return open_pipeline(Options(store=str(store), root=str(root), dataset=dataset, sets=(*SIM_SETS, *sets)))


@pytest.fixture(scope="module")
def sim15(tmp_path_factory):
    """1 simulated sequence of 15 scans (seed 3): five 3-scan windows, tracks that outlive a chunk."""
    from sft3d.sim.writer import simulate

    root = tmp_path_factory.mktemp("sim15")
    simulate(root, n_sequences=1, n_scans=15, seed=3)
    return root


@pytest.fixture(scope="module")
def runs(sim15, tmp_path_factory):
    """The whole-sequence and the chunked run through synth, sharing one store (so one ground … link)."""
    store = tmp_path_factory.mktemp("store15")
    whole, chunked = _pipe(sim15, store), _pipe(sim15, store, *CHUNKS)
    whole.run("synth")
    chunked.run("synth")
    return whole, chunked


def test_a_chunk_is_a_scan_range_and_owns_the_tracks_link_started_in_it():
    assert chunk_range("00", 7, 3) == (0, 7, {})
    assert chunk_range("00/c0002", 7, 3) == (4, 7, {"chunk": {"index": 2, "of": 3, "start": 4}})
    with pytest.raises(ValueError, match="00/c0003: a sequence of 7 scans has 3 chunks"):
        chunk_range("00/c0003", 7, 3)
    # windows [0, 3) [3, 6) [6, 8); track 2 goes on into window 1, track 3 from window 1 to 2
    windows_of = {1: {0}, 2: {0, 1}, 3: {1, 2}, 4: {2}}
    bounds = [(0, 3), (3, 6), (6, 8)]
    owned, reach = _owned_tracks(windows_of, bounds, 0, 4)  # windows 0 and 1 begin in [0, 4)
    assert owned.tolist() == [1, 2, 3] and reach == (0, 8)  # read on to track 3's last window's end
    owned, reach = _owned_tracks(windows_of, bounds, 4, 8)
    assert owned.tolist() == [4] and reach == (4, 8)
    owned, reach = _owned_tracks({1: {0}}, bounds, 4, 8)
    assert owned.tolist() == [] and reach == (4, 8)


def test_chunks_are_fingerprint_neutral_off_and_the_semantickitti_preset_splits_00_10_into_100_units(sim15, tmp_path):
    for params in (ValidMapParams, ObjectsParams):
        assert "chunk_scans" not in fingerprinted_params(params())  # artifacts made before keep theirs
        assert fingerprinted_params(params(chunk_scans=250))["chunk_scans"] == 250
    preset = registry.preset("semantickitti").params
    assert all(preset[s]["chunk_scans"] == 250 for s in ("ground", "validmap", "objects"))
    assert registry.preset("sim").params == {}
    assert sum(len(sequence_units("s", n, 250)) for n in KITTI_00_10) == 100  # tasks per stage, ≥ 90
    pipe = open_pipeline(Options(store=str(tmp_path), root=str(sim15), dataset="semantickitti"))
    assert pipe.units("validmap") == pipe.units("objects") == ["00"]  # 15 scans: one unit, as before


def test_chunked_valid_maps_are_the_whole_sequence_array_for_array(runs):
    whole, chunked = runs
    assert whole.units("validmap") == ["00"] and chunked.units("validmap") == CHUNK_UNITS
    assert chunked.fingerprint("ground") == whole.fingerprint("ground")  # the same upstream
    a, b = whole.reader("validmap"), chunked.reader("validmap")
    assert b.units_of("00") == CHUNK_UNITS and b.has_unit("00") and a.units_of("00") == ["00"]
    ga, gb = a.group("00"), b.group("00")
    assert gb.attrs["scans"] == ga.attrs["scans"] and len(ga.attrs["scans"]) == 15
    np.testing.assert_array_equal(gb.offsets, ga.offsets)
    for name in ("cell", "height"):
        np.testing.assert_array_equal(gb[name], ga[name])
    ma, mb = a.maps("00"), b.maps("00")
    assert mb.cell == ma.cell == 0.5 and mb.scans == ma.scans
    for i in range(15):
        la, lb = ma.lookup(i), mb.lookup(i)
        np.testing.assert_array_equal(lb.cells, la.cells)
        probe = la.centers()[::7] + 0.1
        for x, y in zip(la.query(probe), lb.query(probe)):
            np.testing.assert_array_equal(x, y)
    man = chunked.artifact("validmap").manifest()
    assert man["summary"] == whole.artifact("validmap").manifest()["summary"]
    stats = man["units"]["00/c0003"]["stats"]
    assert stats["chunk"] == {"index": 3, "of": 4, "start": 11} and stats["n_scans"] == 4
    assert sum(s["stats"]["valid_cells"] for s in man["units"].values()) == len(ga["height"])


def test_chunked_objects_are_the_whole_database_row_for_row(runs):
    whole, chunked = runs
    assert chunked.units("objects") == CHUNK_UNITS
    a, b = whole.reader("objects"), chunked.reader("objects")
    assert b.units_of("00") == CHUNK_UNITS and b.has_unit("00")
    objects, frames = a.objects("00"), a.frames("00")
    assert objects.num_rows > 10
    assert b.objects("00").to_pydict() == objects.to_pydict()
    assert b.frames("00").to_pydict() == frames.to_pydict()
    assert b.objects("00").schema == objects.schema and b.frames("00").schema == frames.schema
    pa_, pb = a.pool("00"), b.pool("00")
    np.testing.assert_array_equal(pb.offsets, pa_.offsets)
    np.testing.assert_array_equal(pb["xyzi"], pa_["xyzi"])
    for row in range(pa_.n_scans):
        np.testing.assert_array_equal(pb.scan("xyzi", row), pa_.scan("xyzi", row))
    da, db = a.database(["00"]), b.database(["00"])
    assert db.keys == da.keys and db.scans == da.scans
    for k in range(len(da)):
        np.testing.assert_array_equal(db.boxes[k], da.boxes[k])
        np.testing.assert_array_equal(
            db.recorded_points(k, len(da.boxes[k]) - 1), da.recorded_points(k, len(da.boxes[k]) - 1)
        )

    man = chunked.artifact("objects").manifest()
    assert man["summary"] == whole.artifact("objects").manifest()["summary"]
    chunks = {u: r["stats"]["chunk"] for u, r in man["units"].items()}
    # the chunks own every track once: those link started in a window that begins in them
    links = whole.reader("link").links("00")
    assert sum(c["tracks"] for c in chunks.values()) == len(set(links["track"]))
    # tracks go on past their chunk: a chunk reads on, and objects span chunks
    assert any(c["read_to"] > c["end"] for c in chunks.values())
    scan_index = {s: i for i, s in enumerate(whole.reader("ground").scans("00"))}
    bounds = [(c["start"], c["end"]) for c in chunks.values()]
    first, last = (
        np.array([scan_index[s] for s in objects.column(c).to_pylist()]) for c in ("first_scan", "last_scan")
    )
    assert sum(any(s <= f < e <= lst for s, e in bounds) for f, lst in zip(first, last)) > 0
    # a chunk's own table counts its ids from 1; the reader counts them on
    own = [b.unit_objects(u).column("object").to_pylist() for u in CHUNK_UNITS]
    assert [ids[:1] for ids in own if ids] == [[1]] * sum(1 for ids in own if ids)
    assert sum(len(ids) for ids in own) == objects.num_rows


def test_synthetic_sequences_from_chunks_are_those_from_whole_sequences(runs):
    whole, chunked = runs
    assert chunked.fingerprint("synth") != whole.fingerprint("synth")
    assert artifact_digests(chunked.artifact("synth").path) == artifact_digests(whole.artifact("synth").path)
    stats = {u: r["stats"] for u, r in chunked.artifact("synth").manifest()["units"].items()}
    assert stats == {u: r["stats"] for u, r in whole.artifact("synth").manifest()["units"].items()}


def test_status_verify_and_inspect_read_the_chunks(runs, sim15):
    whole, chunked = runs
    store = chunked.store.root
    args = sim_args(sim15, store, (*SIM_SETS, *CHUNKS))
    runner = CliRunner()
    r = runner.invoke(main, ["status", "--json", *args])
    assert r.exit_code == 0, r.output
    states = {s["stage"]: s["state"] for s in json.loads(r.output)}
    assert states["validmap"] == states["objects"] == states["synth"] == "FRESH"
    r = runner.invoke(main, ["verify", "objects", *args])
    assert r.exit_code == 0 and "objects: 4 unit(s) checked, intact" in r.output, r.output
    got = {}
    for name, a in (("chunked", args), ("whole", sim_args(sim15, store, SIM_SETS))):
        r = runner.invoke(main, ["inspect", "objects", "--json", *a])
        assert r.exit_code == 0, r.output
        got[name] = json.loads(r.output)
    assert sorted(got["chunked"]["units"]) == CHUNK_UNITS
    for key in ("objects_by_extent_dm", "objects_by_motion", "objects_by_frames"):
        assert got["chunked"]["extra"][key] == got["whole"]["extra"][key], key


def test_chunks_run_as_shards_then_commit_to_the_serial_run(runs, sim15, tmp_path):
    _, chunked = runs
    sharded = _pipe(sim15, tmp_path / "s", *CHUNKS)
    sharded.run("link")
    for stage in ("validmap", "objects"):
        art = sharded.artifact(stage)
        sharded.run(stage, shard=Shard(0, 2))  # what an array's first task runs: every other chunk
        assert [u for u in CHUNK_UNITS if art.is_unit_done(u)] == ["00/c0000", "00/c0002"]
        assert not art.is_complete()
        sharded.run(stage, shard=Shard(1, 2))  # the task that finds every chunk done commits
        assert art.is_complete() and sharded.run(stage)[stage] == "fresh"
        ours, ref = sharded.artifact(stage), chunked.artifact(stage)
        assert ours.short == ref.short and output_files(ours.path) == output_files(ref.path)
        units = ours.manifest()["units"]
        assert sorted(units) == CHUNK_UNITS
        assert {u: r["files"] for u, r in units.items()} == {
            u: r["files"] for u, r in chunked.artifact(stage).manifest()["units"].items()
        }


@pytest.mark.slow
def test_a_killed_chunked_objects_run_resumes_with_the_missing_chunks(runs, sim15, tmp_path):
    """SIGKILL once the first chunk is done, then the same command again: the chunks done before are
    kept as they were, the rest computed, the database byte for byte the uninterrupted run's."""
    _, chunked = runs
    store = tmp_path / "store"
    _pipe(sim15, store, *CHUNKS).run("validmap")
    cmd = [sys.executable, "-m", "sft3d.cli", "run", "objects", "-q", *sim_args(sim15, store, (*SIM_SETS, *CHUNKS))]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    done = lambda: sorted(p.parent.name for p in store.glob("objects/*/00/c*/unit.json"))  # noqa: E731
    deadline = time.time() + 120
    while time.time() < deadline and not done() and proc.poll() is None:
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = {u: (store.glob(f"objects/*/00/{u}/unit.json").__next__()).read_bytes() for u in done()}
    if len(before) == 4:
        pytest.skip("every chunk finished before the kill (machine too fast to interrupt)")
    assert not list(store.glob("objects/*/manifest.json")), "a killed run must not be complete"
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for u, record in before.items():
        assert next(store.glob(f"objects/*/00/{u}/unit.json")).read_bytes() == record  # not redone
    (art,) = [p for p in (store / "objects").iterdir() if (p / "manifest.json").exists()]
    assert output_files(art) == output_files(chunked.artifact("objects").path)


@pytest.mark.slow
def test_real_slurm_runs_chunked_validmap_and_objects_to_the_serial_run(slurm, runs, sim15, tmp_path, monkeypatch):
    """``sft3d slurm objects`` with chunks: one array task per chunk of validmap and of objects,
    reading their upstreams composed, to the artifacts of a serial run."""
    from slurm_cluster import PARTITION
    from test_slurm import _ids, _render, _status, _submit

    _, chunked = runs
    monkeypatch.chdir(tmp_path)
    args = sim_args(sim15, tmp_path / "store", (*SIM_SETS, *CHUNKS))
    _render("objects", *args, "--partition", PARTITION, "--time", "0:30:00", out=tmp_path / "x.sh")
    submitted = _submit(tmp_path / "x.sh")
    tasks = {s: t for s, (_, t, _) in submitted.items()}
    assert tasks == {"ground": 1, "aggregate": 5, "cluster": 5, "link": 1, "validmap": 4, "objects": 4}
    jobs = slurm.wait_settled(_ids(submitted), timeout=600)
    assert {j.state for j in jobs.values()} == {"COMPLETED"}, jobs
    ours = _pipe(sim15, tmp_path / "store", *CHUNKS)
    for stage in ("validmap", "objects"):
        mine, ref = ours.artifact(stage), chunked.artifact(stage)
        assert mine.is_complete() and mine.short == ref.short
        assert output_files(mine.path) == output_files(ref.path)
        assert len({r["timing"]["pid"] for r in mine.manifest()["units"].values()}) == 4  # a process per chunk
    st = _status(*args)
    assert st["validmap"]["state"] == st["objects"]["state"] == "FRESH"
